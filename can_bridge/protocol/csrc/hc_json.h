/* The JSON text of the trace's flat records on a JSON channel, for the trace's writer process
 * (can_bridge/trace/_sink.py). Included once, by hc_ccodec.c: the build compiles a fixed
 * list of sources (plant_fmu/build.py), and these functions live in the same module.
 *
 * Each function gives, byte for byte, what the Python path of _sink.py gives for the same
 * message (a test compares them on random records), and answers None whenever it is not
 * certain to: a value of another type than the record's shape says, a non-finite float (the
 * Python path's full check then leaves it out of the message), a key out of place. _sink.py
 * then takes its Python path, which gives the answer and any error.
 *
 * Floats are written as repr() writes them (PyOS_double_to_string, 'r' mode, as
 * float.__repr__ does), strings as json.dumps writes them (ASCII only: \uXXXX escapes,
 * surrogate pairs above the BMP). */
#ifndef HC_JSON_H
#define HC_JSON_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

typedef struct {
    char *buf;
    size_t len;
    size_t cap;
    char local[1024];
} hc_text;

static void hc_text_init(hc_text *t)
{
    t->buf = t->local;
    t->len = 0;
    t->cap = sizeof t->local;
}

static void hc_text_free(hc_text *t)
{
    if (t->buf != t->local) {
        PyMem_Free(t->buf);
    }
}

static int hc_text_reserve(hc_text *t, size_t extra)
{
    if (t->len + extra <= t->cap) {
        return 0;
    }
    size_t cap = t->cap * 2;
    while (cap < t->len + extra) {
        cap *= 2;
    }
    char *buf = PyMem_Malloc(cap);
    if (buf == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    memcpy(buf, t->buf, t->len);
    hc_text_free(t);
    t->buf = buf;
    t->cap = cap;
    return 0;
}

static int hc_text_add(hc_text *t, const char *s, size_t n)
{
    if (hc_text_reserve(t, n) < 0) {
        return -1;
    }
    memcpy(t->buf + t->len, s, n);
    t->len += n;
    return 0;
}

static int hc_text_bytes(hc_text *t, PyObject *b)
{
    return hc_text_add(t, PyBytes_AS_STRING(b), (size_t)PyBytes_GET_SIZE(b));
}

static int hc_text_ll(hc_text *t, long long v)
{
    char s[32];
    int n = snprintf(s, sizeof s, "%lld", v);
    return hc_text_add(t, s, (size_t)n);
}

static int hc_text_ull(hc_text *t, unsigned long long v)
{
    char s[32];
    int n = snprintf(s, sizeof s, "%llu", v);
    return hc_text_add(t, s, (size_t)n);
}

/* A finite float as repr() writes it; 1: not finite (nothing written); -1: error. */
static int hc_text_float(hc_text *t, double x)
{
    if (!isfinite(x)) {
        return 1;
    }
    char *s = PyOS_double_to_string(x, 'r', 0, Py_DTSF_ADD_DOT_0, NULL);
    if (s == NULL) {
        return -1;
    }
    int rc = hc_text_add(t, s, strlen(s));
    PyMem_Free(s);
    return rc;
}

/* An int as str() writes it (any size). */
static int hc_text_int(hc_text *t, PyObject *v)
{
    int overflow = 0;
    long long x = PyLong_AsLongLongAndOverflow(v, &overflow);
    if (!overflow) {
        if (x == -1 && PyErr_Occurred()) {
            return -1;
        }
        return hc_text_ll(t, x);
    }
    PyObject *s = PyObject_Str(v);
    if (s == NULL) {
        return -1;
    }
    Py_ssize_t n;
    const char *u = PyUnicode_AsUTF8AndSize(s, &n);
    int rc = u == NULL ? -1 : hc_text_add(t, u, (size_t)n);
    Py_DECREF(s);
    return rc;
}

static int hc_text_u16(hc_text *t, Py_UCS4 c)
{
    static const char hex[] = "0123456789abcdef";
    char s[6] = {'\\', 'u', hex[(c >> 12) & 0xF], hex[(c >> 8) & 0xF], hex[(c >> 4) & 0xF],
                 hex[c & 0xF]};
    return hc_text_add(t, s, 6);
}

/* A str as json.dumps writes it (ensure_ascii). */
static int hc_text_string(hc_text *t, PyObject *v)
{
    Py_ssize_t n = PyUnicode_GET_LENGTH(v);
    int kind = PyUnicode_KIND(v);
    const void *data = PyUnicode_DATA(v);
    if (hc_text_add(t, "\"", 1) < 0) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        Py_UCS4 c = PyUnicode_READ(kind, data, i);
        int rc;
        if (c >= 0x20 && c < 0x7F && c != '"' && c != '\\') {
            char ch = (char)c;
            rc = hc_text_add(t, &ch, 1);
        } else if (c == '"') {
            rc = hc_text_add(t, "\\\"", 2);
        } else if (c == '\\') {
            rc = hc_text_add(t, "\\\\", 2);
        } else if (c == '\n') {
            rc = hc_text_add(t, "\\n", 2);
        } else if (c == '\r') {
            rc = hc_text_add(t, "\\r", 2);
        } else if (c == '\t') {
            rc = hc_text_add(t, "\\t", 2);
        } else if (c == '\b') {
            rc = hc_text_add(t, "\\b", 2);
        } else if (c == '\f') {
            rc = hc_text_add(t, "\\f", 2);
        } else if (c >= 0x10000) {
            Py_UCS4 u = c - 0x10000;
            rc = hc_text_u16(t, 0xD800 | ((u >> 10) & 0x3FF));
            if (rc == 0) {
                rc = hc_text_u16(t, 0xDC00 | (u & 0x3FF));
            }
        } else {
            rc = hc_text_u16(t, c);
        }
        if (rc < 0) {
            return -1;
        }
    }
    return hc_text_add(t, "\"", 1);
}

