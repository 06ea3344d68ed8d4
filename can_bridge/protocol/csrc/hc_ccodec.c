/* can_bridge.protocol._ccodec: the compiled codec, one call per frame.
 *
 * Physical values (a dict, as Sender.encode takes them) in, frame bytes out, and
 * frame bytes in, decoded signals out, with E2E Profile 1 or 4 on both sides. The bits
 * are packed by cantools' generated code (hc_tables.c wraps it), the scaling
 * follows cantools' own arithmetic so that the result is bit-identical to it.
 *
 * Every function here answers None whenever it is not certain to agree with the
 * Python reference path (a value out of range, a type it does not take, a frame
 * that fails a check); codec.py then runs that path, which gives the answer and
 * the message. So the compiled code only ever speeds up the frames cantools
 * would accept, and never decides a rejection. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "hc_codec.h"
#include "hc_e2e.h"
#include "hc_json.h"
#include "hc_proto.h"
#include "hc_trace.h"
#include "hc_mcapblock.h"

#define HC_MAX_EXTENDED_ID 0x1FFFFFFFu
#define HC_PDU2_THRESHOLD 240u
/* Integers beyond 2**53 are not all doubles: the reference path takes them. */
#define HC_EXACT_INT 9007199254740992LL

/* J1939 PGN of a 29-bit identifier (can_bridge/protocol/j1939.py: split_id). */
static uint32_t hc_pgn(uint32_t id)
{
    uint32_t pf = (id >> 16) & 0xFFu;
    uint32_t ps = (id >> 8) & 0xFFu;
    uint32_t dp = (id >> 24) & 0x3u;
    return pf >= HC_PDU2_THRESHOLD ? ((dp << 16) | (pf << 8) | ps) : ((dp << 16) | (pf << 8));
}

/* ------------------------------------------------------------------ the Codec type */

typedef struct {
    PyObject_HEAD
    const hc_message *msg;
    PyObject *names;   /* tuple of str, one per signal, in DBC order */
    PyObject *choices; /* tuple: dict name -> raw, or None, per signal */
    uint32_t pgn;
    uint32_t source_address;
    Py_ssize_t npayload;
} CodecObject;

