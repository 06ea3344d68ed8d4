/* hilcan FMI 3.0 Co-Simulation plumbing of an FMI-LS-BUS network FMU: the plant and
 * the machine's ECUs behind one CAN bus terminal.
 *
 * The plant's physics is the plant's own code (hc_plant.h: the same model.c the FMI 2.0
 * FMU compiles) on the same fixed-step RK4 with equal sub-steps as hc_fmi2.c. The ECUs
 * are what the hilcan bridge does (can_bridge/node.py), here in C on the compiled codec
 * (cantools' generated pack/unpack and the tables of can_bridge/protocol/cgen.py, E2E
 * Profile 1 from can_bridge/protocol/csrc/hc_e2e.c):
 *
 *   sensor ECU  at every cycle boundary t_k: sample the outputs, clamp them to the DBC
 *               range, send the sensor messages with Cycle = k mod 256 (E2E counter + CRC);
 *               the status message every status_period_s and on every state change;
 *   valve ECU   check every received command (source address, length, E2E CRC, the
 *               Profile 1 counter rule, the DBC ranges, the echoed cycle), apply the one
 *               answering the newest sensor set at the next step; commands missing for
 *               command_timeout_s put the inputs to neutral (CiA 408 FAULT_DISABLED).
 *
 * Frames travel as FMI-LS-BUS CAN operations (fmi3LsBusCan.h, fmi3LsBusUtilCan.h): the
 * FMU writes CAN Transmit operations into Tx_Data and ticks the triggered output clock
 * Tx_Clock (fmi3DoStep returns eventHandlingNeeded); it reads CAN Transmit, Confirm,
 * Arbitration Lost and Bus Error operations from Rx_Data (input clock Rx_Clock). A frame
 * stays unconfirmed until its Confirm; one that lost arbitration or met a bus error while
 * being sent is sent again at the next communication point, as a CAN controller retries.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 * The FMI 3.0 headers are (c) Modelica Association Project FMI, BSD-2-Clause, as shipped
 * with FMPy; the FMI-LS-BUS headers are (c) Modelica Association Project FMI,
 * BSD-2-Clause, from github.com/modelica/fmi-ls-bus (headers/), see LICENSE.fmi-ls-bus.txt.
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "fmi3LsBusCan.h"
#include "fmi3LsBusUtilCan.h"
#include "hc_codec.h"
#include "hc_e2e.h"
#include "hc_plant.h"

#define HC_DEFINE_VAR_TABLE
#include "hc_vars.h"

#include "hc_lsbus.h"
#include "hc_lsbus_machine.h"

/* ---- sizes ------------------------------------------------------------------------ */

#define HC_LS_QUEUE 64          /* frames waiting to be sent, and frames not yet confirmed */
#define HC_LS_TX_BYTES 4096     /* the Tx_Data buffer: CAN Transmit operations */
#define HC_LS_MAX_DLC 8         /* classic CAN */

typedef struct {
    uint32_t id;
    uint8_t dlc;
    uint8_t data[HC_LS_MAX_DLC];
} hc_frame;

typedef struct {
    hc_frame items[HC_LS_QUEUE];
    size_t count;
} hc_queue;

/* One E2E-protected message the ECUs send: its table entry and alive counter. */
typedef struct {
    const hc_message *msg;
    long counter;
} hc_sender;

typedef enum {
    ST_INSTANTIATED = 1 << 0,
    ST_INIT_MODE = 1 << 1,
    ST_EVENT_MODE = 1 << 2,
    ST_STEP_MODE = 1 << 3,
    ST_TERMINATED = 1 << 4,
    ST_ERROR = 1 << 5
} hc_state;

#define ST_ANY_ALIVE (ST_INSTANTIATED | ST_INIT_MODE | ST_EVENT_MODE | ST_STEP_MODE | ST_TERMINATED)

typedef struct {
    hc_model model;
    char *instance_name;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback logger;
    int logging_on;
    int event_mode_used;
    hc_state state;
    double *k;
    double *xtmp;
    size_t nx;

    /* ECU parameters (Float64) */
    double cycle_period_s;
    double command_timeout_s;
    double status_period_s;

    /* the cycle: t_k = start + tick * cycle_period_s */
    double start_time;
    long long tick;
    long long timeout_ticks;
    long long status_every;

    /* sensor ECU */
    hc_sender sensors[HC_LS_NSENSOR];
    size_t sensor_signal[HC_LS_NSENSOR][HC_LS_MAX_BINDINGS];
    size_t sensor_status_index[HC_LS_NSENSOR];
    size_t sensor_cycle_index[HC_LS_NSENSOR];
    hc_sender status;
    size_t status_state_index, status_reason_index, status_dropped_index;
    size_t status_applied_index[HC_LS_NAPPLIED + 1];

    /* valve ECU */
    const hc_message *command;
    uint32_t command_pgn;
    size_t command_signal[HC_LS_NCOMMAND];
    size_t command_mode_index, command_echo_index;
    int has_mode;
    long last_counter;      /* -1: no reference yet (Profile 1 INITIAL) */
    long max_delta;
    double applied[HC_LS_NCOMMAND];
    double taken[HC_LS_NCOMMAND];
    int have_taken;          /* a valid command answering the newest sensor set came */
    int took_in_cycle;       /* the valve applied a command in the cycle being run */
    long long last_valid_tick;  /* -1: none yet */
    int last_reject;         /* fault reason of the last rejected command (raw), -1 none */
    int valve_state;         /* raw State of the status message */
    int fault_reason;        /* raw FaultReason */

    /* counts (Int32 outputs) */
    int commands_accepted, commands_stale, commands_missing, frames_dropped;
    int confirmed, arbitration_lost, bus_errors, format_errors, tx_overflow;
    int safe_state_entries;

    /* the bus terminal */
    hc_queue pending;        /* to send at the next communication point */
    hc_queue unconfirmed;    /* sent, no Confirm yet */
    fmi3UInt8 tx_buffer[HC_LS_TX_BYTES];
    fmi3LsBusUtilBufferInfo tx_info;
    int tx_clock;            /* Tx_Clock ticked and not yet read */
    int rx_clock;
    int bus_notifications;   /* BusNotifications: Confirm etc. will come */
    fmi3UInt8 bad_op[64];    /* the first bytes of the last corrupt operation received */
    size_t bad_op_size;      /* 0: no Format Error to send */
    int configured;          /* the Configuration operations went out */
} hc_instance;

static hc_instance *inst_of(hc_model *m) { return (hc_instance *)m->impl; }

/* ---- logging ------------------------------------------------------------------------ */

