/* Tables of the compiled codec: one hc_message per compiled DBC message.
 *
 * can_bridge/protocol/cgen.py generates them (hc_tables.c) from the DBC files at
 * build time, next to cantools' own pack/unpack code; hc_ccodec.c reads them. */
#ifndef HC_CODEC_H
#define HC_CODEC_H

#include <stddef.h>
#include <stdint.h>

/* Most signals a compiled message may have (a classic frame has 64 bits). */
#define HC_MAX_SIGNALS 64

typedef struct {
    int64_t raw;
    const char *name;
} hc_choice;

typedef struct {
    const char *name;
    int payload;        /* 0 for the E2E header's signals */
    int int_valued;     /* cantools decodes it to an int (identity or integer scaling) */
    int identity;       /* scale 1, offset 0 */
    int64_t iscale;     /* integer scale and offset when int_valued */
    int64_t ioffset;
    double scale;
    double offset;
    double minimum;     /* DBC range, physical */
    double maximum;
    double rx_low;      /* receive range: minimum - |scale|/2 .. maximum + |scale|/2 */
    double rx_high;
    int64_t raw_min;    /* what the signal's bits hold */
    int64_t raw_max;
    size_t nchoices;
    const hc_choice *choices;
} hc_signal;

typedef struct {
    const char *key;    /* layout key (cgen.message_key) */
    const char *name;
    uint32_t frame_id;
    uint8_t dlc;
    uint16_t data_id;   /* E2E data ID */
    size_t nsignals;
    size_t crc_index;
    size_t counter_index;
    const hc_signal *signals;
    int (*pack)(uint8_t *dst, const int64_t *raw);
    int (*unpack)(int64_t *raw, const uint8_t *src);
    int profile;          /* E2E profile: 1 or 4 */
    size_t length_index;  /* Profile 4: its Length and DataID signals (else unused) */
    size_t data_id_index;
} hc_message;

extern const hc_message hc_messages[];
extern const size_t hc_message_count;

#endif
