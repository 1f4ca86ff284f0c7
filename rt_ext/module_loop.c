/* module_loop.c - _rt.Loop: the C loop as a Python type (lock-step runs and the can and
 * ethercat drivers' attachment; the drive emulators' plant alone is _rt.Plant, module_plant.c).
 * Not RT-safe, all of it: run and ecat_exchange release the GIL around the C they call.
 */
#include <errno.h>
#include <math.h>

#include "module.h"

static int Loop_init(LoopObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"spec", NULL};
    PyObject *spec;
    bl_params p;
    double *tbuf, *fbuf;
    int rc;

    if (!PyArg_ParseTupleAndKeywords(args, kw, "O!", kwlist, &PyDict_Type, &spec))
        return -1;
    if (self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop is running");
        return -1;
    }
    if (self->ready) {
        bl_loop_free(&self->loop);
        self->ready = 0;
    }
    if (bl_spec_parse(spec, &p, &tbuf, &fbuf))
        return -1;
    rc = bl_loop_init(&self->loop, &p, tbuf, fbuf);
    PyMem_Free(tbuf);
    PyMem_Free(fbuf);
    if (rc) {
        PyErr_SetString(PyExc_ValueError, "loop spec: bl_loop_init refused it (out of memory?)");
        return -1;
    }
    self->ready = 1;
    return 0;
}

static void Loop_dealloc(LoopObject *self)
{
    Py_XDECREF(self->bus);
    bl_ecat_close(&self->ecat);
    if (self->ready)
        bl_loop_free(&self->loop);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

int bl_py_loop_ready(LoopObject *self)
{
    if (!self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "Loop is not initialised");
        return -1;
    }
    return 0;
}

/* run(out, n): n lock-step periods into the writable float64 buffer. */
static PyObject *Loop_run(LoopObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"out", "n", NULL};
    Py_buffer buf;
    unsigned long long n;
    size_t stride;
    if (bl_py_loop_ready(self))
        return NULL;
    if (self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop is running in real time");
        return NULL;
    }
    if (!PyArg_ParseTupleAndKeywords(args, kw, "w*K", kwlist, &buf, &n))
        return NULL;
    stride = (size_t)BL_STRIDE(self->loop.p.n_joints);
    if (n > ((size_t)-1 / sizeof(double)) / stride ||
        (size_t)buf.len < n * stride * sizeof(double)) {
        PyBuffer_Release(&buf);
        PyErr_Format(PyExc_ValueError, "out holds %zd bytes, %zu periods need %zu", buf.len,
                     (size_t)n, (size_t)(n * stride * sizeof(double)));
        return NULL;
    }
    /* the GIL is released for the run, so nothing else may touch the loop meanwhile */
    self->rt_busy = 1;
    Py_BEGIN_ALLOW_THREADS
    bl_loop_run_lockstep(&self->loop, n, (double *)buf.buf);
    Py_END_ALLOW_THREADS
    self->rt_busy = 0;
    PyBuffer_Release(&buf);
    Py_RETURN_NONE;
}

static PyObject *Loop_reset(LoopObject *self, PyObject *unused)
{
    (void)unused;
    if (bl_py_loop_ready(self))
        return NULL;
    if (self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop is running");
        return NULL;
    }
    bl_loop_reset(&self->loop);
    Py_RETURN_NONE;
}

/* command(estop=None, reset=False): between lock-step batches, what the real-time runner's
 * mailbox does at a period boundary: estop=True/False engages or releases the e-stop cause
 * (it stays until changed: lock-step has no runner recomputing it), reset=True is one reset
 * request (pending for reset_periods periods).  Not while a batch or a runner owns the loop. */
static PyObject *Loop_command(LoopObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"estop", "reset", NULL};
    PyObject *estop = Py_None;
    int reset = 0;
    if (bl_py_loop_ready(self))
        return NULL;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "|$Op", kwlist, &estop, &reset))
        return NULL;
    if (self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop is running: use RealTime.command");
        return NULL;
    }
    if (estop != Py_None) {
        int on = PyObject_IsTrue(estop);
        if (on < 0)
            return NULL;
        if (on)
            self->loop.fault_external |= BL_FAULT_ESTOP;
        else
            self->loop.fault_external &= ~(uint32_t)BL_FAULT_ESTOP;
    }
    if (reset)
        bl_loop_request_reset(&self->loop);
    Py_RETURN_NONE;
}