static void vlog(hc_instance *c, fmi3Status status, const char *category, const char *fmt,
                 va_list ap) {
    char buf[1024];
    if (c == NULL || c->logger == NULL) return;
    if (status == fmi3OK && !c->logging_on) return;
    vsnprintf(buf, sizeof buf, fmt, ap);
    c->logger(c->env, status, category, buf);
}

static void log_error(hc_instance *c, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;

static void log_error(hc_instance *c, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(c, fmi3Error, "logStatusError", fmt, ap);
    va_end(ap);
}

void hc_error(hc_model *m, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(inst_of(m), fmi3Error, "logStatusError", fmt, ap);
    va_end(ap);
}

void hc_info(hc_model *m, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(inst_of(m), fmi3OK, "logEvents", fmt, ap);
    va_end(ap);
}

static fmi3Status fail(hc_instance *c) {
    c->state = ST_ERROR;
    return fmi3Error;
}

static int allowed(hc_instance *c, const char *fn, int mask) {
    if (c == NULL) return 0;
    if (c->state & mask) return 1;
    if (c->state == ST_ERROR) {
        log_error(c, "%s: the instance failed earlier; only get, reset and free are allowed", fn);
    } else {
        log_error(c, "%s: not allowed in the current state", fn);
    }
    c->state = ST_ERROR;
    return 0;
}

/* ---- the codec: table look-ups and physical <-> raw (cantools' rounding) ------------- */

static const hc_message *find_message(const char *name) {
    for (size_t n = 0; n < hc_message_count; n++) {
        if (strcmp(hc_messages[n].name, name) == 0) return &hc_messages[n];
    }
    return NULL;
}

static int find_signal(const hc_message *m, const char *name, size_t *index) {
    for (size_t n = 0; n < m->nsignals; n++) {
        if (strcmp(m->signals[n].name, name) == 0) {
            *index = n;
            return 1;
        }
    }
    return 0;
}

/* The raw value of a physical float, as cantools' encode rounds it (round half to even
 * of (value - offset) / scale): the same rule as can_bridge/protocol/csrc/hc_ccodec.c's
 * raw_of_double, which is private to that CPython module. */
static int64_t raw_of_double(const hc_signal *sig, double value) {
    double r = nearbyint((value - sig->offset) / sig->scale);
    if (r < (double)sig->raw_min) r = (double)sig->raw_min;
    if (r > (double)sig->raw_max) r = (double)sig->raw_max;
    return (int64_t)r;
}

/* Physical value of a raw one, as the compiled codec (and cantools) decodes it. */
static double physical(const hc_signal *sig, int64_t raw) {
    if (sig->int_valued) return (double)(raw * sig->iscale + sig->ioffset);
    return (double)raw * sig->scale + sig->offset;
}

static double clamp_to(const hc_signal *sig, double x) {
    /* A sensor saturates at its range; it never sends a non-finite value. */
    if (!isfinite(x)) return sig->minimum;
    return x < sig->minimum ? sig->minimum : x > sig->maximum ? sig->maximum : x;
}

/* The J1939 PGN of a 29-bit identifier (EDP, DP, PF; PS only for PDU2, PF >= 240). */
static uint32_t pgn_of(uint32_t id) {
    const uint32_t pf = (id >> 16) & 0xFFu;
    uint32_t pgn = ((id >> 24) & 0x3u) << 16 | pf << 8;
    if (pf >= 240u) pgn |= (id >> 8) & 0xFFu;
    return pgn;
}

/* ---- the bus terminal ---------------------------------------------------------------- */

static void push(hc_instance *c, hc_queue *q, const hc_frame *f) {
    if (q->count == HC_LS_QUEUE) { /* the oldest is lost, counted */
        memmove(&q->items[0], &q->items[1], (HC_LS_QUEUE - 1) * sizeof(hc_frame));
        q->count--;
        c->tx_overflow++;
    }
    q->items[q->count++] = *f;
}

/* Remove and return the first frame of `q` with identifier `id`; 0 if none. */
static int take(hc_queue *q, uint32_t id, hc_frame *out) {
    for (size_t n = 0; n < q->count; n++) {
        if (q->items[n].id == id) {
            *out = q->items[n];
            memmove(&q->items[n], &q->items[n + 1], (q->count - n - 1) * sizeof(hc_frame));
            q->count--;
            return 1;
        }
    }
    return 0;
}

/* Encode and queue one frame of `s` with the raw values `raw` (the E2E header's are set
 * here); the alive counter advances. */
static void send_frame(hc_instance *c, hc_sender *s, int64_t *raw) {
    const hc_message *m = s->msg;
    hc_frame f;
    raw[m->crc_index] = 0;
    raw[m->counter_index] = s->counter;
    memset(f.data, 0, sizeof f.data);
    if (m->pack(f.data, raw) < 0) {
        log_error(c, "%s: cantools' pack failed", m->name);
        return;
    }
    hc_p01_protect(f.data, m->dlc, m->data_id);
    f.id = m->frame_id;
    f.dlc = m->dlc;
    s->counter = (s->counter + 1) % (long)HC_P01_COUNTER_INVALID;
    push(c, &c->pending, &f);
}

/* Move the queued frames into Tx_Data as CAN Transmit operations; tick Tx_Clock. */
static void publish(hc_instance *c) {
    FMI3_LS_BUS_BUFFER_INFO_RESET(&c->tx_info);
    if (!c->configured) { /* before the first Transmit: the DBC's bit rate, and retries */
        FMI3_LS_BUS_CAN_CREATE_OP_CONFIGURATION_CAN_BAUDRATE(&c->tx_info, HC_LS_BITRATE);
        FMI3_LS_BUS_CAN_CREATE_OP_CONFIGURATION_ARBITRATION_LOST_BEHAVIOR(
            &c->tx_info, FMI3_LS_BUS_CAN_CONFIG_PARAM_ARBITRATION_LOST_BEHAVIOR_BUFFER_AND_RETRANSMIT);
        c->configured = 1;
    }
    if (c->bad_op_size > 0) {
        FMI3_LS_BUS_CREATE_OP_FORMAT_ERROR(&c->tx_info, (fmi3LsBusDataLength)c->bad_op_size,
                                           c->bad_op);
        c->bad_op_size = 0;
    }
    size_t n = 0;
    for (; n < c->pending.count; n++) {
        hc_frame *f = &c->pending.items[n];
        FMI3_LS_BUS_CAN_CREATE_OP_CAN_TRANSMIT(&c->tx_info, f->id, FMI3_LS_BUS_TRUE,
                                               FMI3_LS_BUS_FALSE, f->dlc, f->data);
        if (c->tx_info.status != fmi3True) break; /* the rest goes at the next point */
        if (c->bus_notifications) {
            push(c, &c->unconfirmed, f);
        } else {
            c->confirmed++; /* no notifications: confirmed by the FMU itself (LS-BUS CAN) */
        }
    }
    memmove(&c->pending.items[0], &c->pending.items[n], (c->pending.count - n) * sizeof(hc_frame));
    c->pending.count -= n;
    c->tx_clock = FMI3_LS_BUS_BUFFER_LENGTH(&c->tx_info) > 0;
}

/* ---- sensor ECU -------------------------------------------------------------------- */

static void send_status(hc_instance *c) {
    int64_t raw[HC_MAX_SIGNALS] = {0};
    const hc_message *m = c->status.msg;
    raw[c->status_state_index] = c->valve_state;
    raw[c->status_reason_index] = c->fault_reason;
    raw[c->status_dropped_index] = c->frames_dropped > 65535 ? 65535 : c->frames_dropped;
    for (size_t n = 0; n < HC_LS_NAPPLIED; n++) {
        const hc_signal *sig = &m->signals[c->status_applied_index[n]];
        double v = clamp_to(sig, c->applied[hc_ls_applied[n].index]);
        raw[c->status_applied_index[n]] = raw_of_double(sig, v);
    }
    send_frame(c, &c->status, raw);
}

static void send_sensors(hc_instance *c) {
    const long long cycle = c->tick % 256;
    for (size_t s = 0; s < HC_LS_NSENSOR; s++) {
        int64_t raw[HC_MAX_SIGNALS] = {0};
        const hc_message *m = c->sensors[s].msg;
        raw[c->sensor_status_index[s]] = HC_LS_SENSORS_VALID;
        raw[c->sensor_cycle_index[s]] = cycle;
        for (size_t b = 0; b < hc_ls_sensors[s].count; b++) {
            const hc_signal *sig = &m->signals[c->sensor_signal[s][b]];
            double x = clamp_to(sig, c->model.r[hc_ls_sensors[s].bindings[b].index]);
            raw[c->sensor_signal[s][b]] = raw_of_double(sig, x);
        }
        send_frame(c, &c->sensors[s], raw);
    }
    if (c->tick % c->status_every == 0) send_status(c);
}

/* ---- valve ECU --------------------------------------------------------------------- */

static void drop(hc_instance *c, int reason) {
    c->frames_dropped++;
    if (reason >= 0) c->last_reject = reason;
}

/* One frame from the bus (a CAN Transmit operation of another node). */
static void receive(hc_instance *c, uint32_t id, int ide, int rtr, const uint8_t *data,
                    size_t length) {
    const hc_message *m = c->command;
    if (!ide || rtr) { /* not a 29-bit data frame */
        drop(c, -1);
        return;
    }
    const uint32_t pgn = pgn_of(id);
    if (pgn != c->command_pgn) {
        int known = 0;
        for (size_t n = 0; n < hc_message_count; n++) {
            known |= pgn_of(hc_messages[n].frame_id) == pgn;
        }
        if (!known) drop(c, -1); /* unknown identifier */
        return;                  /* else another node's broadcast: not ours to act on */
    }
    if ((id & 0xFFu) != (m->frame_id & 0xFFu)) {
        drop(c, HC_LS_REASON_SOURCE_ADDRESS);
        return;
    }
    /* E2E_P01Check: MaxDeltaCounter grows by one at every check of new data */
    if (c->max_delta < 14) c->max_delta++;
    if (length != m->dlc || !hc_p01_check(data, m->dlc, m->data_id)) {
        drop(c, HC_LS_REASON_E2E_CRC);
        return;
    }
    const long counter = data[1] & 0x0F;
    if (c->last_counter >= 0) {
        const long delta = ((counter - c->last_counter) % 15 + 15) % 15;
        if (delta == 0) {
            drop(c, HC_LS_REASON_E2E_COUNTER);
            return;
        }
        if (delta > c->max_delta) { /* re-synced on this frame */
            c->last_counter = counter;
            c->max_delta = HC_LS_MAX_DELTA_INIT;
            drop(c, HC_LS_REASON_E2E_COUNTER);
            return;
        }
    }
    c->last_counter = counter;
    c->max_delta = HC_LS_MAX_DELTA_INIT;
    int64_t raw[HC_MAX_SIGNALS];
    m->unpack(raw, data);
    for (size_t n = 0; n < m->nsignals; n++) {
        const double v = physical(&m->signals[n], raw[n]);
        if (!(m->signals[n].rx_low <= v && v <= m->signals[n].rx_high)) {
            drop(c, HC_LS_REASON_INVALID_VALUE);
            return;
        }
    }
    const long long echo = raw[c->command_echo_index];
    if (echo != c->tick % 256 || c->have_taken) { /* answers another sensor set: stale */
        c->commands_stale++;
        return;
    }
    const int active = c->has_mode && raw[c->command_mode_index] == HC_LS_MODE_ACTIVE;
    for (size_t n = 0; n < HC_LS_NCOMMAND; n++) {
        c->taken[n] = active ? physical(&m->signals[c->command_signal[n]], raw[c->command_signal[n]])
                             : hc_ls_neutral[n];
    }
    c->have_taken = 1;
    c->commands_accepted++;
}

/* The valve ECU's decision before a step: the command taken, or hold, or neutral on
 * timeout (node.py Bridge._valve_update). */
static void valve_update(hc_instance *c) {
    const int previous = c->valve_state;
    if (c->have_taken) {
        c->last_valid_tick = c->tick;
        c->last_reject = -1;
        memcpy(c->applied, c->taken, sizeof c->applied);
        c->valve_state = HC_LS_STATE_DEVICE_ACTIVE;
        c->fault_reason = HC_LS_REASON_NONE;
        c->took_in_cycle = 1;
    } else {
        if (c->last_valid_tick < 0 || c->tick - c->last_valid_tick >= c->timeout_ticks) {
            memcpy(c->applied, hc_ls_neutral, sizeof c->applied);
            if (c->last_valid_tick >= 0) {
                c->valve_state = HC_LS_STATE_FAULT_DISABLED;
                c->fault_reason = c->last_reject >= 0 ? c->last_reject : HC_LS_REASON_TIMEOUT;
            }
        }
    }
    if (c->valve_state != previous) {
        if (c->valve_state == HC_LS_STATE_FAULT_DISABLED) c->safe_state_entries++;
        send_status(c);
    }
    for (size_t n = 0; n < HC_LS_NCOMMAND; n++) {
        c->model.r[hc_ls_command[n].index] = c->applied[n];
    }
}

/* A corrupt operation: counted, and answered by a Format Error operation carrying it (its
 * first bytes) at the next communication point. */
static void format_error(hc_instance *c, const fmi3UInt8 *op, size_t size) {
    c->format_errors++;
    c->bad_op_size = size < sizeof c->bad_op ? size : sizeof c->bad_op;
    memcpy(c->bad_op, op, c->bad_op_size);
}

/* One operation of Rx_Data. */
static void on_operation(hc_instance *c, const fmi3LsBusOperationHeader *op) {
    hc_frame f;
    switch (op->opCode) {
        case FMI3_LS_BUS_CAN_OP_CAN_TRANSMIT: {
            const fmi3LsBusCanOperationCanTransmit *t = (const fmi3LsBusCanOperationCanTransmit *)op;
            if (op->length < sizeof *t || op->length != sizeof *t + t->dataLength) {
                format_error(c, (const fmi3UInt8 *)op, op->length);
                return;
            }
            receive(c, t->id, t->ide, t->rtr, t->data, t->dataLength);
            return;
        }
        case FMI3_LS_BUS_CAN_OP_CONFIRM: {
            const fmi3LsBusCanOperationConfirm *k = (const fmi3LsBusCanOperationConfirm *)op;
            if (take(&c->unconfirmed, k->id, &f)) c->confirmed++;
            return;
        }
        case FMI3_LS_BUS_CAN_OP_ARBITRATION_LOST: {
            const fmi3LsBusCanOperationArbitrationLost *a =
                (const fmi3LsBusCanOperationArbitrationLost *)op;
            c->arbitration_lost++;
            if (take(&c->unconfirmed, a->id, &f)) push(c, &c->pending, &f); /* try again */
            return;
        }
        case FMI3_LS_BUS_CAN_OP_BUS_ERROR: {
            const fmi3LsBusCanOperationBusError *e = (const fmi3LsBusCanOperationBusError *)op;
            c->bus_errors++;
            if (e->isSender == FMI3_LS_BUS_TRUE && take(&c->unconfirmed, e->id, &f)) {
                push(c, &c->pending, &f);
            }
            return;
        }
        case FMI3_LS_BUS_OP_FORMAT_ERROR:
            c->format_errors++; /* another node could not parse ours: counted, not answered */
            return;
        case FMI3_LS_BUS_CAN_OP_CONFIGURATION:
        case FMI3_LS_BUS_CAN_OP_STATUS:
        case FMI3_LS_BUS_CAN_OP_WAKEUP:
            return; /* the bus simulation's business: nothing for these ECUs to do */
        default:
            format_error(c, (const fmi3UInt8 *)op, op->length);
            return;
    }
}

static void on_rx_data(hc_instance *c, const fmi3UInt8 *data, size_t size) {
    /* operations are packed, little-endian (x86, as the headers assume) */
    size_t pos = 0;
    fmi3LsBusOperationHeader *op = NULL;
    fmi3UInt8 *buffer = (fmi3UInt8 *)data; /* the macro's pointer type; read only here */
    while (pos < size) {
        if (((size - pos) >= sizeof(fmi3LsBusOperationHeader)) &&
            ((fmi3LsBusOperationHeader *)(buffer + pos))->length < sizeof(fmi3LsBusOperationHeader)) {
            /* a length that cannot be: the rest cannot be parsed */
            format_error(c, buffer + pos, size - pos);
            return;
        }
        /* the macro is a bare conditional expression: parenthesised before negation */
        if (!(FMI3_LS_BUS_READ_NEXT_OPERATION_DIRECT(buffer, size, pos, op))) {
            format_error(c, buffer + pos, size - pos);
            return;
        }
        on_operation(c, op);
    }
}

/* ---- variables ----------------------------------------------------------------------- */

static const hc_var_info *plant_var(fmi3ValueReference vr) {
    if (vr >= 1 && vr <= HC_NVARS) return &hc_var_table[vr - 1];
    return NULL;
}

static int is_command_input(const hc_var_info *v) {
    for (size_t n = 0; n < HC_LS_NCOMMAND; n++) {
        if (v->type == HC_REAL && v->vr == hc_ls_command[n].index) return 1;
    }
    return 0;
}

static double *ecu_parameter(hc_instance *c, fmi3ValueReference vr) {
    switch (vr) {
        case HC_LS_VR_CYCLE_PERIOD: return &c->cycle_period_s;
        case HC_LS_VR_COMMAND_TIMEOUT: return &c->command_timeout_s;
        case HC_LS_VR_STATUS_PERIOD: return &c->status_period_s;
        default: return NULL;
    }
}

static int *ecu_count(hc_instance *c, fmi3ValueReference vr) {
    switch (vr) {
        case HC_LS_VR_VALVE_STATE: return &c->valve_state;
        case HC_LS_VR_FAULT_REASON: return &c->fault_reason;
        case HC_LS_VR_COMMANDS_ACCEPTED: return &c->commands_accepted;
        case HC_LS_VR_COMMANDS_STALE: return &c->commands_stale;
        case HC_LS_VR_COMMANDS_MISSING: return &c->commands_missing;
        case HC_LS_VR_FRAMES_DROPPED: return &c->frames_dropped;
        case HC_LS_VR_CONFIRMED: return &c->confirmed;
        case HC_LS_VR_ARBITRATION_LOST: return &c->arbitration_lost;
        case HC_LS_VR_BUS_ERRORS: return &c->bus_errors;
        case HC_LS_VR_FORMAT_ERRORS: return &c->format_errors;
        case HC_LS_VR_TX_OVERFLOW: return &c->tx_overflow;
        case HC_LS_VR_SAFE_STATE_ENTRIES: return &c->safe_state_entries;
        default: return NULL;
    }
}

static void set_start_values(hc_instance *c) {
    for (size_t n = 0; n < HC_NVARS; n++) {
        const hc_var_info *v = &hc_var_table[n];
        switch (v->type) {
            case HC_REAL: c->model.r[v->vr] = v->start; break;
            case HC_INTEGER: c->model.i[v->vr] = (int)v->start; break;
            case HC_BOOLEAN: c->model.b[v->vr] = v->start != 0.0; break;
        }
    }
    c->cycle_period_s = HC_LS_CYCLE_PERIOD_START;
    c->command_timeout_s = HC_LS_COMMAND_TIMEOUT_START;
    c->status_period_s = HC_LS_STATUS_PERIOD_START;
    c->bus_notifications = 0;
}

static int parameter_phase(hc_instance *c) { return (c->state & (ST_INSTANTIATED | ST_INIT_MODE)) != 0; }

/* A settable plant variable `v` <- value, with the FMI 2.0 FMU's checks. */
static int set_plant(hc_instance *c, const char *fn, const hc_var_info *v, double value) {
    if (v->causality == HC_OUTPUT || v->causality == HC_LOCAL || is_command_input(v)) {
        log_error(c, "%s: %s is not settable here", fn, v->name);
        return 0;
    }
    if (v->causality == HC_PARAMETER && !parameter_phase(c)) {
        log_error(c, "%s: parameter %s can only be set before initialization ends", fn, v->name);
        return 0;
    }
    if (!isfinite(value) || value < v->min || value > v->max) {
        log_error(c, "%s: %s = %g is not finite or outside [%g, %g]", fn, v->name, value, v->min,
                  v->max);
        return 0;
    }
    switch (v->type) {
        case HC_REAL: c->model.r[v->vr] = value; break;
        case HC_INTEGER: c->model.i[v->vr] = (int)value; break;
        case HC_BOOLEAN: c->model.b[v->vr] = value != 0.0; break;
    }
    return 1;
}

/* ---- instance life ------------------------------------------------------------------- */

static int bind_machine(hc_instance *c) {
    size_t idx;
    for (size_t s = 0; s < HC_LS_NSENSOR; s++) {
        const hc_message *m = find_message(hc_ls_sensors[s].message);
        if (m == NULL || m->profile != 1 || m->dlc > HC_LS_MAX_DLC) return 0;
        c->sensors[s].msg = m;
        c->sensors[s].counter = 0;
        if (!find_signal(m, "SensorStatus", &c->sensor_status_index[s])) return 0;
        if (!find_signal(m, "Cycle", &c->sensor_cycle_index[s])) return 0;
        for (size_t b = 0; b < hc_ls_sensors[s].count; b++) {
            if (!find_signal(m, hc_ls_sensors[s].bindings[b].signal, &c->sensor_signal[s][b])) return 0;
        }
    }
    const hc_message *st = find_message(HC_LS_STATUS);
    if (st == NULL || st->profile != 1 || st->dlc > HC_LS_MAX_DLC) return 0;
    c->status.msg = st;
    c->status.counter = 0;
    if (!find_signal(st, "State", &c->status_state_index)) return 0;
    if (!find_signal(st, "FaultReason", &c->status_reason_index)) return 0;
    if (!find_signal(st, "DroppedFrames", &c->status_dropped_index)) return 0;
    for (size_t n = 0; n < HC_LS_NAPPLIED; n++) {
        if (!find_signal(st, hc_ls_applied[n].signal, &c->status_applied_index[n])) return 0;
    }
    c->command = find_message(HC_LS_COMMAND);
    if (c->command == NULL || c->command->profile != 1) return 0;
    c->command_pgn = pgn_of(c->command->frame_id);
    for (size_t n = 0; n < HC_LS_NCOMMAND; n++) {
        if (!find_signal(c->command, hc_ls_command[n].signal, &c->command_signal[n])) return 0;
    }
    c->has_mode = find_signal(c->command, "Mode", &c->command_mode_index);
    if (!find_signal(c->command, "CycleEcho", &idx)) return 0;
    c->command_echo_index = idx;
    return 1;
}

static void reset_ecus(hc_instance *c) {
    c->tick = 0;
    c->last_counter = -1;
    c->max_delta = HC_LS_MAX_DELTA_INIT;
    memcpy(c->applied, hc_ls_neutral, sizeof c->applied);
    c->have_taken = 0;
    c->took_in_cycle = 0;
    c->last_valid_tick = -1;
    c->last_reject = -1;
    c->valve_state = HC_LS_STATE_NOT_READY;
    c->fault_reason = HC_LS_REASON_NONE;
    c->commands_accepted = c->commands_stale = c->commands_missing = c->frames_dropped = 0;
    c->confirmed = c->arbitration_lost = c->bus_errors = c->format_errors = c->tx_overflow = 0;
    c->safe_state_entries = 0;
    c->pending.count = 0;
    c->unconfirmed.count = 0;
    c->tx_clock = c->rx_clock = 0;
    c->configured = 0;
    c->bad_op_size = 0;
    for (size_t s = 0; s < HC_LS_NSENSOR; s++) c->sensors[s].counter = 0;
    c->status.counter = 0;
    FMI3_LS_BUS_BUFFER_INFO_INIT(&c->tx_info, c->tx_buffer, sizeof c->tx_buffer);
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    hc_instance *c = (hc_instance *)instance;
    (void)nCategories;
    (void)categories;
    if (!allowed(c, "fmi3SetDebugLogging", ST_ANY_ALIVE)) return fmi3Error;
    c->logging_on = loggingOn;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    if (logMessage != NULL) {
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateModelExchange: this FMU supports Co-Simulation only");
    }
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance);

fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    if (logMessage == NULL) return NULL;
    if (instantiationToken == NULL || strcmp(instantiationToken, HC_GUID) != 0) {
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateCoSimulation: instantiationToken does not match this binary");
        return NULL;
    }
    const char *name = instanceName != NULL ? instanceName : "";
    hc_instance *c = (hc_instance *)calloc(1, sizeof *c);
    if (c == NULL) return NULL;
    c->instance_name = (char *)malloc(strlen(name) + 1);
    c->nx = plant_state_count();
    c->model.r = (double *)calloc(HC_NR + 1, sizeof(double));
    c->model.i = (int *)calloc(HC_NI + 1, sizeof(int));
    c->model.b = (int *)calloc(HC_NB + 1, sizeof(int));
    c->model.x = (double *)calloc(c->nx + 1, sizeof(double));
    c->k = (double *)calloc(4 * c->nx + 1, sizeof(double));
    c->xtmp = (double *)calloc(c->nx + 1, sizeof(double));
    c->model.user = calloc(plant_user_size() + 1, 1);
    if (c->instance_name == NULL || c->model.r == NULL || c->model.i == NULL ||
        c->model.b == NULL || c->model.x == NULL || c->k == NULL || c->xtmp == NULL ||
        c->model.user == NULL) {
        fmi3FreeInstance(c);
        return NULL;
    }
    strcpy(c->instance_name, name);
    c->env = instanceEnvironment;
    c->logger = logMessage;
    c->logging_on = loggingOn;
    c->event_mode_used = eventModeUsed;
    c->model.impl = c;
    if (!bind_machine(c)) {
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateCoSimulation: the machine table does not match the codec");
        fmi3FreeInstance(c);
        return NULL;
    }
    c->state = ST_INSTANTIATED;
    set_start_values(c);
    reset_ecus(c);
    return c;
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    if (logMessage != NULL) {
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: this FMU supports Co-Simulation only");
    }
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    hc_instance *c = (hc_instance *)instance;
    if (c == NULL) return;
    free(c->model.r);
    free(c->model.i);
    free(c->model.b);
    free(c->model.x);
    free(c->model.user);
    free(c->k);
    free(c->xtmp);
    free(c->instance_name);
    free(c);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    hc_instance *c = (hc_instance *)instance;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (!allowed(c, "fmi3EnterInitializationMode", ST_INSTANTIATED)) return fmi3Error;
    if (!isfinite(startTime)) {
        log_error(c, "fmi3EnterInitializationMode: start time %g is not finite", startTime);
        return fail(c);
    }
    c->start_time = startTime;
    c->model.time_s = startTime;
    c->state = ST_INIT_MODE;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3ExitInitializationMode", ST_INIT_MODE)) return fmi3Error;
    if (!(c->cycle_period_s > 0.0) || !(c->command_timeout_s > 0.0) || !(c->status_period_s > 0.0)) {
        log_error(c, "fmi3ExitInitializationMode: the ECU periods must be positive");
        return fail(c);
    }
    if (plant_initialize(&c->model) != 0) return fail(c);
    if (!(plant_max_substep(&c->model) > 0.0)) {
        log_error(c, "fmi3ExitInitializationMode: the maximum sub-step must be positive");
        return fail(c);
    }
    /* node.py: timeout_ticks = max(1, ceil(timeout / dt - 1e-9)),
     * status_every = max(1, round(STATUS_EVERY_S / dt)) (round half to even) */
    c->timeout_ticks = (long long)ceil(c->command_timeout_s / c->cycle_period_s - 1e-9);
    if (c->timeout_ticks < 1) c->timeout_ticks = 1;
    c->status_every = (long long)nearbyint(c->status_period_s / c->cycle_period_s);
    if (c->status_every < 1) c->status_every = 1;
    reset_ecus(c);
    memcpy(c->applied, hc_ls_neutral, sizeof c->applied);
    for (size_t n = 0; n < HC_LS_NCOMMAND; n++) c->model.r[hc_ls_command[n].index] = c->applied[n];
    plant_outputs(&c->model, c->model.x);
    send_sensors(c); /* the sensor set of cycle 0 */
    if (c->event_mode_used) {
        c->state = ST_EVENT_MODE;
        publish(c);
    } else {
        c->state = ST_STEP_MODE;
    }
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3EnterEventMode", ST_STEP_MODE)) return fmi3Error;
    if (!c->event_mode_used) {
        log_error(c, "fmi3EnterEventMode: instantiated with eventModeUsed = false");
        return fail(c);
    }
    c->state = ST_EVENT_MODE;
    publish(c);
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3Terminate", ST_EVENT_MODE | ST_STEP_MODE | ST_INIT_MODE)) return fmi3Error;
    c->state = ST_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    hc_instance *c = (hc_instance *)instance;
    if (c == NULL) return fmi3Error;
    memset(c->model.x, 0, c->nx * sizeof(double));
    set_start_values(c);
    reset_ecus(c);
    c->model.time_s = 0.0;
    c->start_time = 0.0;
    c->state = ST_INSTANTIATED;
    return fmi3OK;
}