static void Codec_dealloc(CodecObject *self)
{
    Py_XDECREF(self->names);
    Py_XDECREF(self->choices);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* cantools' numeric_scaled_to_raw for a float: round half to even of
 * (value - offset) / scale (nearbyint in the default rounding mode). */
static int raw_of_double(const hc_signal *sig, double value, int64_t *raw)
{
    if (!isfinite(value) || !(sig->minimum <= value && value <= sig->maximum)) {
        return 0;
    }
    double r = nearbyint((value - sig->offset) / sig->scale);
    if (!(r >= (double)sig->raw_min && r <= (double)sig->raw_max)) {
        return 0;
    }
    *raw = (int64_t)r;
    return 1;
}

/* The same for an int: identity keeps it; integer scaling divides exactly when it
 * can (cantools' divmod) and rounds the true quotient otherwise. */
static int raw_of_int(const hc_signal *sig, long long value, int64_t *raw)
{
    if (value > HC_EXACT_INT || value < -HC_EXACT_INT) {
        return 0;
    }
    double as_double = (double)value;
    if (!(sig->minimum <= as_double && as_double <= sig->maximum)) {
        return 0;
    }
    int64_t r;
    if (sig->identity) {
        r = value;
    } else if (sig->int_valued) {
        int64_t d = value - sig->ioffset;
        if (d % sig->iscale == 0) {
            r = d / sig->iscale;
        } else {
            r = (int64_t)nearbyint((double)d / (double)sig->iscale);
        }
    } else {
        r = (int64_t)nearbyint((as_double - sig->offset) / sig->scale);
    }
    if (r < sig->raw_min || r > sig->raw_max) {
        return 0;
    }
    *raw = r;
    return 1;
}

/* Raw values of a signals dict; 0 when the reference path must decide. */
static int raws_of(CodecObject *self, PyObject *signals, long counter, int64_t *raw)
{
    const hc_message *m = self->msg;
    if (!PyDict_CheckExact(signals) || PyDict_GET_SIZE(signals) != self->npayload) {
        return 0;
    }
    for (size_t i = 0; i < m->nsignals; ++i) {
        const hc_signal *sig = &m->signals[i];
        if (!sig->payload) {
            raw[i] = 0;
            continue;
        }
        PyObject *value = PyDict_GetItemWithError(signals, PyTuple_GET_ITEM(self->names, i));
        if (value == NULL) {
            PyErr_Clear();
            return 0;
        }
        if (PyFloat_Check(value)) {
            if (!raw_of_double(sig, PyFloat_AS_DOUBLE(value), &raw[i])) {
                return 0;
            }
        } else if (PyLong_CheckExact(value)) {
            int overflow = 0;
            long long v = PyLong_AsLongLongAndOverflow(value, &overflow);
            if (overflow || (v == -1 && PyErr_Occurred())) {
                PyErr_Clear();
                return 0;
            }
            if (!raw_of_int(sig, v, &raw[i])) {
                return 0;
            }
        } else if (PyUnicode_CheckExact(value)) {
            PyObject *table = PyTuple_GET_ITEM(self->choices, i);
            PyObject *number = table == Py_None ? NULL : PyDict_GetItemWithError(table, value);
            if (number == NULL) {
                PyErr_Clear();
                return 0;
            }
            raw[i] = PyLong_AsLongLong(number);
        } else {
            return 0;
        }
    }
    raw[m->crc_index] = 0;
    raw[m->counter_index] = counter;
    if (m->profile == 4) { /* written by hc_p04_protect after packing; packed as zero */
        raw[m->length_index] = 0;
        raw[m->data_id_index] = 0;
    }
    return 1;
}

PyDoc_STRVAR(Codec_encode_doc,
"encode(signals, counter, /)\n--\n\n"
"The frame bytes of ``signals`` (physical values of every payload signal, by\n"
"name) with alive counter ``counter`` and the message's E2E profile (1: CRC in\n"
"byte 0; 4: the 12-byte header); ``None``\n"
"whenever the reference path must answer (a value out of range or of a type\n"
"not handled here, a missing or unknown signal).");

static PyObject *Codec_encode(CodecObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "encode(signals, counter) takes 2 arguments");
        return NULL;
    }
    long counter = PyLong_AsLong(args[1]);
    if (counter == -1 && PyErr_Occurred()) {
        return NULL;
    }
    const long modulus = self->msg->profile == 4 ? HC_P04_COUNTER_MODULUS
                                                 : (long)HC_P01_COUNTER_INVALID;
    if (counter < 0 || counter >= modulus) {
        PyErr_Format(PyExc_ValueError, "Profile %d counter %ld outside 0..%ld",
                     self->msg->profile, counter, modulus - 1);
        return NULL;
    }
    int64_t raw[HC_MAX_SIGNALS];
    if (!raws_of(self, args[0], counter, raw)) {
        Py_RETURN_NONE;
    }
    uint8_t frame[64] = {0}; /* CAN FD: up to 64 data bytes */
    const hc_message *m = self->msg;
    if (m->pack(frame, raw) < 0) {
        Py_RETURN_NONE;
    }
    if (m->profile == 4) {
        hc_p04_protect(frame, m->dlc, m->data_id);
    } else {
        hc_p01_protect(frame, m->dlc, m->data_id);
    }
    return PyBytes_FromStringAndSize((const char *)frame, m->dlc);
}

/* The signals dict of a frame (no checks); *in_range: every value within the
 * receive range. NULL with an exception set on allocation failure. */
static PyObject *signals_of(CodecObject *self, const uint8_t *data, int *in_range)
{
    const hc_message *m = self->msg;
    int64_t raw[HC_MAX_SIGNALS];
    m->unpack(raw, data);
    PyObject *out = PyDict_New();
    if (out == NULL) {
        return NULL;
    }
    int ok = 1;
    for (size_t i = 0; i < m->nsignals; ++i) {
        const hc_signal *sig = &m->signals[i];
        PyObject *value;
        if (sig->int_valued) {
            int64_t v = raw[i] * sig->iscale + sig->ioffset;
            double as_double = (double)v;
            ok &= sig->rx_low <= as_double && as_double <= sig->rx_high;
            value = PyLong_FromLongLong(v);
        } else {
            double v = (double)raw[i] * sig->scale + sig->offset;
            ok &= sig->rx_low <= v && v <= sig->rx_high;
            value = PyFloat_FromDouble(v);
        }
        if (value == NULL || PyDict_SetItem(out, PyTuple_GET_ITEM(self->names, i), value) < 0) {
            Py_XDECREF(value);
            Py_DECREF(out);
            return NULL;
        }
        Py_DECREF(value);
    }
    *in_range = ok;
    return out;
}