/* status(): the loop's safety state after the last period (lock-step). */
static PyObject *Loop_status(LoopObject *self, PyObject *unused)
{
    (void)unused;
    if (bl_py_loop_ready(self))
        return NULL;
    if (self->rt_busy) { /* the runner's thread writes these: use RealTime.status() */
        PyErr_SetString(PyExc_RuntimeError, "Loop.status() is for lock-step runs; a RealTime "
                                            "runner owns this loop: use RealTime.status()");
        return NULL;
    }
    return Py_BuildValue("{s:K,s:I,s:I,s:i,s:i}", "periods", (unsigned long long)self->loop.k,
                         "fault", (unsigned)self->loop.fault_latched, "fault_active",
                         (unsigned)self->loop.fault_active, "state", self->loop.state,
                         "reset_pending", self->loop.reset_pending);
}

static PyObject *Loop_get_k(LoopObject *self, void *c)
{
    (void)c;
    return PyLong_FromUnsignedLongLong(self->loop.k);
}

static PyObject *Loop_get_stride(LoopObject *self, void *c)
{
    (void)c;
    return PyLong_FromLong(BL_STRIDE(self->loop.p.n_joints));
}

/* attach_can(bus, fd, master_nodes, slave_nodes, wait_s, missing_limit): from now on the
 * loop reads and writes CANopen frames on fd (the bus's fileno(); the bus object is kept
 * alive).  Not while running. */
static PyObject *Loop_attach_can(LoopObject *self, PyObject *args)
{
    PyObject *bus, *mn, *sn;
    int fd, limit, j;
    double wait_s;
    if (bl_py_loop_ready(self))
        return NULL;
    if (!PyArg_ParseTuple(args, "OiOOdi", &bus, &fd, &mn, &sn, &wait_s, &limit))
        return NULL;
    if (self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop is running");
        return NULL;
    }
    if (fd < 0 || !(wait_s >= 0) || limit < 1 || PySequence_Size(mn) != self->loop.p.n_joints ||
        PySequence_Size(sn) != self->loop.p.n_joints) {
        PyErr_SetString(PyExc_ValueError,
                        "attach_can: fd >= 0, wait >= 0, limit >= 1, one node per joint");
        return NULL;
    }
    memset(&self->can, 0, sizeof self->can);
    self->can.fd = fd;
    self->can.wait_ns = (int64_t)(wait_s * 1e9);
    self->can.missing_limit = limit;
    for (j = 0; j < self->loop.p.n_joints; j++) {
        PyObject *a = PySequence_GetItem(mn, j), *b = PySequence_GetItem(sn, j);
        long na = a ? PyLong_AsLong(a) : -1, nb = b ? PyLong_AsLong(b) : -1;
        Py_XDECREF(a);
        Py_XDECREF(b);
        if (na < 1 || na > 127 || nb < 1 || nb > 127) {
            PyErr_Clear();
            PyErr_SetString(PyExc_ValueError, "attach_can: node ids are 1..127");
            return NULL;
        }
        self->can.node[0][j] = (int)na;
        self->can.node[1][j] = (int)nb;
    }
    Py_INCREF(bus);
    Py_XSETREF(self->bus, bus);
    bl_can_attach(&self->loop, &self->can);
    Py_RETURN_NONE;
}

static PyObject *Loop_can_stats(LoopObject *self, PyObject *unused)
{
    /* the driver's [pub] atomics: safe while the loop runs on another thread */
    bl_can_driver *c = &self->can;
    uint64_t f = atomic_load_explicit(&c->fault_pub, memory_order_relaxed);
#define PUB(x) (unsigned long long)atomic_load_explicit(&c->x, memory_order_relaxed)
    (void)unused;
    return Py_BuildValue("{s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:i,s:i,s:I}", "periods",
                         PUB(periods), "frames_rx", PUB(frames_rx), "frames_tx", PUB(frames_tx),
                         "malformed", PUB(malformed), "stale", PUB(stale), "emcy", PUB(emcy),
                         "other", PUB(other), "tx_errors", PUB(tx_errors), "recoveries",
                         PUB(recoveries), "fault_resets_sent", PUB(fault_resets_sent), "fault_kind",
                         (int)(f & 0xFF), "fault_node", (int)(f >> 8 & 0xFF), "fault_code",
                         (unsigned)(f >> 16 & 0xFFFFFFFFu));
#undef PUB
}

/* The mailboxes argument of attach_ecat into start/len (0 length: none).  0, or -1 with a
 * ValueError. */