/* ---- getters and setters ------------------------------------------------------------- */

static int arguments_ok(hc_instance *c, const char *fn, const fmi3ValueReference vr[], size_t nvr,
                        const void *values, size_t nvalues) {
    if (c == NULL) return 0;
    if (nvr > 0 && (vr == NULL || values == NULL)) {
        log_error(c, "%s: null argument", fn);
        return 0;
    }
    if (nvalues != nvr) {
        log_error(c, "%s: %zu values for %zu value references (no arrays here)", fn, nvalues, nvr);
        return 0;
    }
    return 1;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          fmi3Float64 values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!arguments_ok(c, "fmi3GetFloat64", vr, nvr, values, nValues)) return c ? fail(c) : fmi3Error;
    for (size_t n = 0; n < nvr; n++) {
        const hc_var_info *v = plant_var(vr[n]);
        double *p = ecu_parameter(c, vr[n]);
        if (v != NULL && v->type == HC_REAL) {
            values[n] = c->model.r[v->vr];
        } else if (p != NULL) {
            values[n] = *p;
        } else if (vr[n] == 0) {
            values[n] = c->model.time_s; /* the independent variable */
        } else {
            log_error(c, "fmi3GetFloat64: unknown value reference %u", vr[n]);
            return fail(c);
        }
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Float64 values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3SetFloat64", ST_INSTANTIATED | ST_INIT_MODE | ST_EVENT_MODE | ST_STEP_MODE))
        return fmi3Error;
    if (!arguments_ok(c, "fmi3SetFloat64", vr, nvr, values, nValues)) return fail(c);
    for (size_t n = 0; n < nvr; n++) {
        const hc_var_info *v = plant_var(vr[n]);
        double *p = ecu_parameter(c, vr[n]);
        if (v != NULL && v->type == HC_REAL) {
            if (!set_plant(c, "fmi3SetFloat64", v, values[n])) return fail(c);
        } else if (p != NULL && parameter_phase(c) && isfinite(values[n]) && values[n] > 0.0) {
            *p = values[n];
        } else {
            log_error(c, "fmi3SetFloat64: value reference %u cannot be set to %g now", vr[n],
                      values[n]);
            return fail(c);
        }
    }
    return fmi3OK;
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        fmi3Int32 values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!arguments_ok(c, "fmi3GetInt32", vr, nvr, values, nValues)) return c ? fail(c) : fmi3Error;
    for (size_t n = 0; n < nvr; n++) {
        const hc_var_info *v = plant_var(vr[n]);
        int *p = ecu_count(c, vr[n]);
        if (v != NULL && v->type == HC_INTEGER) {
            values[n] = c->model.i[v->vr];
        } else if (p != NULL) {
            values[n] = *p;
        } else {
            log_error(c, "fmi3GetInt32: unknown value reference %u", vr[n]);
            return fail(c);
        }
    }
    return fmi3OK;
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Int32 values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3SetInt32", ST_INSTANTIATED | ST_INIT_MODE | ST_EVENT_MODE | ST_STEP_MODE))
        return fmi3Error;
    if (!arguments_ok(c, "fmi3SetInt32", vr, nvr, values, nValues)) return fail(c);
    for (size_t n = 0; n < nvr; n++) {
        const hc_var_info *v = plant_var(vr[n]);
        if (v == NULL || v->type != HC_INTEGER || !set_plant(c, "fmi3SetInt32", v, values[n])) {
            log_error(c, "fmi3SetInt32: value reference %u cannot be set", vr[n]);
            return fail(c);
        }
    }
    return fmi3OK;
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          fmi3Boolean values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!arguments_ok(c, "fmi3GetBoolean", vr, nvr, values, nValues)) return c ? fail(c) : fmi3Error;
    for (size_t n = 0; n < nvr; n++) {
        if (vr[n] == HC_LS_VR_BUS_NOTIFICATIONS) {
            values[n] = c->bus_notifications != 0;
            continue;
        }
        const hc_var_info *v = plant_var(vr[n]);
        if (v == NULL || v->type != HC_BOOLEAN) {
            log_error(c, "fmi3GetBoolean: unknown value reference %u", vr[n]);
            return fail(c);
        }
        values[n] = c->model.b[v->vr] != 0;
    }
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Boolean values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3SetBoolean", ST_INSTANTIATED | ST_INIT_MODE | ST_EVENT_MODE | ST_STEP_MODE))
        return fmi3Error;
    if (!arguments_ok(c, "fmi3SetBoolean", vr, nvr, values, nValues)) return fail(c);
    for (size_t n = 0; n < nvr; n++) {
        if (vr[n] == HC_LS_VR_BUS_NOTIFICATIONS && parameter_phase(c)) {
            c->bus_notifications = values[n] != fmi3False;
            continue;
        }
        const hc_var_info *v = plant_var(vr[n]);
        if (v == NULL || v->type != HC_BOOLEAN ||
            !set_plant(c, "fmi3SetBoolean", v, values[n] ? 1.0 : 0.0)) {
            log_error(c, "fmi3SetBoolean: value reference %u cannot be set", vr[n]);
            return fail(c);
        }
    }
    return fmi3OK;
}

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!arguments_ok(c, "fmi3GetBinary", vr, nvr, values, nValues)) return c ? fail(c) : fmi3Error;
    for (size_t n = 0; n < nvr; n++) {
        if (vr[n] != HC_LS_VR_TX_DATA) {
            log_error(c, "fmi3GetBinary: value reference %u is not Tx_Data", vr[n]);
            return fail(c);
        }
        values[n] = c->tx_buffer;
        valueSizes[n] = (size_t)FMI3_LS_BUS_BUFFER_LENGTH(&c->tx_info);
    }
    return fmi3OK;
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3SetBinary", ST_INIT_MODE | ST_EVENT_MODE)) return fmi3Error;
    if (!arguments_ok(c, "fmi3SetBinary", vr, nvr, values, nValues)) return fail(c);
    for (size_t n = 0; n < nvr; n++) {
        if (vr[n] != HC_LS_VR_RX_DATA) {
            log_error(c, "fmi3SetBinary: value reference %u is not Rx_Data", vr[n]);
            return fail(c);
        }
        if (valueSizes[n] > 0 && values[n] == NULL) {
            log_error(c, "fmi3SetBinary: null Rx_Data");
            return fail(c);
        }
        on_rx_data(c, values[n], valueSizes[n]);
    }
    return fmi3OK;
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        fmi3Clock values[]) {
    hc_instance *c = (hc_instance *)instance;
    if (!arguments_ok(c, "fmi3GetClock", vr, nvr, values, nvr)) return c ? fail(c) : fmi3Error;
    for (size_t n = 0; n < nvr; n++) {
        if (vr[n] == HC_LS_VR_TX_CLOCK) {
            values[n] = c->tx_clock ? fmi3ClockActive : fmi3ClockInactive;
            c->tx_clock = 0; /* an output clock's tick is reported once */
        } else {
            log_error(c, "fmi3GetClock: value reference %u is not an output clock", vr[n]);
            return fail(c);
        }
    }
    return fmi3OK;
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Clock values[]) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3SetClock", ST_EVENT_MODE)) return fmi3Error;
    if (!arguments_ok(c, "fmi3SetClock", vr, nvr, values, nvr)) return fail(c);
    for (size_t n = 0; n < nvr; n++) {
        if (vr[n] != HC_LS_VR_RX_CLOCK) {
            log_error(c, "fmi3SetClock: value reference %u is not Rx_Clock", vr[n]);
            return fail(c);
        }
        c->rx_clock = values[n] == fmi3ClockActive;
    }
    return fmi3OK;
}