/* Bytes of a bytes or bytearray object; 0 for any other type. */
static int frame_bytes(PyObject *data, const uint8_t **ptr, Py_ssize_t *length)
{
    if (PyBytes_CheckExact(data)) {
        *ptr = (const uint8_t *)PyBytes_AS_STRING(data);
        *length = PyBytes_GET_SIZE(data);
        return 1;
    }
    if (PyByteArray_CheckExact(data)) {
        *ptr = (const uint8_t *)PyByteArray_AS_STRING(data);
        *length = PyByteArray_GET_SIZE(data);
        return 1;
    }
    return 0;
}

PyDoc_STRVAR(Codec_check_doc,
"check(arbitration_id, data, /)\n--\n\n"
"``(signals, counter, in_range)`` of a frame of this message that passes the\n"
"stateless checks (PGN, source address, length, the E2E profile's check:\n"
"Profile 1 counter and CRC, Profile 4 Length, DataID and CRC): the decoded\n"
"physical values as cantools gives them, the alive counter,\n"
"and whether every value lies within its DBC range (± half an LSB). ``None``\n"
"for any other frame: the reference path says why.");

static PyObject *Codec_check(CodecObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "check(arbitration_id, data) takes 2 arguments");
        return NULL;
    }
    if (!PyLong_CheckExact(args[0])) {
        Py_RETURN_NONE;
    }
    int overflow = 0;
    long long id = PyLong_AsLongLongAndOverflow(args[0], &overflow);
    if (overflow || id < 0 || id > (long long)HC_MAX_EXTENDED_ID) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (hc_pgn((uint32_t)id) != self->pgn || ((uint32_t)id & 0xFFu) != self->source_address) {
        Py_RETURN_NONE;
    }
    const uint8_t *data;
    Py_ssize_t length;
    const hc_message *m = self->msg;
    if (!frame_bytes(args[1], &data, &length) || length != (Py_ssize_t)m->dlc) {
        Py_RETURN_NONE;
    }
    const int p04 = m->profile == 4;
    if (p04 ? !hc_p04_check(data, m->dlc, m->data_id) : !hc_p01_check(data, m->dlc, m->data_id)) {
        Py_RETURN_NONE;
    }
    int in_range = 0;
    PyObject *signals = signals_of(self, data, &in_range);
    if (signals == NULL) {
        return NULL;
    }
    PyObject *counter = PyLong_FromLong(p04 ? (long)hc_p04_counter(data) : (long)(data[1] & 0x0Fu));
    if (counter == NULL) {
        Py_DECREF(signals);
        return NULL;
    }
    PyObject *out = PyTuple_Pack(3, signals, counter, in_range ? Py_True : Py_False);
    Py_DECREF(signals);
    Py_DECREF(counter);
    return out;
}

PyDoc_STRVAR(Codec_unpack_doc,
"unpack(data, /)\n--\n\n"
"The decoded physical values of ``data`` (exactly the DLC's bytes), as cantools'\n"
"strict decode without value tables gives them, without any check; ``None`` for\n"
"another length or type.");

static PyObject *Codec_unpack(CodecObject *self, PyObject *data)
{
    const uint8_t *ptr;
    Py_ssize_t length;
    if (!frame_bytes(data, &ptr, &length) || length != (Py_ssize_t)self->msg->dlc) {
        Py_RETURN_NONE;
    }
    int in_range = 0;
    return signals_of(self, ptr, &in_range);
}

static PyObject *Codec_repr(CodecObject *self)
{
    return PyUnicode_FromFormat("<compiled codec of %s, %u bytes>", self->msg->name,
                                (unsigned)self->msg->dlc);
}

static PyObject *Codec_get_name(CodecObject *self, void *closure)
{
    (void)closure;
    return PyUnicode_FromString(self->msg->name);
}

static PyObject *Codec_get_key(CodecObject *self, void *closure)
{
    (void)closure;
    return PyUnicode_FromString(self->msg->key);
}

static PyObject *Codec_get_dlc(CodecObject *self, void *closure)
{
    (void)closure;
    return PyLong_FromLong(self->msg->dlc);
}