static int bl_py_mailboxes(PyObject *mbx, int n, uint16_t *start, uint16_t *len)
{
    int p;
    if (PySequence_Size(mbx) != n) {
        PyErr_Clear();
        PyErr_SetString(PyExc_ValueError, "attach_ecat: mailboxes: one (start, length) or None "
                                          "per slave");
        return -1;
    }
    for (p = 0; p < n; p++) {
        PyObject *a = PySequence_GetItem(mbx, p);
        unsigned int s = 0, l = 0;
        int ok = a != NULL && (a == Py_None || PyArg_ParseTuple(a, "II", &s, &l));
        Py_XDECREF(a);
        /* a mailbox inside the ESC's 64 KiB, long enough that the peek stops short of its end */
        if (!ok || (l && (l <= BL_ECAT_MBX_PEEK || s + l > 0x10000u))) {
            PyErr_Clear();
            PyErr_SetString(PyExc_ValueError, "attach_ecat: mailboxes: each (start, length) with "
                                              "length > 11 inside 0..0xFFFF, or None");
            return -1;
        }
        start[p] = (uint16_t)s;
        len[p] = (uint16_t)l;
    }
    return 0;
}

/* attach_ecat(ifname, n_slaves, stations, wait_s, wkc_missing_limit, dc=False,
 * ref_station=0, op_grace=0, mailboxes=None): open the loop's own AF_PACKET socket on ifname; from now on each
 * period is one EtherCAT frame to the n_slaves (2 per joint, master side first) at these
 * configured station addresses (bus order).  op_grace > 0: the slaves are in SAFE-OP and are
 * taken to OP while the loop runs, within that many periods.  mailboxes: per slave (bus
 * order) its SM1 (start, length), or None for a slave without one: each frame then watches
 * one slave's mailbox for an EMCY (ecat_driver.h).  Not while running. */
static PyObject *Loop_attach_ecat(LoopObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"ifname", "n_slaves",    "stations", "wait_s",    "wkc_missing_limit",
                             "dc",     "ref_station", "op_grace", "mailboxes", NULL};
    const char *ifname;
    PyObject *st, *mbx = Py_None;
    int n, limit, dc = 0, ref = 0, op_grace = 0, p, e, bits;
    double wait_s;
    if (bl_py_loop_ready(self))
        return NULL;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "siOdi|piiO", kwlist, &ifname, &n, &st, &wait_s,
                                     &limit, &dc, &ref, &op_grace, &mbx))
        return NULL;
    if (self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop is running");
        return NULL;
    }
    if (n != 2 * self->loop.p.n_joints || PySequence_Size(st) != n || !(wait_s >= 0) ||
        wait_s > 3600.0 || limit < 1 || ref < 0 || ref > 0xFFFF) {
        PyErr_Clear();
        PyErr_SetString(PyExc_ValueError, "attach_ecat: n_slaves = 2 x joints, one station "
                                          "address per slave, 0 <= wait <= 3600 s, limit >= 1");
        return NULL;
    }
    bl_ecat_close(&self->ecat);
    memset(&self->ecat, 0, sizeof self->ecat);
    self->ecat.fd = -1;
    self->ecat.n_joints = self->loop.p.n_joints;
    self->ecat.n_slaves = n;
    self->ecat.wait_ns = (int64_t)(wait_s * 1e9);
    self->ecat.wkc_missing_limit = limit;
    self->ecat.dc = dc;
    self->ecat.ref_station = (uint16_t)ref;
    self->ecat.op_grace = op_grace < 0 ? 0 : op_grace;
    self->ecat.starting = op_grace > 0;
    bits = self->loop.p.sensor.register_bits;
    self->ecat.reg_mask = bits >= 32 ? 0xFFFFFFFFu : (1u << bits) - 1u;
    for (p = 0; p < n; p++) {
        PyObject *a = PySequence_GetItem(st, p);
        long v = a ? PyLong_AsLong(a) : -1;
        Py_XDECREF(a);
        if (v < 1 || v > 0xFFFF) {
            PyErr_Clear();
            PyErr_SetString(PyExc_ValueError, "attach_ecat: station addresses are 1..65535");
            return NULL;
        }
        self->ecat.station[p] = (uint16_t)v;
    }
    if (mbx != Py_None && bl_py_mailboxes(mbx, n, self->ecat.mbx_start, self->ecat.mbx_len))
        return NULL;
    e = bl_ecat_open(&self->ecat, ifname);
    if (e) {
        errno = e;
        PyErr_SetFromErrnoWithFilename(PyExc_OSError, ifname);
        return NULL;
    }
    bl_ecat_attach(&self->loop, &self->ecat);
    Py_RETURN_NONE;
}