/* ---- the types and functions this FMU does not have ---------------------------------- */

static fmi3Status unsupported(fmi3Instance instance, const char *fn) {
    hc_instance *c = (hc_instance *)instance;
    if (c != NULL) log_error(c, "%s is not supported by this FMU", fn);
    return fmi3Error;
}

#define NO_VARIABLES_OF(TYPE)                                                                  \
    fmi3Status fmi3Get##TYPE(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, \
                             fmi3##TYPE values[], size_t nValues) {                            \
        (void)vr;                                                                              \
        (void)values;                                                                          \
        (void)nValues;                                                                         \
        return nvr == 0 ? fmi3OK : unsupported(instance, "fmi3Get" #TYPE);                     \
    }                                                                                          \
    fmi3Status fmi3Set##TYPE(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, \
                             const fmi3##TYPE values[], size_t nValues) {                      \
        (void)vr;                                                                              \
        (void)values;                                                                          \
        (void)nValues;                                                                         \
        return nvr == 0 ? fmi3OK : unsupported(instance, "fmi3Set" #TYPE);                     \
    }

NO_VARIABLES_OF(Float32)
NO_VARIABLES_OF(Int8)
NO_VARIABLES_OF(UInt8)
NO_VARIABLES_OF(Int16)
NO_VARIABLES_OF(UInt16)
NO_VARIABLES_OF(UInt32)
NO_VARIABLES_OF(Int64)
NO_VARIABLES_OF(UInt64)
NO_VARIABLES_OF(String)

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance,
                                               fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference;
    (void)nDependencies;
    return unsupported(instance, "fmi3GetNumberOfVariableDependencies");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    return unsupported(instance, "fmi3GetVariableDependencies");
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *s) {
    (void)s;
    return unsupported(instance, "fmi3GetFMUState");
}
fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState s) {
    (void)s;
    return unsupported(instance, "fmi3SetFMUState");
}
fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *s) {
    (void)s;
    return unsupported(instance, "fmi3FreeFMUState");
}
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState s, size_t *size) {
    (void)s;
    (void)size;
    return unsupported(instance, "fmi3SerializedFMUStateSize");
}
fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState s, fmi3Byte b[], size_t n) {
    (void)s;
    (void)b;
    (void)n;
    return unsupported(instance, "fmi3SerializeFMUState");
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte b[], size_t n,
                                   fmi3FMUState *s) {
    (void)b;
    (void)n;
    (void)s;
    return unsupported(instance, "fmi3DeserializeFMUState");
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference u[],
                                        size_t nu, const fmi3ValueReference k[], size_t nk,
                                        const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)u;
    (void)nu;
    (void)k;
    (void)nk;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetDirectionalDerivative");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference u[],
                                    size_t nu, const fmi3ValueReference k[], size_t nk,
                                    const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)u;
    (void)nu;
    (void)k;
    (void)nk;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetAdjointDerivative");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3EnterConfigurationMode");
}
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3ExitConfigurationMode");
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[],
                                  size_t nvr, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    (void)vr;
    (void)nvr;
    (void)intervals;
    (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalDecimal (the clocks are triggered)");
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)vr;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalFraction (the clocks are triggered)");
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               fmi3Float64 shifts[]) {
    (void)vr;
    (void)nvr;
    (void)shifts;
    return unsupported(instance, "fmi3GetShiftDecimal");
}
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3GetShiftFraction");
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  const fmi3Float64 intervals[]) {
    (void)vr;
    (void)nvr;
    (void)intervals;
    return unsupported(instance, "fmi3SetIntervalDecimal");
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[],
                                   size_t nvr, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)vr;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3SetIntervalFraction");
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               const fmi3Float64 shifts[]) {
    (void)vr;
    (void)nvr;
    (void)shifts;
    return unsupported(instance, "fmi3SetShiftDecimal");
}
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    return unsupported(instance, "fmi3SetShiftFraction");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3EvaluateDiscreteStates", ST_EVENT_MODE)) return fmi3Error;
    return fmi3OK;
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3UpdateDiscreteStates", ST_EVENT_MODE)) return fmi3Error;
    /* what Rx_Data carried was taken as it was set; nothing iterates here */
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = fmi3False;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = fmi3False;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3EnterContinuousTimeMode");
}
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    return unsupported(instance, "fmi3CompletedIntegratorStep");
}
fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    (void)time;
    return unsupported(instance, "fmi3SetTime");
}
fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 x[], size_t nx) {
    (void)x;
    (void)nx;
    return unsupported(instance, "fmi3SetContinuousStates");
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 d[], size_t n) {
    (void)d;
    (void)n;
    return unsupported(instance, "fmi3GetContinuousStateDerivatives");
}
fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 e[], size_t n) {
    (void)e;
    (void)n;
    return unsupported(instance, "fmi3GetEventIndicators");
}
fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t n) {
    (void)x;
    (void)n;
    return unsupported(instance, "fmi3GetContinuousStates");
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t n) {
    (void)x;
    (void)n;
    return unsupported(instance, "fmi3GetNominalsOfContinuousStates");
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *n) {
    (void)n;
    return unsupported(instance, "fmi3GetNumberOfEventIndicators");
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *n) {
    (void)n;
    return unsupported(instance, "fmi3GetNumberOfContinuousStates");
}

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    hc_instance *c = (hc_instance *)instance;
    if (!allowed(c, "fmi3EnterStepMode", ST_EVENT_MODE)) return fmi3Error;
    FMI3_LS_BUS_BUFFER_INFO_RESET(&c->tx_info); /* Tx_Data was read in the event */
    c->tx_clock = 0;
    c->rx_clock = 0;
    c->state = ST_STEP_MODE;
    return fmi3OK;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vr[],
                                    size_t nvr, const fmi3Int32 order[], fmi3Float64 values[],
                                    size_t nValues) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)values;
    (void)nValues;
    return unsupported(instance, "fmi3GetOutputDerivatives");
}

