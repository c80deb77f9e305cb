/* Buffer-protocol helpers: the checks every entry point makes on the arrays it is given. */
#include "common.h"

/* "d", "<d", "=d", "@d" (little-endian hosts) */
int format_is(const char *fmt, char want1, char want2) {
    if (fmt == NULL) return want1 == 'B';
    if (*fmt == '@' || *fmt == '=' || *fmt == '<') fmt++;
    return (fmt[0] == want1 || (want2 && fmt[0] == want2)) && fmt[1] == '\0';
}

void describe_buffer(Py_buffer *v, char *buf, size_t len) {
    char shape[160] = "(";
    size_t pos = 1;
    for (int i = 0; i < v->ndim && pos < sizeof(shape) - 24; i++)
        pos += (size_t)snprintf(shape + pos, sizeof(shape) - pos, i ? ", %zd" : "%zd", v->shape[i]);
    if (v->ndim == 1 && pos < sizeof(shape) - 2) shape[pos++] = ',';
    shape[pos] = ')';
    shape[pos + 1] = '\0';
    snprintf(buf, len, "shape %s, format '%s', itemsize %zd", shape, v->format ? v->format : "B", v->itemsize);
}


/* Get a C-contiguous buffer of the given element kind and shape (-1 = m, set
 * from the first one when m < 0). */
int get_array(PyObject *obj, Py_buffer *v, int *have, const char *name, int want_int, int writable,
                     int ndim, const Py_ssize_t *tail, Py_ssize_t m) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    const char *kind = want_int ? "int64" : "float64";
    char want[64]; /* formatted only for an error message */
#define WANT()                                                                        \
    do {                                                                              \
        if (ndim == 1) snprintf(want, sizeof want, "(%zd,)", m);                      \
        else if (ndim == 2) snprintf(want, sizeof want, "(%zd, %zd)", m, tail[0]);    \
        else snprintf(want, sizeof want, "(%zd, %zd, %zd)", m, tail[0], tail[1]);     \
    } while (0)
    if (PyObject_GetBuffer(obj, v, flags) < 0) {
        PyErr_Clear();
        WANT();
        PyErr_Format(PyExc_TypeError, "query_pairs: %s: expected a C-contiguous%s %s buffer of shape %s, got %.100s",
                     name, writable ? " writable" : "", kind, want, Py_TYPE(obj)->tp_name);
        return -1;
    }
    *have = 1;
    char desc[256]; /* described only for an error: formatting it costs more than the check */
    int okfmt = want_int ? format_is(v->format, 'l', 'q') : format_is(v->format, 'd', 0);
    if (!okfmt || v->itemsize != 8) {
        describe_buffer(v, desc, sizeof desc);
        PyErr_Format(PyExc_TypeError, "query_pairs: %s: expected %s, got %s", name, kind, desc);
        return -1;
    }
    int ok = v->ndim == ndim && v->shape[0] == m;
    for (int i = 1; ok && i < ndim; i++) ok = v->shape[i] == tail[i - 1];
    if (!ok) {
        describe_buffer(v, desc, sizeof desc);
        WANT();
        PyErr_Format(PyExc_ValueError, "query_pairs: %s: expected shape %s, got %s", name, want, desc);
        return -1;
    }
    return 0;
#undef WANT
}
