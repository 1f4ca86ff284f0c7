/* module_trace.c - _rt.TraceEncoder: trace_encode.c for the trace writer.
 *
 * TraceEncoder(k_col, t_col, messages), messages a sequence of (channel, fields), fields a
 * sequence of (record column, wire type) built by trace/writer.py from trace/format.py.
 * encode(rows[, out]) turns a C-contiguous (n, stride) float64 array into the bytes of its
 * message records (a new bytes, or written into out), with the GIL released while it runs.  Not RT-safe (Python objects), but nothing
 * here runs on the loop's thread.
 */
#include "module.h"
#include "trace_encode.h"

typedef struct {
    PyObject_HEAD
    bl_trace_program pg;
    size_t row_bytes;
    int max_col;
    int ready;
} TraceEncoderObject;

static int TraceEncoder_init(TraceEncoderObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"k_col", "t_col", "messages", NULL};
    PyObject *msgs, *seq;
    int k_col, t_col;
    Py_ssize_t m, f;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "iiO", kwlist, &k_col, &t_col, &msgs))
        return -1;
    seq = PySequence_Fast(msgs, "messages: a sequence of (channel, fields)");
    if (!seq)
        return -1;
    memset(&self->pg, 0, sizeof self->pg);
    self->ready = 0;
    if (PySequence_Fast_GET_SIZE(seq) < 1 ||
        PySequence_Fast_GET_SIZE(seq) > BL_TRACE_MAX_MESSAGES || k_col < 0 || t_col < 0) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "TraceEncoder: 1 to %d messages, columns >= 0",
                     BL_TRACE_MAX_MESSAGES);
        return -1;
    }
    self->pg.k_col = k_col;
    self->pg.t_col = t_col;
    self->max_col = k_col > t_col ? k_col : t_col;
    self->pg.n_messages = (int)PySequence_Fast_GET_SIZE(seq);
    for (m = 0; m < self->pg.n_messages; m++) {
        bl_trace_message *msg = &self->pg.msg[m];
        PyObject *fields, *fs;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, m), "iO", &msg->channel, &fields))
            goto fail;
        fs = PySequence_Fast(fields, "fields: a sequence of (column, type)");
        if (!fs)
            goto fail;
        if (msg->channel < 1 || msg->channel > 0xFFFF ||
            PySequence_Fast_GET_SIZE(fs) > BL_TRACE_MAX_FIELDS) {
            Py_DECREF(fs);
            PyErr_Format(PyExc_ValueError, "TraceEncoder: channel 1..65535, at most %d fields",
                         BL_TRACE_MAX_FIELDS);
            goto fail;
        }
        msg->n_fields = (int)PySequence_Fast_GET_SIZE(fs);
        for (f = 0; f < msg->n_fields; f++) {
            if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(fs, f), "ii", &msg->col[f],
                                  &msg->type[f])) {
                Py_DECREF(fs);
                goto fail;
            }
            if (msg->col[f] < 0 || msg->type[f] < BL_TRACE_F64 || msg->type[f] > BL_TRACE_U8) {
                Py_DECREF(fs);
                PyErr_SetString(PyExc_ValueError, "TraceEncoder: a column >= 0, a known type");
                goto fail;
            }
            if (msg->col[f] > self->max_col)
                self->max_col = msg->col[f];
        }
        Py_DECREF(fs);
    }
    Py_DECREF(seq);
    self->row_bytes = bl_trace_row_bytes(&self->pg);
    self->ready = 1;
    return 0;
fail:
    Py_DECREF(seq);
    return -1;
}

/* encode(rows[, out]) -> bytes, or with out (a writable buffer of at least len(rows) *
 * row_bytes bytes, reused by the writer so no fresh pages are faulted in per batch) the
 * number of bytes written at its start; ValueError(row, message, field) for a value the
 * wire cannot carry (out then holds no promise). */
static PyObject *TraceEncoder_encode(TraceEncoderObject *self, PyObject *args)
{
    Py_buffer in, dst;
    PyObject *out = NULL, *obj, *into = Py_None;
    size_t n, stride, need;
    uint8_t *to;
    bl_trace_error err;
    int rc;
    if (!self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "TraceEncoder is not initialised");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "O|O", &obj, &into) ||
        PyObject_GetBuffer(obj, &in, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    if (in.ndim != 2 || in.itemsize != 8 || !PyBuffer_IsContiguous(&in, 'C') ||
        strcmp(in.format ? in.format : "B", "d") != 0 || in.shape[1] <= self->max_col) {
        PyBuffer_Release(&in);
        PyErr_SetString(PyExc_ValueError,
                        "rows: a C-contiguous 2-D float64 array wide enough for the program");
        return NULL;
    }
    n = (size_t)in.shape[0];
    stride = (size_t)in.shape[1];
    if (n > (size_t)PY_SSIZE_T_MAX / (self->row_bytes ? self->row_bytes : 1)) {
        PyBuffer_Release(&in);
        return PyErr_NoMemory();
    }
    need = n * self->row_bytes;
    if (into != Py_None) {
        if (PyObject_GetBuffer(into, &dst, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) {
            PyBuffer_Release(&in);
            return NULL;
        }
        if ((size_t)dst.len < need) {
            PyBuffer_Release(&dst);
            PyBuffer_Release(&in);
            PyErr_Format(PyExc_ValueError, "out: %zu bytes needed, it has %zd", need, dst.len);
            return NULL;
        }
        to = (uint8_t *)dst.buf;
    } else {
        out = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)need);
        if (!out) {
            PyBuffer_Release(&in);
            return NULL;
        }
        to = (uint8_t *)PyBytes_AS_STRING(out);
    }
    Py_BEGIN_ALLOW_THREADS
    rc = bl_trace_encode(&self->pg, (const double *)in.buf, n, stride, to, &err);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&in);
    if (into != Py_None)
        PyBuffer_Release(&dst);
    if (rc) {
        PyObject *where = Py_BuildValue("((nii))", (Py_ssize_t)err.row, err.message, err.field);
        Py_XDECREF(out);
        if (where) {
            PyErr_SetObject(PyExc_ValueError, where);
            Py_DECREF(where);
        }
        return NULL;
    }
    return out ? out : PyLong_FromSize_t(need);
}

static PyObject *TraceEncoder_row_bytes(TraceEncoderObject *self, void *unused)
{
    (void)unused;
    return PyLong_FromSize_t(self->row_bytes);
}

static PyMethodDef TraceEncoder_methods[] = {
    {"encode", (PyCFunction)TraceEncoder_encode, METH_VARARGS,
     "encode(rows[, out]) -> bytes, or the bytes written into out: the message records of "
     "each row, in order (GIL released)"},
    {NULL, NULL, 0, NULL}};

static PyGetSetDef TraceEncoder_getset[] = {
    {"row_bytes", (getter)TraceEncoder_row_bytes, NULL, "bytes of one row's messages", NULL},
    {NULL, NULL, NULL, NULL, NULL}};

PyTypeObject TraceEncoderType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.TraceEncoder",
    .tp_basicsize = sizeof(TraceEncoderObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Sample records to MCAP message records: TraceEncoder(k_col, t_col, messages).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)TraceEncoder_init,
    .tp_methods = TraceEncoder_methods,
    .tp_getset = TraceEncoder_getset,
};