#if !HC_PLANT_INTEGRATOR
/* One RK4 step of size h from m->x, in place (hc_fmi2.c's, operation for operation). */
static void rk4(hc_instance *c, double h) {
    const size_t nx = c->nx;
    double *x = c->model.x;
    double *k1 = c->k, *k2 = c->k + nx, *k3 = c->k + 2 * nx, *k4 = c->k + 3 * nx;
    double *xt = c->xtmp;
    plant_derivatives(&c->model, x, k1);
    for (size_t n = 0; n < nx; n++) xt[n] = x[n] + 0.5 * h * k1[n];
    plant_derivatives(&c->model, xt, k2);
    for (size_t n = 0; n < nx; n++) xt[n] = x[n] + 0.5 * h * k2[n];
    plant_derivatives(&c->model, xt, k3);
    for (size_t n = 0; n < nx; n++) xt[n] = x[n] + h * k3[n];
    plant_derivatives(&c->model, xt, k4);
    for (size_t n = 0; n < nx; n++) x[n] += h / 6.0 * (k1[n] + 2.0 * k2[n] + 2.0 * k3[n] + k4[n]);
    plant_project(&c->model, x);
}
#endif

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    hc_instance *c = (hc_instance *)instance;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!allowed(c, "fmi3DoStep", ST_STEP_MODE)) return fmi3Error;
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = c->model.time_s;
    const double h = communicationStepSize;
    if (!isfinite(h) || h <= 0.0 || !isfinite(currentCommunicationPoint)) {
        log_error(c, "fmi3DoStep: step size %g at t = %g is not a positive finite number", h,
                  currentCommunicationPoint);
        return fail(c);
    }
    const double tol = 1e-9 * (1.0 + fabs(c->model.time_s));
    if (fabs(currentCommunicationPoint - c->model.time_s) > tol) {
        log_error(c, "fmi3DoStep: communication point %.12g does not match the FMU time %.12g",
                  currentCommunicationPoint, c->model.time_s);
        return fail(c);
    }
    /* the valve ECU decides at the start of each cycle, and when a command came since */
    const double t_cycle = c->start_time + (double)c->tick * c->cycle_period_s;
    const double ctol = 1e-9 * (1.0 + fabs(t_cycle));
    if (fabs(currentCommunicationPoint - t_cycle) <= ctol || c->have_taken) {
        valve_update(c);
        c->have_taken = 0;
    }
    const double dt_max = plant_max_substep(&c->model);
    long nsub = (long)ceil(h / dt_max - 1e-9);
    if (nsub < 1) nsub = 1;
    const double dt = h / (double)nsub;