/* ecat_exchange(controlwords, wait_s): the set-up's cycle before the loop runs: one frame
 * with these controlwords (bus order) and zero command.  Returns None if it did not come
 * back, else {wkc, expected_wkc, statusword, error_code, position, force_mv} (lists in bus
 * order; the inputs are the last full frame's).  The GIL is released while it waits. */
static PyObject *Loop_ecat_exchange(LoopObject *self, PyObject *args)
{
    bl_ecat_driver *c = &self->ecat;
    PyObject *cws, *out, *lists[4];
    uint16_t cw[BL_ECAT_MAX_SLAVES];
    double wait_s;
    int p, wkc;
    if (!PyArg_ParseTuple(args, "Od", &cws, &wait_s))
        return NULL;
    if (!c->is_open || self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "ecat_exchange: attach_ecat first, and not while "
                                            "the loop runs");
        return NULL;
    }
    if (PySequence_Size(cws) != c->n_slaves || !(wait_s >= 0) || wait_s > 3600.0) {
        PyErr_Clear();
        PyErr_SetString(PyExc_ValueError, "ecat_exchange: one controlword per slave, 0 <= wait "
                                          "<= 3600 s");
        return NULL;
    }
    for (p = 0; p < c->n_slaves; p++) {
        PyObject *a = PySequence_GetItem(cws, p);
        long v = a ? PyLong_AsLong(a) : -1;
        Py_XDECREF(a);
        if (v < 0 || v > 0xFFFF) {
            PyErr_Clear();
            PyErr_SetString(PyExc_ValueError, "ecat_exchange: controlwords are 0..0xFFFF");
            return NULL;
        }
        cw[p] = (uint16_t)v;
    }
    self->rt_busy = 1;
    Py_BEGIN_ALLOW_THREADS
    wkc = bl_ecat_exchange(c, cw, (int64_t)(wait_s * 1e9));
    Py_END_ALLOW_THREADS
    self->rt_busy = 0;
    if (wkc == -2) {
        PyErr_SetString(PyExc_OSError, "ecat_exchange: the frame could not be sent");
        return NULL;
    }
    if (wkc < 0)
        Py_RETURN_NONE;
    for (p = 0; p < 4; p++)
        lists[p] = PyList_New(c->n_slaves);
    for (p = 0; p < c->n_slaves && lists[0] && lists[1] && lists[2] && lists[3]; p++) {
        int s = p / c->n_joints, j = p % c->n_joints;
        PyList_SET_ITEM(lists[0], p, PyLong_FromLong(c->statusword[s][j]));
        PyList_SET_ITEM(lists[1], p, PyLong_FromLong(c->error_code[s][j]));
        PyList_SET_ITEM(lists[2], p, PyLong_FromUnsignedLong(c->reg[s][j]));
        PyList_SET_ITEM(lists[3], p, PyLong_FromLong(c->force_raw[s][j]));
    }
    if (!lists[0] || !lists[1] || !lists[2] || !lists[3]) {
        for (p = 0; p < 4; p++)
            Py_XDECREF(lists[p]);
        return NULL;
    }
    out = Py_BuildValue("{s:i,s:i,s:N,s:N,s:N,s:N}", "wkc", wkc, "expected_wkc",
                        (int)c->expected_wkc, "statusword", lists[0], "error_code", lists[1],
                        "position", lists[2], "force_mv", lists[3]);
    return out;
}

static PyObject *Loop_ecat_stats(LoopObject *self, PyObject *unused)
{
    /* the driver's [pub] atomics: safe while the loop runs on another thread */
    bl_ecat_driver *c = &self->ecat;
    uint64_t f = atomic_load_explicit(&c->fault_pub, memory_order_relaxed);
    uint64_t em = atomic_load_explicit(&c->emcy_last, memory_order_relaxed);
    PyObject *al = PyList_New(c->n_slaves), *out;
    int p;
#define PUB(x) (unsigned long long)atomic_load_explicit(&c->x, memory_order_relaxed)
    (void)unused;
    if (!al)
        return NULL;
    for (p = 0; p < c->n_slaves; p++)
        PyList_SET_ITEM(
            al, p, PyLong_FromUnsignedLong(atomic_load_explicit(&c->al[p], memory_order_relaxed)));
    out = Py_BuildValue(
        "{s:s,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:i,s:K,s:L,s:L,s:i,s:i,s:K,s:N,s:K,"
        "s:i,"
        "s:i,s:i}",
        "bus", "ethercat", "periods", PUB(periods), "frames_tx", PUB(frames_tx), "frames_rx",
        PUB(frames_rx), "lost", PUB(lost), "late", PUB(late), "foreign", PUB(foreign), "malformed",
        PUB(malformed), "wkc_short", PUB(wkc_short), "tx_errors", PUB(tx_errors), "recoveries",
        PUB(recoveries), "fault_resets_sent", PUB(fault_resets_sent), "last_wkc", PUB(last_wkc),
        "expected_wkc", (int)c->expected_wkc, "dc_time", PUB(dc_time), "rtt_ns_last",
        (long long)atomic_load_explicit(&c->rtt_ns_last, memory_order_relaxed), "rtt_ns_max",
        (long long)atomic_load_explicit(&c->rtt_ns_max, memory_order_relaxed), "fault_kind",
        (int)(f & 0xFF), "fault_slave", (int)(f >> 8 & 0xFF), "fault_code",
        (unsigned long long)(f >> 16 & 0xFFFFFFFFu), "al", al, "emcy", PUB(emcy), "emcy_slave",
        (int)(em & 0xFF), "emcy_code", (int)(em >> 8 & 0xFFFF), "emcy_register",
        (int)(em >> 24 & 0xFF));
#undef PUB
    return out;
}

