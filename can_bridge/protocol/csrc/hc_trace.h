/* The trace's loop-side buffer: frames and float rows appended as binary records, one C call
 * each, no Python object per record (can_bridge/trace/writer.py). Included once, by
 * hc_ccodec.c (the build compiles a fixed list of sources).
 *
 * A TraceBuffer holds the records appended since the writer last took them, as one block of
 * little-endian records:
 *
 *   frame: u8 kind=1, u8 dlc, u8 flags (bit 0 extended, bit 1 tx), u8 node, u32 id,
 *          u64 t, u64 log_t, dlc data bytes
 *   row:   u8 kind=2, u8 n, u16 channel, u32 0, u64 t, u64 log_t, n doubles
 *   record: u8 kind=3, u8 n, u16 channel, u32 text, u64 t, u64 log_t, n times (u8 tag, 8 bytes):
 *          'd' a double, 'q' an int64, 'b' a bool (its first byte), 's' a string (its length
 *          in bytes), then the strings' UTF-8, one after the other (text bytes in all)
 *
 * (can_bridge/trace/_sink.py reads them back). Everything not certain to be a plain record of
 * a known topic goes to the Python method the buffer was made with (``slow``), called with
 * the same arguments: the first frame of a node, a row of a topic not yet known here, a value
 * that is not a float, anything out of range, a full or closed writer. That method gives the
 * answer, the error, the drop or the wait, exactly as without this buffer. Whatever the
 * writer queues itself goes through put(), which queues the pending records first as one
 * block item, and its writer thread takes everything through drain(): the order of records
 * is the order of the calls.
 *
 * Every call holds the GIL throughout: a take() never sees half a record. */
#ifndef HC_TRACE_H
#define HC_TRACE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <string.h>
#include <time.h>

#define HC_TRACE_FRAME 1
#define HC_TRACE_ROW 2
#define HC_TRACE_RECORD 3
#define HC_TRACE_FRAME_HEAD 24
#define HC_TRACE_ROW_HEAD 24
#define HC_TRACE_MAX_EXTENDED 0x1FFFFFFFull
#define HC_TRACE_MAX_STANDARD 0x7FFull
#define HC_TRACE_MAX_STRING 65535 /* a record's strings, in UTF-8 bytes, at most */

typedef struct {
    PyObject_HEAD
    unsigned char *buf;
    size_t len, cap;
    Py_ssize_t count;        /* records in buf */
    Py_ssize_t capacity;     /* the writer's buffer_records */
    PyObject *queue;         /* the writer's deque: its length counts against capacity */
    PyObject *slow_frame;    /* TraceWriter.frame, bound (the Python path) */
    PyObject *slow_row;      /* TraceWriter.row, bound */
    PyObject *nodes;         /* dict: node name -> index (set by the writer) */
    PyObject *rows;          /* dict: topic -> (channel id, number of fields) */
    PyObject *decoded;       /* dict: message name -> (channel id, signal names) */
    PyObject *slow_decoded;  /* TraceWriter.decoded, bound */
    PyObject *records;       /* dict: topic -> (channel id, names, kinds, schema or None) */
    PyObject *slow_record;   /* TraceWriter.record, bound */
    long long offset;        /* log time = t + offset ("plant", "absolute") */
    int receive;             /* log time = the wall clock now ("receive") */
    int closed;
    unsigned long long last_t, last_log_t;
    long binary_kind;        /* the item kind of a block (_sink.BINARY) */
    long frames_channel;     /* /can/frames' channel id (0: not registered yet) */
    Py_ssize_t blocks;       /* block items in the queue */
    Py_ssize_t in_queue;     /* records in those blocks */
} TraceBufferObject;