#if HC_PLANT_INTEGRATOR
    for (long n = 0; n < nsub; n++) plant_step(&c->model, c->model.x, dt);
#else
    for (long n = 0; n < nsub; n++) rk4(c, dt);
#endif
    for (size_t n = 0; n < c->nx; n++) {
        if (!isfinite(c->model.x[n])) {
            log_error(c, "fmi3DoStep: state %zu became non-finite at t = %g", n,
                      currentCommunicationPoint + h);
            return fail(c);
        }
    }
    c->model.time_s = currentCommunicationPoint + h;
    plant_outputs(&c->model, c->model.x);
    const double t_next = c->start_time + (double)(c->tick + 1) * c->cycle_period_s;
    if (c->model.time_s >= t_next - 1e-9 * (1.0 + fabs(t_next))) {
        if (!c->took_in_cycle) c->commands_missing++;
        c->took_in_cycle = 0;
        c->tick++; /* a cycle boundary: the next sensor set */
        send_sensors(c);
    }
    if (lastSuccessfulTime) *lastSuccessfulTime = c->model.time_s;
    if (eventHandlingNeeded) *eventHandlingNeeded = c->pending.count > 0 && c->event_mode_used;
    return fmi3OK;
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference;
    (void)activationTime;
    return unsupported(instance, "fmi3ActivateModelPartition");
}