static PyObject *Codec_get_data_id(CodecObject *self, void *closure)
{
    (void)closure;
    return PyLong_FromLong(self->msg->data_id);
}

static PyMethodDef Codec_methods[] = {
    {"encode", (PyCFunction)(void (*)(void))Codec_encode, METH_FASTCALL, Codec_encode_doc},
    {"check", (PyCFunction)(void (*)(void))Codec_check, METH_FASTCALL, Codec_check_doc},
    {"unpack", (PyCFunction)Codec_unpack, METH_O, Codec_unpack_doc},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Codec_getset[] = {
    {"name", (getter)Codec_get_name, NULL, "DBC message name.", NULL},
    {"key", (getter)Codec_get_key, NULL, "Layout key (cgen.message_key).", NULL},
    {"dlc", (getter)Codec_get_dlc, NULL, "Data length, bytes.", NULL},
    {"data_id", (getter)Codec_get_data_id, NULL, "E2E Profile 1 data ID.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject CodecType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "can_bridge.protocol._ccodec.Codec",
    .tp_basicsize = sizeof(CodecObject),
    .tp_dealloc = (destructor)Codec_dealloc,
    .tp_repr = (reprfunc)Codec_repr,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The compiled codec of one DBC message (made by lookup()).",
    .tp_methods = Codec_methods,
    .tp_getset = Codec_getset,
};

static PyObject *codec_new(const hc_message *m)
{
    CodecObject *self = PyObject_New(CodecObject, &CodecType);
    if (self == NULL) {
        return NULL;
    }
    self->msg = m;
    self->pgn = hc_pgn(m->frame_id);
    self->source_address = m->frame_id & 0xFFu;
    self->npayload = 0;
    self->names = PyTuple_New((Py_ssize_t)m->nsignals);
    self->choices = PyTuple_New((Py_ssize_t)m->nsignals);
    if (self->names == NULL || self->choices == NULL) {
        Py_DECREF(self);
        return NULL;
    }
    for (size_t i = 0; i < m->nsignals; ++i) {
        const hc_signal *sig = &m->signals[i];
        self->npayload += sig->payload ? 1 : 0;
        PyObject *name = PyUnicode_InternFromString(sig->name);
        if (name == NULL) {
            Py_DECREF(self);
            return NULL;
        }
        PyTuple_SET_ITEM(self->names, i, name);
        PyObject *table = Py_None;
        Py_INCREF(table);
        if (sig->nchoices) {
            Py_DECREF(table);
            table = PyDict_New();
            if (table == NULL) {
                Py_DECREF(self);
                return NULL;
            }
            for (size_t c = 0; c < sig->nchoices; ++c) {
                PyObject *number = PyLong_FromLongLong(sig->choices[c].raw);
                int rc = number == NULL
                             ? -1
                             : PyDict_SetItemString(table, sig->choices[c].name, number);
                Py_XDECREF(number);
                if (rc < 0) {
                    Py_DECREF(table);
                    Py_DECREF(self);
                    return NULL;
                }
            }
        }
        PyTuple_SET_ITEM(self->choices, i, table);
    }
    return (PyObject *)self;
}

/* ------------------------------------------------------------------ module functions */

PyDoc_STRVAR(lookup_doc,
"lookup(key, /)\n--\n\n"
"The compiled codec of the message with layout key ``key``, or ``None``.");

static PyObject *hc_lookup(PyObject *module, PyObject *key)
{
    (void)module;
    const char *text = PyUnicode_AsUTF8(key);
    if (text == NULL) {
        return NULL;
    }
    for (size_t i = 0; i < hc_message_count; ++i) {
        if (strcmp(hc_messages[i].key, text) == 0) {
            return codec_new(&hc_messages[i]);
        }
    }
    Py_RETURN_NONE;
}

PyDoc_STRVAR(messages_doc,
"messages()\n--\n\n"
"``(message name, layout key)`` of every compiled message.");

static PyObject *hc_messages_list(PyObject *module, PyObject *unused)
{
    (void)module;
    (void)unused;
    PyObject *out = PyTuple_New((Py_ssize_t)hc_message_count);
    if (out == NULL) {
        return NULL;
    }
    for (size_t i = 0; i < hc_message_count; ++i) {
        PyObject *item = Py_BuildValue("(ss)", hc_messages[i].name, hc_messages[i].key);
        if (item == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, i, item);
    }
    return out;
}

PyDoc_STRVAR(crc8_doc,
"crc8_j1850(data, start_value=0xFF, first_call=True, /)\n--\n\n"
"AUTOSAR Crc_CalculateCRC8 (SAE J1850, polynomial 0x1D) of ``data``.");

static PyObject *hc_crc8(PyObject *module, PyObject *args)
{
    (void)module;
    Py_buffer view;
    int start = 0xFF;
    int first = 1;
    if (!PyArg_ParseTuple(args, "y*|ip:crc8_j1850", &view, &start, &first)) {
        return NULL;
    }
    uint8_t crc = hc_crc8_j1850(view.buf, (size_t)view.len, (uint8_t)start, first);
    PyBuffer_Release(&view);
    return PyLong_FromLong(crc);
}

PyDoc_STRVAR(p01_protect_doc,
"p01_protect(frame, data_id, /)\n--\n\n"
"Write the E2E Profile 1 CRC of the writable ``frame`` (all its bytes) into byte 0.");

static PyObject *hc_p01_protect_py(PyObject *module, PyObject *args)
{
    (void)module;
    Py_buffer view;
    int data_id;
    if (!PyArg_ParseTuple(args, "w*i:p01_protect", &view, &data_id)) {
        return NULL;
    }
    if (view.len < 2 || view.len > 64 || data_id < 0 || data_id > 0xFFFF) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "a 2..64-byte frame and a 16-bit data ID");
        return NULL;
    }
    hc_p01_protect(view.buf, (size_t)view.len, (uint16_t)data_id);
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(p01_check_doc,
"p01_check(frame, data_id, /)\n--\n\n"
"Whether ``frame`` (all its bytes) passes the stateless E2E Profile 1 check:\n"
"alive counter 0..14 and a matching CRC.");

static PyObject *hc_p01_check_py(PyObject *module, PyObject *args)
{
    (void)module;
    Py_buffer view;
    int data_id;
    if (!PyArg_ParseTuple(args, "y*i:p01_check", &view, &data_id)) {
        return NULL;
    }
    if (view.len < 2 || view.len > 64 || data_id < 0 || data_id > 0xFFFF) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "a 2..64-byte frame and a 16-bit data ID");
        return NULL;
    }
    int ok = hc_p01_check(view.buf, (size_t)view.len, (uint16_t)data_id);
    PyBuffer_Release(&view);
    return PyBool_FromLong(ok);
}