static int tb_reserve(TraceBufferObject *self, size_t extra)
{
    if (self->len + extra <= self->cap) {
        return 0;
    }
    size_t cap = self->cap ? self->cap * 2 : 65536;
    while (cap < self->len + extra) {
        cap *= 2;
    }
    unsigned char *buf = PyMem_Realloc(self->buf, cap);
    if (buf == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    self->buf = buf;
    self->cap = cap;
    return 0;
}

static void tb_put_u32(unsigned char *p, uint32_t v)
{
    for (int i = 0; i < 4; i++) {
        p[i] = (unsigned char)(v >> (8 * i));
    }
}

static void tb_put_u64(unsigned char *p, uint64_t v)
{
    for (int i = 0; i < 8; i++) {
        p[i] = (unsigned char)(v >> (8 * i));
    }
}

/* Records waiting for the writer: the queue's items (a block counted by its records) and
 * the ones here; -1: error. */
static Py_ssize_t tb_backlog(TraceBufferObject *self)
{
    Py_ssize_t queued = PyObject_Length(self->queue);
    if (queued < 0) {
        return -1;
    }
    return queued - self->blocks + self->in_queue + self->count;
}

/* 1: there is room for one more record; 0: full (the Python path decides); -1: error. */
static int tb_room(TraceBufferObject *self)
{
    Py_ssize_t backlog = tb_backlog(self);
    return backlog < 0 ? -1 : backlog < self->capacity;
}

/* The pending records as one queue item, (BINARY, frames channel, last t, last log_t, block,
 * count, node names), emptied; NULL with no error set when there are none. */
static PyObject *tb_block(TraceBufferObject *self)
{
    if (self->count == 0) {
        return NULL;
    }
    PyObject *names = PySequence_Tuple(self->nodes);  /* the keys, in their index order */
    if (names == NULL) {
        return NULL;
    }
    PyObject *item = Py_BuildValue("(llKKy#nN)", self->binary_kind, self->frames_channel,
                                   self->last_t, self->last_log_t, (const char *)self->buf,
                                   (Py_ssize_t)self->len, self->count, names);
    if (item != NULL) {
        self->len = 0;
        self->count = 0;
    }
    return item;
}

/* The time stamp argument: 0 and *t set when it is an int in 0..2**64-1, else 1. */
static int tb_time(PyObject *v, unsigned long long *t)
{
    if (!PyLong_CheckExact(v)) {
        return 1;
    }
    int overflow = 0;
    long long x = PyLong_AsLongLongAndOverflow(v, &overflow);
    if (overflow || x < 0) {
        PyErr_Clear();
        return 1;  /* beyond 2**63 too: rare, the Python path takes it */
    }
    *t = (unsigned long long)x;
    return 0;
}

static unsigned long long tb_log_time(TraceBufferObject *self, unsigned long long t)
{
    if (self->receive) {
        struct timespec ts;
        clock_gettime(CLOCK_REALTIME, &ts);
        return (unsigned long long)ts.tv_sec * 1000000000ull + (unsigned long long)ts.tv_nsec;
    }
    return t + (unsigned long long)self->offset;
}

static PyObject *tb_slow(PyObject *slow, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    return PyObject_Vectorcall(slow, args, nargsf, kwnames);
}

PyDoc_STRVAR(tb_frame_doc, "frame(t_ns, arb_id, data, direction, node, extended=True)\n\n"
                           "TraceWriter.frame, appended as a binary record.");

static PyObject *tb_frame(TraceBufferObject *self, PyObject *const *args, size_t nargsf,
                          PyObject *kwnames)
{
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (self->closed || kwnames != NULL || nargs < 5 || nargs > 6) {
        return tb_slow(self->slow_frame, args, nargsf, kwnames);
    }
    unsigned long long t, arb_id;
    if (tb_time(args[0], &t) || !PyLong_CheckExact(args[1]) || !PyBytes_CheckExact(args[2]) ||
        !PyUnicode_CheckExact(args[3])) {
        return tb_slow(self->slow_frame, args, nargsf, kwnames);
    }
    int extended = 1;
    if (nargs == 6) {
        if (args[5] != Py_True && args[5] != Py_False) {
            return tb_slow(self->slow_frame, args, nargsf, kwnames);
        }
        extended = args[5] == Py_True;
    }
    arb_id = PyLong_AsUnsignedLongLong(args[1]);
    if (arb_id == (unsigned long long)-1 && PyErr_Occurred()) {
        PyErr_Clear();
        return tb_slow(self->slow_frame, args, nargsf, kwnames);
    }
    Py_ssize_t dlc = PyBytes_GET_SIZE(args[2]);
    if (arb_id > (extended ? HC_TRACE_MAX_EXTENDED : HC_TRACE_MAX_STANDARD) || dlc > 64) {
        return tb_slow(self->slow_frame, args, nargsf, kwnames);
    }
    int tx;
    if (PyUnicode_CompareWithASCIIString(args[3], "tx") == 0) {
        tx = 1;
    } else if (PyUnicode_CompareWithASCIIString(args[3], "rx") == 0) {
        tx = 0;
    } else {
        return tb_slow(self->slow_frame, args, nargsf, kwnames);
    }
    PyObject *node = PyDict_GetItemWithError(self->nodes, args[4]);
    if (node == NULL) {
        if (PyErr_Occurred()) {
            PyErr_Clear();
        }
        return tb_slow(self->slow_frame, args, nargsf, kwnames);
    }
    long node_index = PyLong_AsLong(node);
    int room = tb_room(self);
    if (room < 0) {
        return NULL;
    }
    if (!room || node_index < 0 || node_index > 255) {
        return tb_slow(self->slow_frame, args, nargsf, kwnames);
    }
    if (tb_reserve(self, HC_TRACE_FRAME_HEAD + (size_t)dlc) < 0) {
        return NULL;
    }
    unsigned long long log_t = tb_log_time(self, t);
    unsigned char *p = self->buf + self->len;
    p[0] = HC_TRACE_FRAME;
    p[1] = (unsigned char)dlc;
    p[2] = (unsigned char)(extended | (tx << 1));
    p[3] = (unsigned char)node_index;
    tb_put_u32(p + 4, (uint32_t)arb_id);
    tb_put_u64(p + 8, t);
    tb_put_u64(p + 16, log_t);
    memcpy(p + HC_TRACE_FRAME_HEAD, PyBytes_AS_STRING(args[2]), (size_t)dlc);
    self->len += HC_TRACE_FRAME_HEAD + (size_t)dlc;
    self->count++;
    self->last_t = t;
    self->last_log_t = log_t;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(tb_frames_doc_batch,
             "frames(t_ns, frames, direction, node, extended=True)\n\n"
             "TraceWriter.frames: frame(t_ns, arb_id, data, direction, node, extended) for "
             "each (arb_id, data) of frames, in order, in one call.");

static PyObject *tb_frames(TraceBufferObject *self, PyObject *const *args, size_t nargsf,
                           PyObject *kwnames)
{
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (kwnames != NULL || nargs < 4 || nargs > 5) {
        PyErr_SetString(PyExc_TypeError,
                        "frames(t_ns, frames, direction, node, extended=True), positional");
        return NULL;
    }
    PyObject *seq = PySequence_Fast(args[1], "frames must be a sequence of (arb_id, data)");
    if (seq == NULL) {
        return NULL;
    }
    /* frame()'s arguments: t, arb_id, data, direction, node[, extended] */
    PyObject *argv[6] = {args[0], NULL, NULL, args[2], args[3], nargs == 5 ? args[4] : NULL};
    PyObject *rc = Py_None;
    /* the length is read again each time: a slow path's Python code may change a list */
    for (Py_ssize_t i = 0; i < PySequence_Fast_GET_SIZE(seq); i++) {
        PyObject *item = Py_NewRef(PySequence_Fast_GET_ITEM(seq, i));
        PyObject *pair = PyTuple_CheckExact(item) ? Py_NewRef(item)
                                                  : PySequence_Fast(item, "frames: not a pair");
        Py_DECREF(item);
        if (pair == NULL) {
            rc = NULL;
            break;
        }
        if (PySequence_Fast_GET_SIZE(pair) != 2) {
            PyErr_Format(PyExc_ValueError, "frames: each item is (arb_id, data), got %zd values",
                         PySequence_Fast_GET_SIZE(pair));
            Py_DECREF(pair);
            rc = NULL;
            break;
        }
        argv[1] = PySequence_Fast_GET_ITEM(pair, 0);
        argv[2] = PySequence_Fast_GET_ITEM(pair, 1);
        PyObject *one = tb_frame(self, argv, (size_t)(nargs + 1), NULL);
        Py_DECREF(pair);
        if (one == NULL) {
            rc = NULL;
            break;
        }
        Py_DECREF(one);
    }
    Py_DECREF(seq);
    return rc == NULL ? NULL : Py_NewRef(Py_None);
}

/* The checks row(), decoded() and record() share: not closed, no keywords, ``lo`` to ``hi``
 * arguments, an int time stamp first (into *t), then a str found in ``table`` and values of
 * ``values_type`` (NULL: a dict or a read-only view of one), and room for a record. Returns
 * the table's entry (borrowed), or NULL with no error set: the Python path's call. */
static PyObject *tb_known(TraceBufferObject *self, PyObject *const *args, size_t nargsf,
                          PyObject *kwnames, Py_ssize_t lo, Py_ssize_t hi, PyObject *table,
                          PyTypeObject *values_type, unsigned long long *t)
{
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (self->closed || kwnames != NULL || nargs < lo || nargs > hi || tb_time(args[0], t) ||
        !PyUnicode_CheckExact(args[1]) ||
        (Py_TYPE(args[2]) != values_type &&
         !(values_type == NULL &&
           (PyDict_CheckExact(args[2]) || Py_IS_TYPE(args[2], &PyDictProxy_Type))))) {
        return NULL;
    }
    PyObject *known = PyDict_GetItemWithError(table, args[1]);
    if (known == NULL || tb_room(self) <= 0) {  /* unknown, or full: the Python path decides */
        PyErr_Clear();
        return NULL;
    }
    return known;
}

/* Append a row record of n doubles taken from a sequence of exact floats/ints. */
static PyObject *tb_append_row(TraceBufferObject *self, long channel, unsigned long long t,
                               PyObject *const *items, Py_ssize_t n)
{
    if (tb_reserve(self, HC_TRACE_ROW_HEAD + 8 * (size_t)n) < 0) {
        return NULL;
    }
    unsigned long long log_t = tb_log_time(self, t);
    unsigned char *p = self->buf + self->len;
    p[0] = HC_TRACE_ROW;
    p[1] = (unsigned char)n;
    p[2] = (unsigned char)(channel & 0xFF);
    p[3] = (unsigned char)(channel >> 8);
    tb_put_u32(p + 4, 0);
    tb_put_u64(p + 8, t);
    tb_put_u64(p + 16, log_t);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = items[i];
        double x = PyFloat_CheckExact(v) ? PyFloat_AS_DOUBLE(v) : PyLong_AsDouble(v);
        if (x == -1.0 && PyErr_Occurred()) {
            return NULL;  /* checked by the caller: does not happen */
        }
        uint64_t bits;
        memcpy(&bits, &x, 8);
        tb_put_u64(p + HC_TRACE_ROW_HEAD + 8 * i, bits);
    }
    self->len += HC_TRACE_ROW_HEAD + 8 * (size_t)n;
    self->count++;
    self->last_t = t;
    self->last_log_t = log_t;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(tb_row_doc, "row(t_ns, topic, values, schema, schema_name=None)\n\n"
                         "TraceWriter.row, appended as a binary record when every value is a "
                         "float and the topic is known here.");

static PyObject *tb_row(TraceBufferObject *self, PyObject *const *args, size_t nargsf,
                        PyObject *kwnames)
{
    unsigned long long t;
    PyObject *known =
        tb_known(self, args, nargsf, kwnames, 4, 5, self->rows, &PyTuple_Type, &t);
    if (known == NULL) {
        return tb_slow(self->slow_row, args, nargsf, kwnames);
    }
    PyObject *values = args[2];
    long channel = PyLong_AsLong(PyTuple_GET_ITEM(known, 0));
    Py_ssize_t n = PyLong_AsSsize_t(PyTuple_GET_ITEM(known, 1));
    if (PyTuple_GET_SIZE(values) != n || n > 255 || channel < 0 || channel > 0xFFFF) {
        return tb_slow(self->slow_row, args, nargsf, kwnames);
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!PyFloat_CheckExact(PyTuple_GET_ITEM(values, i))) {
            return tb_slow(self->slow_row, args, nargsf, kwnames);
        }
    }
    return tb_append_row(self, channel, t, &PyTuple_GET_ITEM(values, 0), n);
}

/* One signal of decoded(): 1 when ``key`` is the topic's name ``want`` and ``value`` a float
 * or an int a double holds exactly; 0 otherwise (a bool or a huge int, a NamedSignalValue...:
 * the Python path's), with no error set. */
static int tb_signal_ok(PyObject *key, PyObject *want, PyObject *value)
{
    int same = key == want || (PyUnicode_CheckExact(key) && PyUnicode_Compare(key, want) == 0);
    if (PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    return same && (PyFloat_CheckExact(value) ||
                    (PyLong_CheckExact(value) && _PyLong_NumBits(value) <= 53));
}

/* tb_decoded for signals in a read-only view of a dict (a mappingproxy: what a receiver's
 * RxResult holds): the same checks, the keys in the view's order, its values by key. */
static PyObject *tb_decoded_proxy(TraceBufferObject *self, PyObject *const *args,
                                  size_t nargsf, PyObject *kwnames, long channel,
                                  PyObject *names, unsigned long long t)
{
    PyObject *signals = args[2];
    Py_ssize_t n = PyTuple_GET_SIZE(names);
    Py_ssize_t size = PyObject_Size(signals);
    if (size != n) {
        PyErr_Clear();
        return tb_slow(self->slow_decoded, args, nargsf, kwnames);
    }
    PyObject *values[64];
    Py_ssize_t taken = 0;
    PyObject *it = PyObject_GetIter(signals);
    int ok = it != NULL;
    while (ok && taken < n) {
        PyObject *key = PyIter_Next(it);
        if (key == NULL) {
            ok = 0;
            break;
        }
        PyObject *value = PyObject_GetItem(signals, key);
        if (value == NULL) {
            Py_DECREF(key);
            ok = 0;
            break;
        }
        ok = tb_signal_ok(key, PyTuple_GET_ITEM(names, taken), value);
        Py_DECREF(key);
        values[taken++] = value;
    }
    Py_XDECREF(it);
    PyObject *rc = NULL;
    if (ok && taken == n) {
        rc = tb_append_row(self, channel, t, values, n);
    }
    for (Py_ssize_t i = 0; i < taken; i++) {
        Py_DECREF(values[i]);
    }
    if (rc != NULL) {
        return rc;
    }
    PyErr_Clear();
    return tb_slow(self->slow_decoded, args, nargsf, kwnames);
}

PyDoc_STRVAR(tb_decoded_doc, "decoded(t_ns, message_name, signals)\n\n"
                             "TraceWriter.decoded, appended as a binary row when the signals "
                             "(a dict, or a read-only view of one) are floats or ints in "
                             "the topic's order.");

static PyObject *tb_decoded(TraceBufferObject *self, PyObject *const *args, size_t nargsf,
                            PyObject *kwnames)
{
    unsigned long long t;
    PyObject *known =
        tb_known(self, args, nargsf, kwnames, 3, 3, self->decoded, NULL, &t);
    if (known == NULL) {
        return tb_slow(self->slow_decoded, args, nargsf, kwnames);
    }
    PyObject *signals = args[2];
    long channel = PyLong_AsLong(PyTuple_GET_ITEM(known, 0));
    PyObject *names = PyTuple_GET_ITEM(known, 1);
    Py_ssize_t n = PyTuple_GET_SIZE(names);
    if (n > 64 || channel < 0 || channel > 0xFFFF) {
        return tb_slow(self->slow_decoded, args, nargsf, kwnames);
    }
    if (!PyDict_CheckExact(signals)) {
        return tb_decoded_proxy(self, args, nargsf, kwnames, channel, names, t);
    }
    if (PyDict_GET_SIZE(signals) != n) {
        return tb_slow(self->slow_decoded, args, nargsf, kwnames);
    }
    PyObject *values[64];
    Py_ssize_t pos = 0;
    PyObject *key, *value;
    for (Py_ssize_t i = 0; PyDict_Next(signals, &pos, &key, &value); i++) {
        if (!tb_signal_ok(key, PyTuple_GET_ITEM(names, i), value)) {
            return tb_slow(self->slow_decoded, args, nargsf, kwnames);
        }
        values[i] = value;
    }
    return tb_append_row(self, channel, t, values, n);
}

PyDoc_STRVAR(tb_record_doc, "record(t_ns, topic, values, schema=None)\n\n"
                            "TraceWriter.record, appended as a binary record when the topic is "
                            "known here and every value has its field's type.");

static PyObject *tb_record(TraceBufferObject *self, PyObject *const *args, size_t nargsf,
                           PyObject *kwnames)
{
    unsigned long long t;
    PyObject *known =
        tb_known(self, args, nargsf, kwnames, 3, 4, self->records, &PyDict_Type, &t);
    if (known == NULL) {
        return tb_slow(self->slow_record, args, nargsf, kwnames);
    }
    PyObject *values = args[2];
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    long channel = PyLong_AsLong(PyTuple_GET_ITEM(known, 0));
    PyObject *names = PyTuple_GET_ITEM(known, 1);
    const char *kinds = PyBytes_AS_STRING(PyTuple_GET_ITEM(known, 2));
    /* a schema passed must be the very object the topic was taken with (else: compare it) */
    if (nargs == 4 && args[3] != Py_None && args[3] != PyTuple_GET_ITEM(known, 3)) {
        return tb_slow(self->slow_record, args, nargsf, kwnames);
    }
    Py_ssize_t n = PyTuple_GET_SIZE(names);
    if (PyDict_GET_SIZE(values) != n || n > 255 || channel < 0 || channel > 0xFFFF) {
        return tb_slow(self->slow_record, args, nargsf, kwnames);
    }
    /* the strings' UTF-8 goes after the tagged values: sized first */
    size_t extra = 0;
    Py_ssize_t pos = 0;
    PyObject *key, *value;
    for (Py_ssize_t i = 0; PyDict_Next(values, &pos, &key, &value); i++) {
        if (kinds[i] == 's' && PyUnicode_CheckExact(value)) {
            Py_ssize_t size;
            if (PyUnicode_AsUTF8AndSize(value, &size) == NULL || size > HC_TRACE_MAX_STRING) {
                PyErr_Clear(); /* a lone surrogate, a long text: the Python path */
                return tb_slow(self->slow_record, args, nargsf, kwnames);
            }
            extra += (size_t)size;
        }
    }
    if (extra > HC_TRACE_MAX_STRING) {
        return tb_slow(self->slow_record, args, nargsf, kwnames);
    }
    if (tb_reserve(self, HC_TRACE_ROW_HEAD + 9 * (size_t)n + extra) < 0) {
        return NULL;
    }
    unsigned char *p = self->buf + self->len;
    unsigned char *q = p + HC_TRACE_ROW_HEAD;
    unsigned char *text = q + 9 * (size_t)n;
    pos = 0;
    for (Py_ssize_t i = 0; PyDict_Next(values, &pos, &key, &value); i++, q += 9) {
        PyObject *want = PyTuple_GET_ITEM(names, i);
        if (key != want && !(PyUnicode_CheckExact(key) && PyUnicode_Compare(key, want) == 0)) {
            PyErr_Clear();
            return tb_slow(self->slow_record, args, nargsf, kwnames);
        }
        char kind = kinds[i];
        uint64_t bits;
        if (kind == 'n' && PyFloat_CheckExact(value)) {
            double x = PyFloat_AS_DOUBLE(value);
            memcpy(&bits, &x, 8);
            q[0] = 'd';
        } else if ((kind == 'n' || kind == 'i') && PyLong_CheckExact(value)) {
            int overflow = 0;
            long long x = PyLong_AsLongLongAndOverflow(value, &overflow);
            if (overflow || (x == -1 && PyErr_Occurred())) {
                PyErr_Clear();
                return tb_slow(self->slow_record, args, nargsf, kwnames);
            }
            bits = (uint64_t)x;
            q[0] = 'q';
        } else if (kind == 'b' && PyBool_Check(value)) {
            bits = value == Py_True;
            q[0] = 'b';
        } else if (kind == 's' && PyUnicode_CheckExact(value)) {
            Py_ssize_t size;
            const char *utf8 = PyUnicode_AsUTF8AndSize(value, &size); /* cached: sized above */
            memcpy(text, utf8, (size_t)size);
            text += size;
            bits = (uint64_t)size;
            q[0] = 's';
        } else {
            return tb_slow(self->slow_record, args, nargsf, kwnames);
        }
        tb_put_u64(q + 1, bits);
    }
    unsigned long long log_t = tb_log_time(self, t);
    p[0] = HC_TRACE_RECORD;
    p[1] = (unsigned char)n;
    p[2] = (unsigned char)(channel & 0xFF);
    p[3] = (unsigned char)(channel >> 8);
    tb_put_u32(p + 4, (uint32_t)extra);
    tb_put_u64(p + 8, t);
    tb_put_u64(p + 16, log_t);
    self->len += HC_TRACE_ROW_HEAD + 9 * (size_t)n + extra;
    self->count++;
    self->last_t = t;
    self->last_log_t = log_t;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(tb_put_doc, "put(item): queue the pending records as one block, then item (one "
                         "step: no other thread's records come between).");

static PyObject *tb_put(TraceBufferObject *self, PyObject *item)
{
    PyObject *block = tb_block(self);
    if (block == NULL && PyErr_Occurred()) {
        return NULL;
    }
    if (block != NULL) {
        PyObject *rc = PyObject_CallMethod(self->queue, "append", "(O)", block);
        Py_ssize_t n = PyLong_AsSsize_t(PyTuple_GET_ITEM(block, 5));
        Py_DECREF(block);
        if (rc == NULL) {
            return NULL;
        }
        Py_DECREF(rc);
        self->blocks += 1;
        self->in_queue += n;
    }
    return PyObject_CallMethod(self->queue, "append", "(O)", item);
}

PyDoc_STRVAR(tb_drain_doc, "drain() -> list: every queued item, then the pending records as "
                           "one block (one step).");

static PyObject *tb_drain(TraceBufferObject *self, PyObject *unused)
{
    (void)unused;
    Py_ssize_t n = PyObject_Length(self->queue);
    if (n < 0) {
        return NULL;
    }
    PyObject *out = PyList_New(0);
    if (out == NULL) {
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = PyObject_CallMethod(self->queue, "popleft", NULL);
        if (item == NULL || PyList_Append(out, item) < 0) {
            Py_XDECREF(item);
            Py_DECREF(out);
            return NULL;
        }
        if (PyTuple_CheckExact(item) && PyTuple_GET_SIZE(item) == 7 &&
            PyLong_CheckExact(PyTuple_GET_ITEM(item, 0)) &&
            PyLong_AsLong(PyTuple_GET_ITEM(item, 0)) == self->binary_kind) {
            self->blocks -= 1;
            self->in_queue -= PyLong_AsSsize_t(PyTuple_GET_ITEM(item, 5));
        }
        Py_DECREF(item);
    }
    PyObject *block = tb_block(self);
    if (block == NULL && PyErr_Occurred()) {
        Py_DECREF(out);
        return NULL;
    }
    if (block != NULL) {
        int rc = PyList_Append(out, block);
        Py_DECREF(block);
        if (rc < 0) {
            Py_DECREF(out);
            return NULL;
        }
    }
    return out;
}

PyDoc_STRVAR(tb_frames_doc, "set_frames_channel(channel_id): /can/frames is registered.");

static PyObject *tb_set_frames_channel(TraceBufferObject *self, PyObject *arg)
{
    long id = PyLong_AsLong(arg);
    if (id == -1 && PyErr_Occurred()) {
        return NULL;
    }
    self->frames_channel = id;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(tb_close_doc, "close(): every later call takes the Python path.");

static PyObject *tb_close(TraceBufferObject *self, PyObject *unused)
{
    (void)unused;
    self->closed = 1;
    Py_RETURN_NONE;
}

static PyObject *tb_get_backlog(TraceBufferObject *self, void *closure)
{
    (void)closure;
    Py_ssize_t backlog = tb_backlog(self);
    return backlog < 0 ? NULL : PyLong_FromSsize_t(backlog);
}

static int tb_init(TraceBufferObject *self, PyObject *args, PyObject *kwds)
{
    static char *names[] = {"queue",   "capacity", "slow_frame", "slow_row", "slow_decoded",
                            "slow_record", "nodes", "rows",       "decoded",  "records",
                            "offset",  "receive",  "binary_kind", NULL};
    PyObject *queue, *slow_frame, *slow_row, *slow_decoded, *slow_record, *nodes, *rows,
        *decoded, *records;
    Py_ssize_t capacity;
    long long offset;
    int receive;
    long binary_kind;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OnOOOOO!O!O!O!Lpl", names, &queue,
                                     &capacity, &slow_frame, &slow_row, &slow_decoded,
                                     &slow_record, &PyDict_Type, &nodes, &PyDict_Type, &rows,
                                     &PyDict_Type, &decoded, &PyDict_Type, &records, &offset,
                                     &receive, &binary_kind)) {
        return -1;
    }
    self->binary_kind = binary_kind;
    Py_XSETREF(self->queue, Py_NewRef(queue));
    Py_XSETREF(self->slow_frame, Py_NewRef(slow_frame));
    Py_XSETREF(self->slow_row, Py_NewRef(slow_row));
    Py_XSETREF(self->nodes, Py_NewRef(nodes));
    Py_XSETREF(self->rows, Py_NewRef(rows));
    Py_XSETREF(self->slow_decoded, Py_NewRef(slow_decoded));
    Py_XSETREF(self->decoded, Py_NewRef(decoded));
    Py_XSETREF(self->slow_record, Py_NewRef(slow_record));
    Py_XSETREF(self->records, Py_NewRef(records));
    self->capacity = capacity;
    self->offset = offset;
    self->receive = receive;
    return 0;
}

static int tb_traverse(TraceBufferObject *self, visitproc visit, void *arg)
{
    Py_VISIT(self->queue);
    Py_VISIT(self->slow_frame);
    Py_VISIT(self->slow_row);
    Py_VISIT(self->nodes);
    Py_VISIT(self->rows);
    Py_VISIT(self->slow_decoded);
    Py_VISIT(self->decoded);
    Py_VISIT(self->slow_record);
    Py_VISIT(self->records);
    return 0;
}

static int tb_clear(TraceBufferObject *self)
{
    Py_CLEAR(self->queue);
    Py_CLEAR(self->slow_frame);
    Py_CLEAR(self->slow_row);
    Py_CLEAR(self->nodes);
    Py_CLEAR(self->rows);
    Py_CLEAR(self->slow_decoded);
    Py_CLEAR(self->decoded);
    Py_CLEAR(self->slow_record);
    Py_CLEAR(self->records);
    return 0;
}

static void tb_dealloc(TraceBufferObject *self)
{
    PyObject_GC_UnTrack(self);
    tb_clear(self);
    PyMem_Free(self->buf);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef tb_methods[] = {
    {"frame", (PyCFunction)(void (*)(void))tb_frame, METH_FASTCALL | METH_KEYWORDS, tb_frame_doc},
    {"frames", (PyCFunction)(void (*)(void))tb_frames, METH_FASTCALL | METH_KEYWORDS,
     tb_frames_doc_batch},
    {"row", (PyCFunction)(void (*)(void))tb_row, METH_FASTCALL | METH_KEYWORDS, tb_row_doc},
    {"decoded", (PyCFunction)(void (*)(void))tb_decoded, METH_FASTCALL | METH_KEYWORDS,
     tb_decoded_doc},
    {"record", (PyCFunction)(void (*)(void))tb_record, METH_FASTCALL | METH_KEYWORDS,
     tb_record_doc},
    {"put", (PyCFunction)tb_put, METH_O, tb_put_doc},
    {"drain", (PyCFunction)tb_drain, METH_NOARGS, tb_drain_doc},
    {"set_frames_channel", (PyCFunction)tb_set_frames_channel, METH_O, tb_frames_doc},
    {"close", (PyCFunction)tb_close, METH_NOARGS, tb_close_doc},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef tb_getset[] = {
    {"backlog", (getter)tb_get_backlog, NULL,
     "Records waiting for the writer: queued (a block by its records) and pending here.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject TraceBufferType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "can_bridge.protocol._ccodec.TraceBuffer",
    .tp_basicsize = sizeof(TraceBufferObject),
    .tp_dealloc = (destructor)tb_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "TraceBuffer(queue, capacity, slow_frame, slow_row, slow_decoded, slow_record, "
              "nodes, rows, decoded, records, offset, receive, binary_kind): a TraceWriter's "
              "loop-side record buffer (hc_trace.h).",
    .tp_traverse = (traverseproc)tb_traverse,
    .tp_clear = (inquiry)tb_clear,
    .tp_methods = tb_methods,
    .tp_getset = tb_getset,
    .tp_init = (initproc)tb_init,
    .tp_new = PyType_GenericNew,
};

#endif
