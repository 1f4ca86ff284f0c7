/* vcan_hub_py.c - _rt.VcanHub, the Python face of vcan_hub.c for bus/can/hub.py.
 *
 * Used by the hub's one thread: run() releases the GIL for its wait and the forwarding, every
 * other method runs with it.  A second thread calling in while run() is under way is refused
 * (RuntimeError).  Not RT-safe, all of it (the forwarding it calls is).
 *
 * Compiled only with Python's headers (the extension's build); tests/c/run.sh builds the core
 * without them, and this file is empty there.
 */
#if __has_include(<Python.h>)
#include "module.h"
#include "vcan_hub.h"

typedef struct {
    PyObject_HEAD
    bl_vcan_hub *hub; /* NULL until initialised */
    int busy;         /* run() is under way (the GIL released) */
} VcanHubObject;

static int ready(VcanHubObject *self)
{
    if (!self->hub) {
        PyErr_SetString(PyExc_RuntimeError, "VcanHub is not initialised");
        return -1;
    }
    if (self->busy) {
        PyErr_SetString(PyExc_RuntimeError, "VcanHub.run() is under way in another thread");
        return -1;
    }
    return 0;
}

static int VcanHub_init(VcanHubObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {NULL};
    int rc;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "", kwlist))
        return -1;
    if (self->hub)
        return 0;
    self->hub = (bl_vcan_hub *)PyMem_Calloc(1, sizeof *self->hub);
    if (!self->hub) {
        PyErr_NoMemory();
        return -1;
    }
    rc = bl_vcan_hub_init(self->hub);
    if (rc) {
        PyMem_Free(self->hub);
        self->hub = NULL;
        errno = -rc;
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    return 0;
}

static void VcanHub_dealloc(VcanHubObject *self)
{
    if (self->hub) {
        bl_vcan_hub_close(self->hub);
        PyMem_Free(self->hub);
    }
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *errno_result(int rc)
{
    if (rc < 0) {
        errno = -rc;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    Py_RETURN_NONE;
}

static PyObject *VcanHub_watch(VcanHubObject *self, PyObject *args)
{
    int fd;
    if (ready(self) || !PyArg_ParseTuple(args, "i", &fd))
        return NULL;
    return errno_result(bl_vcan_hub_watch(self->hub, fd));
}

static PyObject *VcanHub_unwatch(VcanHubObject *self, PyObject *args)
{
    int fd;
    if (ready(self) || !PyArg_ParseTuple(args, "i", &fd))
        return NULL;
    bl_vcan_hub_unwatch(self->hub, fd); /* gone already (closed) is fine */
    Py_RETURN_NONE;
}

static int slot_arg(VcanHubObject *self, int slot)
{
    if (slot < 0 || slot >= BL_VCAN_MAX_NODES || self->hub->node[slot].fd < 0) {
        PyErr_Format(PyExc_KeyError, "no data connection in slot %d", slot);
        return -1;
    }
    return 0;
}

/* filters: None (accept all) or a sequence of (value, mask, want) as vcan_hub.h's
 * bl_vcan_filter. */
static int set_filters(VcanHubObject *self, int slot, PyObject *filters)
{
    PyObject *seq;
    bl_vcan_filter *f;
    Py_ssize_t n, i;
    int rc;
    if (filters == Py_None)
        return bl_vcan_hub_set_filters(self->hub, slot, NULL, -1) ? (PyErr_NoMemory(), -1) : 0;
    seq = PySequence_Fast(filters, "filters must be None or a sequence of (value, mask, want)");
    if (!seq)
        return -1;
    n = PySequence_Fast_GET_SIZE(seq);
    if (n > 1 << 20) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "too many filters");
        return -1;
    }
    f = (bl_vcan_filter *)PyMem_Calloc((size_t)(n ? n : 1), sizeof *f);
    if (!f) {
        Py_DECREF(seq);
        PyErr_NoMemory();
        return -1;
    }
    for (i = 0; i < n; i++) {
        unsigned int value, mask;
        int want;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, i), "IIi", &value, &mask, &want)) {
            PyMem_Free(f);
            Py_DECREF(seq);
            return -1;
        }
        f[i].value = value;
        f[i].mask = mask;
        f[i].want = want;
    }
    Py_DECREF(seq);
    rc = bl_vcan_hub_set_filters(self->hub, slot, f, (int)n);
    PyMem_Free(f);
    if (rc) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

static PyObject *VcanHub_add(VcanHubObject *self, PyObject *args)
{
    int fd, own, slot;
    PyObject *filters = Py_None;
    if (ready(self) || !PyArg_ParseTuple(args, "ip|O", &fd, &own, &filters))
        return NULL;
    slot = bl_vcan_hub_add(self->hub, fd, own);
    if (slot < 0)
        return errno_result(slot);
    if (set_filters(self, slot, filters)) {
        bl_vcan_hub_remove(self->hub, slot);
        return NULL;
    }
    return PyLong_FromLong(slot);
}

static PyObject *VcanHub_remove(VcanHubObject *self, PyObject *args)
{
    int slot;
    if (ready(self) || !PyArg_ParseTuple(args, "i", &slot))
        return NULL;
    bl_vcan_hub_remove(self->hub, slot);
    Py_RETURN_NONE;
}

static PyObject *VcanHub_set(VcanHubObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"slot", "own", "filters", NULL};
    int slot, own = -1;
    PyObject *filters = NULL;
    if (ready(self) ||
        !PyArg_ParseTupleAndKeywords(args, kw, "i|$iO", kwlist, &slot, &own, &filters))
        return NULL;
    if (slot_arg(self, slot))
        return NULL;
    if (filters && set_filters(self, slot, filters))
        return NULL;
    if (own >= 0)
        self->hub->node[slot].own = own != 0;
    Py_RETURN_NONE;
}