/* '{"timestamp":{"sec":S,"nsec":N}' */
static int hc_text_stamp(hc_text *t, unsigned long long sec, unsigned long long nsec)
{
    static const char head[] = "{\"timestamp\":{\"sec\":";
    if (hc_text_add(t, head, sizeof head - 1) < 0 || hc_text_ull(t, sec) < 0 ||
        hc_text_add(t, ",\"nsec\":", 8) < 0 || hc_text_ull(t, nsec) < 0 ||
        hc_text_add(t, "}", 1) < 0) {
        return -1;
    }
    return 0;
}

static PyObject *hc_text_result(hc_text *t)
{
    PyObject *out = PyBytes_FromStringAndSize(t->buf, (Py_ssize_t)t->len);
    hc_text_free(t);
    return out;
}

static int hc_time_arg(PyObject *v, unsigned long long *out)
{
    if (!PyLong_CheckExact(v)) {
        PyErr_SetString(PyExc_TypeError, "time stamps must be int");
        return -1;
    }
    *out = PyLong_AsUnsignedLongLong(v);
    return *out == (unsigned long long)-1 && PyErr_Occurred() ? -1 : 0;
}

/* One value of a record; 1: not certain to agree (None to the caller). */
static int hc_text_value(hc_text *t, PyObject *v, PyObject *type)
{
    if ((PyObject *)Py_TYPE(v) != type) {
        return 1;
    }
    if (PyFloat_CheckExact(v)) {
        return hc_text_float(t, PyFloat_AS_DOUBLE(v));
    }
    if (PyBool_Check(v)) {
        return v == Py_True ? hc_text_add(t, "true", 4) : hc_text_add(t, "false", 5);
    }
    if (PyLong_CheckExact(v)) {
        return hc_text_int(t, v);
    }
    if (PyUnicode_CheckExact(v)) {
        return hc_text_string(t, v);
    }
    return 1;
}

PyDoc_STRVAR(hc_json_record_doc,
             "json_record(keys, fragments, types, sec, nsec, values) -> bytes or None\n\n"
             "The JSON text of a trace record of one shape: '{\"timestamp\":{\"sec\":S,"
             "\"nsec\":N}' then, for each field, its fragment (b',\"name\":') and its value, "
             "then '}'. values is a dict with exactly ``keys`` in that order, or a tuple in "
             "that order; each value's type must be the one ``types`` gives (float, int, bool, "
             "str). None: a value of another type, a non-finite float, a key out of place.");

static PyObject *hc_json_record(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "json_record takes 6 arguments");
        return NULL;
    }
    PyObject *keys = args[0], *fragments = args[1], *types = args[2], *values = args[5];
    if (!PyTuple_CheckExact(keys) || !PyTuple_CheckExact(fragments) ||
        !PyTuple_CheckExact(types)) {
        PyErr_SetString(PyExc_TypeError, "keys, fragments and types must be tuples");
        return NULL;
    }
    Py_ssize_t n = PyTuple_GET_SIZE(keys);
    if (PyTuple_GET_SIZE(fragments) != n || PyTuple_GET_SIZE(types) != n) {
        PyErr_SetString(PyExc_ValueError, "keys, fragments and types differ in length");
        return NULL;
    }
    unsigned long long sec, nsec;
    if (hc_time_arg(args[3], &sec) < 0 || hc_time_arg(args[4], &nsec) < 0) {
        return NULL;
    }
    int is_dict = PyDict_CheckExact(values);
    if (!is_dict && !PyTuple_CheckExact(values)) {
        PyErr_SetString(PyExc_TypeError, "values must be a dict or a tuple");
        return NULL;
    }
    if ((is_dict ? PyDict_GET_SIZE(values) : PyTuple_GET_SIZE(values)) != n) {
        Py_RETURN_NONE;
    }
    hc_text t;
    hc_text_init(&t);
    if (hc_text_stamp(&t, sec, nsec) < 0) {
        hc_text_free(&t);
        return NULL;
    }
    Py_ssize_t pos = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *key, *value;
        if (is_dict) {
            if (!PyDict_Next(values, &pos, &key, &value)) {
                hc_text_free(&t);
                Py_RETURN_NONE;
            }
            PyObject *want = PyTuple_GET_ITEM(keys, i);
            if (key != want) {
                int same = PyUnicode_CheckExact(key) ? PyUnicode_Compare(key, want) == 0 : 0;
                if (PyErr_Occurred()) {
                    hc_text_free(&t);
                    return NULL;
                }
                if (!same) {
                    hc_text_free(&t);
                    Py_RETURN_NONE;
                }
            }
        } else {
            value = PyTuple_GET_ITEM(values, i);
        }
        PyObject *fragment = PyTuple_GET_ITEM(fragments, i);
        if (!PyBytes_CheckExact(fragment)) {
            hc_text_free(&t);
            PyErr_SetString(PyExc_TypeError, "fragments must be bytes");
            return NULL;
        }
        int rc = hc_text_bytes(&t, fragment);
        if (rc == 0) {
            rc = hc_text_value(&t, value, PyTuple_GET_ITEM(types, i));
        }
        if (rc != 0) {
            hc_text_free(&t);
            if (rc < 0) {
                return NULL;
            }
            Py_RETURN_NONE;
        }
    }
    if (hc_text_add(&t, "}", 1) < 0) {
        hc_text_free(&t);
        return NULL;
    }
    return hc_text_result(&t);
}

#endif