/* driver_stats(): the attached bus driver's counters (ecat_stats or can_stats), for a caller
 * that only needs to say which drive faulted and why (rt/faults.py describe_driver). */
static PyObject *Loop_driver_stats(LoopObject *self, PyObject *unused)
{
    if (self->loop.drv.read == bl_ecat_read)
        return Loop_ecat_stats(self, unused);
    return Loop_can_stats(self, unused);
}

static PyMethodDef Loop_methods[] = {
    {"attach_can", (PyCFunction)Loop_attach_can, METH_VARARGS,
     "attach_can(bus, fd, master_nodes, slave_nodes, wait_s, missing_limit)"},
    {"can_stats", (PyCFunction)Loop_can_stats, METH_NOARGS, "the can driver's counters"},
    {"attach_ecat", (PyCFunction)(void (*)(void))Loop_attach_ecat, METH_VARARGS | METH_KEYWORDS,
     "attach_ecat(ifname, n_slaves, stations, wait_s, wkc_missing_limit, dc=False, "
     "ref_station=0, op_grace=0, mailboxes=None)"},
    {"ecat_exchange", (PyCFunction)Loop_ecat_exchange, METH_VARARGS,
     "ecat_exchange(controlwords, wait_s): one set-up frame before the loop runs"},
    {"ecat_stats", (PyCFunction)Loop_ecat_stats, METH_NOARGS, "the ethercat driver's counters"},
    {"driver_stats", (PyCFunction)Loop_driver_stats, METH_NOARGS,
     "the attached bus driver's counters (ecat_stats or can_stats)"},
    {"run", (PyCFunction)(void (*)(void))Loop_run, METH_VARARGS | METH_KEYWORDS,
     "run(out, n): n lock-step periods, records into out."},
    {"reset", (PyCFunction)Loop_reset, METH_NOARGS, "Back to the initial state."},
    {"command", (PyCFunction)(void (*)(void))Loop_command, METH_VARARGS | METH_KEYWORDS,
     "command(estop=None, reset=False): e-stop and reset between lock-step batches"},
    {"status", (PyCFunction)Loop_status, METH_NOARGS, "fault, fault_active, state, reset_pending"},
    /* the link (module_link.c): private, sim.attach_link and the supervisor drive them */
    {"_attach_link", (PyCFunction)Loop_attach_link, METH_VARARGS,
     "_attach_link(fd, side, lockstep, lockstep_timeout, emulate, remote_host, remote_port, "
     "first_wait)"},
    {"_link_handshake", (PyCFunction)Loop_link_handshake, METH_VARARGS,
     "_link_handshake(timeout_s) -> bool"},
    {"_link_stats", (PyCFunction)Loop_link_stats, METH_NOARGS, "the link's counters, or None"},
    {NULL, NULL, 0, NULL}};

static PyGetSetDef Loop_getset[] = {
    {"k", (getter)Loop_get_k, NULL, "periods done", NULL},
    {"stride", (getter)Loop_get_stride, NULL, "float64 values per record", NULL},
    {NULL, NULL, NULL, NULL, NULL}};

PyTypeObject LoopType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.Loop",
    .tp_basicsize = sizeof(LoopObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The C loop: Loop(spec) with the dict built by bilateral.model.loop_spec().",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Loop_init,
    .tp_dealloc = (destructor)Loop_dealloc,
    .tp_methods = Loop_methods,
    .tp_getset = Loop_getset,
};