static PyObject *dead_list(bl_vcan_hub *H, int *dead, int n)
{
    PyObject *out = PyList_New(n);
    int i;
    (void)H;
    if (!out)
        return NULL;
    for (i = 0; i < n; i++) {
        PyObject *x = PyLong_FromLong(dead[i]);
        if (!x) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, x);
    }
    return out;
}

/* The dead slots the last call found (EOF, a failed send), each reported once. */
static PyObject *take_dead(VcanHubObject *self)
{
    PyObject *out = dead_list(self->hub, self->hub->dead, self->hub->n_dead);
    if (out) /* reported: else they wait for the next call */
        self->hub->n_dead = 0;
    return out;
}

static PyObject *VcanHub_pump(VcanHubObject *self, PyObject *args)
{
    int slot;
    long limit = 1L << 20;
    if (ready(self) || !PyArg_ParseTuple(args, "i|l", &slot, &limit))
        return NULL;
    if (slot_arg(self, slot))
        return NULL;
    bl_vcan_hub_pump(self->hub, slot, limit);
    return take_dead(self);
}

static PyObject *VcanHub_broadcast(VcanHubObject *self, PyObject *args)
{
    Py_buffer b;
    if (ready(self) || !PyArg_ParseTuple(args, "y*", &b))
        return NULL;
    if (b.len != BL_VCAN_FRAME) {
        PyBuffer_Release(&b);
        PyErr_SetString(PyExc_ValueError, "a frame is 16 bytes (struct can_frame)");
        return NULL;
    }
    bl_vcan_hub_broadcast(self->hub, (const uint8_t *)b.buf, -1);
    PyBuffer_Release(&b);
    return take_dead(self);
}

static PyObject *VcanHub_counters(VcanHubObject *self, PyObject *args)
{
    int slot;
    bl_vcan_node *c;
    if (ready(self) || !PyArg_ParseTuple(args, "i", &slot))
        return NULL;
    if (slot_arg(self, slot))
        return NULL;
    c = &self->hub->node[slot];
    return Py_BuildValue("KKKK", (unsigned long long)c->sent, (unsigned long long)c->received,
                         (unsigned long long)c->dropped, (unsigned long long)c->invalid);
}

static PyObject *VcanHub_run(VcanHubObject *self, PyObject *args)
{
    double timeout;
    int ready_fds[BL_VCAN_MAX_READY], dead[BL_VCAN_MAX_READY], n_dead = 0, n, i, ms;
    PyObject *fds, *dl, *out;
    if (ready(self) || !PyArg_ParseTuple(args, "d", &timeout))
        return NULL;
    ms = timeout < 0 ? -1 : (timeout > 86400.0 ? 86400000 : (int)(timeout * 1000.0 + 0.999));
    self->busy = 1;
    Py_BEGIN_ALLOW_THREADS
    n = bl_vcan_hub_run(self->hub, ms, ready_fds, BL_VCAN_MAX_READY, dead, &n_dead);
    Py_END_ALLOW_THREADS
    self->busy = 0;
    if (n < 0)
        return errno_result(n);
    if (PyErr_CheckSignals())
        return NULL;
    fds = PyList_New(n);
    if (!fds)
        return NULL;
    for (i = 0; i < n; i++) {
        PyObject *x = PyLong_FromLong(ready_fds[i]);
        if (!x) {
            Py_DECREF(fds);
            return NULL;
        }
        PyList_SET_ITEM(fds, i, x);
    }
    dl = dead_list(self->hub, dead, n_dead);
    if (!dl) {
        Py_DECREF(fds);
        return NULL;
    }
    out = Py_BuildValue("(NN)", fds, dl);
    return out;
}

static PyMethodDef VcanHub_methods[] = {
    {"watch", (PyCFunction)VcanHub_watch, METH_VARARGS,
     "watch(fd): report fd as ready from run() (listener, handshake, control connection)"},
    {"unwatch", (PyCFunction)VcanHub_unwatch, METH_VARARGS, "unwatch(fd)"},
    {"add", (PyCFunction)VcanHub_add, METH_VARARGS,
     "add(fd, own, filters=None) -> slot: a data connection, the last receiver"},
    {"remove", (PyCFunction)VcanHub_remove, METH_VARARGS,
     "remove(slot): out of the receivers (the fd stays open)"},
    {"set", (PyCFunction)(void (*)(void))VcanHub_set, METH_VARARGS | METH_KEYWORDS,
     "set(slot, *, own=None, filters=...): filters None accepts all, else (value, mask, want)"},
    {"pump", (PyCFunction)VcanHub_pump, METH_VARARGS,
     "pump(slot, limit=2**20) -> dead slots: forward what the node has written"},
    {"broadcast", (PyCFunction)VcanHub_broadcast, METH_VARARGS,
     "broadcast(frame) -> dead slots: a bus-level frame to every node"},
    {"counters", (PyCFunction)VcanHub_counters, METH_VARARGS,
     "counters(slot) -> (sent, received, dropped, invalid)"},
    {"run", (PyCFunction)VcanHub_run, METH_VARARGS,
     "run(timeout_s) -> (ready watched fds, dead slots): forward, GIL released, until a "
     "watched fd is ready, a node died, or the timeout (< 0: none)"},
    {NULL, NULL, 0, NULL}};

PyTypeObject VcanHubType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.VcanHub",
    .tp_basicsize = sizeof(VcanHubObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The forwarding core of a virtual CAN hub (vcan_hub.h).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)VcanHub_init,
    .tp_dealloc = (destructor)VcanHub_dealloc,
    .tp_methods = VcanHub_methods,
};
#endif
