/* The trace's writer process: a block of the loop-side buffer's records (hc_trace.h) straight
 * into the open MCAP chunk (can_bridge/trace/_mcapwrite.py: McapStream.append_block).
 * Included once, by hc_ccodec.c, after hc_json.h, hc_proto.h and hc_trace.h.
 *
 * Each record becomes a Message record of its channel appended to the chunk, with its message
 * index entry and its count: a frame a hilcan.CanFrame protobuf message (hc_proto.h), a row or
 * record the protobuf message of its channel, or on a JSON channel the JSON text hc_json.h
 * writes (the Python path's bytes). A record this code is not certain to write as the Python
 * path would (a row of a channel whose shape is not known here, a value of another type than
 * the shape's, a non-finite float) ends the call where it starts: the caller writes it on the
 * Python path and calls again after it. */
#ifndef HC_MCAPBLOCK_H
#define HC_MCAPBLOCK_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <string.h>

#define HC_MCAP_MESSAGE 0x05
#define HC_MCAP_MESSAGE_BODY 22 /* channel u16, sequence u32, log u64, publish u64 */

enum { HC_BLOCK_DONE = 0, HC_BLOCK_CHUNK_FULL = 1, HC_BLOCK_PYTHON = 2, HC_BLOCK_PAUSE = 3 };

static uint64_t hc_get_u64(const unsigned char *p)
{
    uint64_t v = 0;
    for (int i = 7; i >= 0; i--) {
        v = (v << 8) | p[i];
    }
    return v;
}