static PyMethodDef module_methods[] = {
    {"lookup", (PyCFunction)hc_lookup, METH_O, lookup_doc},
    {"messages", (PyCFunction)hc_messages_list, METH_NOARGS, messages_doc},
    {"crc8_j1850", (PyCFunction)hc_crc8, METH_VARARGS, crc8_doc},
    {"p01_protect", (PyCFunction)hc_p01_protect_py, METH_VARARGS, p01_protect_doc},
    {"p01_check", (PyCFunction)hc_p01_check_py, METH_VARARGS, p01_check_doc},
    {"json_record", (PyCFunction)(void (*)(void))hc_json_record, METH_FASTCALL,
     hc_json_record_doc},
    {"append_block", (PyCFunction)(void (*)(void))hc_append_block, METH_FASTCALL,
     hc_append_block_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_ccodec",
    .m_doc = "hilcan's compiled codec: pack/unpack generated from the DBC files by "
             "cantools, with E2E Profile 1 (can_bridge/protocol/cgen.py); and the trace's hot "
             "messages, protobuf (hc_proto.h) or JSON (hc_json.h).",
    .m_size = -1,
    .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__ccodec(void)
{
    if (PyType_Ready(&CodecType) < 0) {
        return NULL;
    }
    PyObject *module = PyModule_Create(&module_def);
    if (module == NULL) {
        return NULL;
    }
    Py_INCREF(&CodecType);
    if (PyModule_AddObject(module, "Codec", (PyObject *)&CodecType) < 0) {
        Py_DECREF(&CodecType);
        Py_DECREF(module);
        return NULL;
    }
    if (PyType_Ready(&TraceBufferType) < 0 ||
        PyModule_AddObjectRef(module, "TraceBuffer", (PyObject *)&TraceBufferType) < 0) {
        Py_DECREF(module);
        return NULL;
    }
    return module;
}