static uint32_t hc_get_u32(const unsigned char *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

static int hc_bytearray_add(PyObject *array, const void *data, size_t n)
{
    Py_ssize_t len = PyByteArray_GET_SIZE(array);
    if (PyByteArray_Resize(array, len + (Py_ssize_t)n) < 0) {
        return -1;
    }
    memcpy(PyByteArray_AS_STRING(array) + len, data, n);
    return 0;
}

/* The protobuf message of a frame record at p (dlc bytes of data follow its head; node: the
 * node's name in UTF-8). */
static int hc_block_frame(hc_text *t, const unsigned char *p, PyObject *node)
{
    unsigned long long ts = hc_get_u64(p + 8);
    return hc_pb_frame(t, ts / 1000000000ull, ts % 1000000000ull, hc_get_u32(p + 4), p[2] & 1,
                       p + HC_TRACE_FRAME_HEAD, p[1], (p[2] >> 1) & 1, PyBytes_AS_STRING(node),
                       (size_t)PyBytes_GET_SIZE(node));
}

/* The values of a row (kind 2: doubles) or tagged record (kind 3) at p, one at a time. */
typedef struct {
    const unsigned char *v;    /* the next value */
    const unsigned char *text; /* the next string's UTF-8: after the tagged values */
    size_t text_left;
    int tagged;
} hc_values;

static void hc_values_init(hc_values *it, const unsigned char *p)
{
    it->tagged = p[0] == HC_TRACE_RECORD;
    it->v = p + HC_TRACE_ROW_HEAD;
    it->text = it->v + 9 * (size_t)p[1];
    it->text_left = it->tagged ? hc_get_u32(p + 4) : 0;
}

/* The next value: its tag ('d' a double, 'q' an int64, 'b' a bool as 0 or 1, 's' a string),
 * its 8 bytes, and a string's UTF-8 (*s, *bits bytes); -1 (an error set) when a string runs
 * past the record's text. */
static int hc_values_next(hc_values *it, char *tag, uint64_t *bits, const unsigned char **s)
{
    *tag = 'd';
    if (it->tagged) {
        *tag = (char)it->v[0];
        it->v += 1;
    }
    *bits = hc_get_u64(it->v);
    it->v += 8;
    *s = NULL;
    if (*tag == 'b') {
        *bits = *bits & 0xFF ? 1 : 0;
    } else if (*tag == 's') {
        if (*bits > it->text_left) {
            PyErr_SetString(PyExc_ValueError, "trace block: a record's text cut short");
            return -1;
        }
        *s = it->text;
        it->text += *bits;
        it->text_left -= (size_t)*bits;
    }
    return 0;
}

/* The protobuf message of a row or tagged record at p, with the channel's value types
 * (field i is number i + 2); 1: not certain to agree (another type than the field's, a
 * non-finite float: the Python path takes it). */
static int hc_block_proto(hc_text *t, const unsigned char *p, PyObject *types)
{
    int n = p[1];
    if (PyTuple_GET_SIZE(types) != n) {
        return 1;
    }
    unsigned long long ts = hc_get_u64(p + 8);
    if (hc_pb_stamp(t, ts / 1000000000ull, ts % 1000000000ull) < 0) {
        return -1;
    }
    hc_values it;
    hc_values_init(&it, p);
    for (int i = 0; i < n; i++) {
        PyObject *type = PyTuple_GET_ITEM(types, i);
        uint32_t field = (uint32_t)i + 2;
        char tag;
        uint64_t bits;
        const unsigned char *s;
        if (hc_values_next(&it, &tag, &bits, &s) < 0) {
            return -1;
        }
        int rc;
        if (tag == 'd' && type == (PyObject *)&PyFloat_Type) {
            double x;
            memcpy(&x, &bits, 8);
            rc = isfinite(x) ? hc_pb_double(t, field, bits) : 1;
        } else if (tag == 'q' && type == (PyObject *)&PyFloat_Type) {
            /* an int in a number field: its double, rounded to nearest as float() rounds */
            double x = (double)(int64_t)bits;
            uint64_t as_bits;
            memcpy(&as_bits, &x, 8);
            rc = hc_pb_double(t, field, as_bits);
        } else if ((tag == 'q' && type == (PyObject *)&PyLong_Type) ||
                   (tag == 'b' && type == (PyObject *)&PyBool_Type)) {
            rc = hc_pb_key(t, field, HC_PB_VARINT) < 0 ? -1 : hc_pb_varint(t, bits);
        } else if (tag == 's' && type == (PyObject *)&PyUnicode_Type) {
            rc = hc_pb_bytes(t, field, s, (size_t)bits);
        } else {
            rc = 1;
        }
        if (rc != 0) {
            return rc;
        }
    }
    return 0;
}

/* The JSON of a row or tagged record at p with the channel's shape (fragments, types);
 * 1: not certain to agree (the Python path takes it). */
static int hc_block_record(hc_text *t, const unsigned char *p, PyObject *shape)
{
    int n = p[1];
    PyObject *fragments = PyTuple_GET_ITEM(shape, 0), *types = PyTuple_GET_ITEM(shape, 1);
    if (PyTuple_GET_SIZE(fragments) != n || PyTuple_GET_SIZE(types) != n) {
        return 1;
    }
    unsigned long long ts = hc_get_u64(p + 8);
    if (hc_text_stamp(t, ts / 1000000000ull, ts % 1000000000ull) < 0) {
        return -1;
    }
    hc_values it;
    hc_values_init(&it, p);
    for (int i = 0; i < n; i++) {
        PyObject *type = PyTuple_GET_ITEM(types, i);
        char tag;
        uint64_t bits;
        const unsigned char *s;
        if (hc_values_next(&it, &tag, &bits, &s) < 0 ||
            hc_text_bytes(t, PyTuple_GET_ITEM(fragments, i)) < 0) {
            return -1;
        }
        int rc;
        if (tag == 'd' && type == (PyObject *)&PyFloat_Type) {
            double x;
            memcpy(&x, &bits, 8);
            rc = hc_text_float(t, x); /* 1: not finite */
        } else if (tag == 'q' && type == (PyObject *)&PyLong_Type) {
            rc = hc_text_ll(t, (long long)bits);
        } else if (tag == 'b' && type == (PyObject *)&PyBool_Type) {
            rc = bits ? hc_text_add(t, "true", 4) : hc_text_add(t, "false", 5);
        } else if (tag == 's' && type == (PyObject *)&PyUnicode_Type) {
            PyObject *str = PyUnicode_DecodeUTF8((const char *)s, (Py_ssize_t)bits, "strict");
            if (str == NULL) {
                return -1;
            }
            rc = hc_text_string(t, str);
            Py_DECREF(str);
        } else {
            rc = 1;
        }
        if (rc != 0) {
            return rc;
        }
    }
    return hc_text_add(t, "}", 1);
}

PyDoc_STRVAR(
    hc_append_block_doc,
    "append_block(block, offset, frames_channel, nodes_json, shapes, chunk, indexes, counts, "
    "chunk_size, max_messages)\n"
    "    -> (offset, messages, min_log, max_log, last_t, last_log_t, why)\n\n"
    "Append the block's records from ``offset`` to ``chunk`` as Message records (with their "
    "index entries in ``indexes[channel]`` and ``counts[channel]`` counted), until the block "
    "ends (why 0), the chunk reaches ``chunk_size`` (1), a record needs the Python path (2: "
    "``offset`` is its start) or ``max_messages`` were written (3). ``shapes``: channel -> "
    "(fragments, types) of a JSON channel's rows and records whose fields are in their topic's "
    "order, or (types,) of a protobuf channel's (field i is number i + 2). ``nodes_json``: the "
    "node names in UTF-8, by index.");

static PyObject *hc_append_block(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "append_block takes 10 arguments");
        return NULL;
    }
    PyObject *block = args[0], *nodes = args[3], *shapes = args[4], *chunk = args[5];
    PyObject *indexes = args[6], *counts = args[7];
    if (!PyBytes_CheckExact(block) || !PyTuple_CheckExact(nodes) ||
        !PyDict_CheckExact(shapes) || !PyByteArray_CheckExact(chunk) ||
        !PyDict_CheckExact(indexes) || !PyDict_CheckExact(counts)) {
        PyErr_SetString(PyExc_TypeError, "append_block: bad argument types");
        return NULL;
    }
    Py_ssize_t offset = PyLong_AsSsize_t(args[1]);
    long frames_channel = PyLong_AsLong(args[2]);
    Py_ssize_t chunk_size = PyLong_AsSsize_t(args[8]);
    Py_ssize_t max_messages = PyLong_AsSsize_t(args[9]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    const unsigned char *base = (const unsigned char *)PyBytes_AS_STRING(block);
    Py_ssize_t end = PyBytes_GET_SIZE(block);
    Py_ssize_t written = 0;
    unsigned long long lo = UINT64_MAX, hi = 0, last_t = 0, last_log = 0;
    int why = HC_BLOCK_DONE;
    while (offset < end) {
        const unsigned char *p = base + offset;
        if (end - offset < HC_TRACE_ROW_HEAD) {
            PyErr_Format(PyExc_ValueError, "trace block: a record cut short at byte %zd", offset);
            return NULL;
        }
        int kind = p[0];
        Py_ssize_t size;
        long channel;
        if (kind == HC_TRACE_FRAME) {
            size = HC_TRACE_FRAME_HEAD + p[1];
            channel = frames_channel;
        } else if (kind == HC_TRACE_ROW || kind == HC_TRACE_RECORD) {
            size = HC_TRACE_ROW_HEAD + (kind == HC_TRACE_ROW ? 8 : 9) * (Py_ssize_t)p[1] +
                   (kind == HC_TRACE_RECORD ? (Py_ssize_t)hc_get_u32(p + 4) : 0);
            channel = (long)p[2] | ((long)p[3] << 8);
        } else {
            PyErr_Format(PyExc_ValueError, "trace block: no record of kind %d at byte %zd",
                         kind, offset);
            return NULL;
        }
        if (size > end - offset) {
            PyErr_Format(PyExc_ValueError, "trace block: a record cut short at byte %zd", offset);
            return NULL;
        }
        hc_text t;
        hc_text_init(&t);
        int rc;
        if (kind == HC_TRACE_FRAME) {
            if (p[3] >= PyTuple_GET_SIZE(nodes)) {
                hc_text_free(&t);
                PyErr_Format(PyExc_ValueError, "trace block: node %d unknown", p[3]);
                return NULL;
            }
            PyObject *node = PyTuple_GET_ITEM(nodes, p[3]);
            if (!PyBytes_CheckExact(node)) {
                hc_text_free(&t);
                PyErr_SetString(PyExc_TypeError, "append_block: node names must be UTF-8 bytes");
                return NULL;
            }
            rc = hc_block_frame(&t, p, node);
        } else {
            PyObject *key = PyLong_FromLong(channel);
            if (key == NULL) {
                hc_text_free(&t);
                return NULL;
            }
            PyObject *shape = PyDict_GetItemWithError(shapes, key);
            Py_DECREF(key);
            if (shape == NULL && PyErr_Occurred()) {
                hc_text_free(&t);
                return NULL;
            }
            /* (fragments, types): a JSON channel; (types,): a protobuf one */
            Py_ssize_t parts = shape != NULL && PyTuple_CheckExact(shape) ? PyTuple_GET_SIZE(shape) : 0;
            rc = parts == 2   ? hc_block_record(&t, p, shape)
                 : parts == 1 ? hc_block_proto(&t, p, PyTuple_GET_ITEM(shape, 0))
                              : 1;
        }
        if (rc != 0) {
            hc_text_free(&t);
            if (rc < 0) {
                return NULL;
            }
            why = HC_BLOCK_PYTHON;
            break;
        }
        unsigned long long ts = hc_get_u64(p + 8), log_t = hc_get_u64(p + 16);
        unsigned char head[9 + HC_MCAP_MESSAGE_BODY];
        head[0] = HC_MCAP_MESSAGE;
        tb_put_u64(head + 1, HC_MCAP_MESSAGE_BODY + (uint64_t)t.len);
        head[9] = (unsigned char)(channel & 0xFF);
        head[10] = (unsigned char)(channel >> 8);
        tb_put_u32(head + 11, 0);
        tb_put_u64(head + 15, log_t);
        tb_put_u64(head + 23, ts);
        unsigned char entry[16];
        tb_put_u64(entry, log_t);
        tb_put_u64(entry + 8, (uint64_t)PyByteArray_GET_SIZE(chunk));
        PyObject *key = PyLong_FromLong(channel);
        if (key == NULL) {
            hc_text_free(&t);
            return NULL;
        }
        PyObject *index = PyDict_GetItemWithError(indexes, key);
        int fail = 0;
        if (index == NULL) {
            index = PyErr_Occurred() ? NULL : PyByteArray_FromStringAndSize(NULL, 0);
            fail = index == NULL || PyDict_SetItem(indexes, key, index) < 0;
            Py_XDECREF(index); /* the dict holds it */
        }
        PyObject *count = fail ? NULL : PyDict_GetItemWithError(counts, key);
        long before = count == NULL ? -1 : PyLong_AsLong(count);
        PyObject *next = before < 0 ? NULL : PyLong_FromLong(before + 1);
        fail = fail || next == NULL || PyDict_SetItem(counts, key, next) < 0 ||
               hc_bytearray_add(index, entry, 16) < 0 ||
               hc_bytearray_add(chunk, head, sizeof head) < 0 ||
               hc_bytearray_add(chunk, t.buf, t.len) < 0;
        Py_XDECREF(next);
        Py_DECREF(key);
        hc_text_free(&t);
        if (fail) {
            if (!PyErr_Occurred()) {
                PyErr_Format(PyExc_KeyError, "append_block: channel %ld not registered", channel);
            }
            return NULL;
        }
        offset += size;
        written++;
        lo = log_t < lo ? log_t : lo;
        hi = log_t > hi ? log_t : hi;
        last_t = ts;
        last_log = log_t;
        if (PyByteArray_GET_SIZE(chunk) >= chunk_size) {
            why = HC_BLOCK_CHUNK_FULL;
            break;
        }
        if (written >= max_messages) {
            why = HC_BLOCK_PAUSE;
            break;
        }
    }
    return Py_BuildValue("(nnKKKKi)", offset, written, written ? lo : 0ull, hi, last_t, last_log,
                         why);
}

#endif
