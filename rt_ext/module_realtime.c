/* module_realtime.c - _rt.RealTime: the hard-period runner of a Loop as a Python type.  Not
 * RT-safe, all of it: it starts, commands, drains and joins the real-time thread (rt.c).
 */
#include "module.h"

static int RealTime_init(RealTimeObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"loop", "params", NULL};
    PyObject *loop, *d;
    bl_rt_params rp;
    long long period_ns, priority, cpu, spin_ns, catch_up, overrun_limit, plp, tmax_ns, hb_ns,
        max_periods, stop_periods, lock_memory, ring_capacity, max_stall_ns;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "O!O!", kwlist, &LoopType, &loop, &PyDict_Type, &d))
        return -1;
    if (self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "RealTime is already initialised");
        return -1;
    }
    if (bl_py_loop_ready((LoopObject *)loop))
        return -1;
    if (((LoopObject *)loop)->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop already has a real-time runner");
        return -1;
    }
    if (bl_py_get_int(d, "period_ns", &period_ns) || bl_py_get_int(d, "priority", &priority) ||
        bl_py_get_int(d, "cpu", &cpu) || bl_py_get_int(d, "spin_ns", &spin_ns) ||
        bl_py_get_int(d, "catch_up", &catch_up) ||
        bl_py_get_int(d, "overrun_limit", &overrun_limit) ||
        bl_py_get_int(d, "period_limit_periods", &plp) || bl_py_get_int(d, "tmax_ns", &tmax_ns) ||
        bl_py_get_int(d, "heartbeat_timeout_ns", &hb_ns) ||
        bl_py_get_int(d, "max_periods", &max_periods) ||
        bl_py_get_int(d, "stop_periods", &stop_periods) ||
        bl_py_get_int(d, "lock_memory", &lock_memory) ||
        bl_py_get_int(d, "ring_capacity", &ring_capacity))
        return -1;
    {
        /* optional: a runner built without it does not check stalls */
        PyObject *ms = PyDict_GetItemString(d, "max_stall_ns");
        max_stall_ns = 0;
        if (ms && bl_py_get_int(d, "max_stall_ns", &max_stall_ns))
            return -1;
    }
    if (period_ns <= 0 || ring_capacity < 2 || (ring_capacity & (ring_capacity - 1))) {
        PyErr_SetString(PyExc_ValueError, "RealTime: period_ns > 0 and a power-of-two ring needed");
        return -1;
    }
    memset(&rp, 0, sizeof rp);
    rp.period_ns = period_ns;
    rp.priority = (int)priority;
    rp.cpu = (int)cpu;
    rp.spin_ns = spin_ns;
    rp.catch_up = (int)catch_up;
    rp.overrun_limit = (int)overrun_limit;
    rp.period_limit_periods = (int)plp;
    rp.tmax_ns = tmax_ns;
    rp.heartbeat_timeout_ns = hb_ns;
    rp.max_stall_ns = max_stall_ns;
    rp.max_periods = (uint64_t)max_periods;
    rp.stop_periods = (int)stop_periods;
    rp.lock_memory = (int)lock_memory;
    if (bl_rt_init(&self->rt, &((LoopObject *)loop)->loop, &rp, (uint64_t)ring_capacity)) {
        PyErr_NoMemory();
        return -1;
    }
    Py_INCREF(loop);
    self->loop = (LoopObject *)loop;
    self->loop->rt_busy = 1;
    memset(&self->cmd, 0, sizeof self->cmd);
    self->cmd.kp = self->rt.L->p.ctl.kp;
    self->cmd.kv = self->rt.L->p.ctl.kv;
    self->cmd.kd = self->rt.L->p.ctl.kd;
    self->cmd.pe = self->rt.L->p.ctl.pe;
    self->cmd.tmax_ns = rp.tmax_ns;
    self->ready = 1;
    return 0;
}

static void RealTime_dealloc(RealTimeObject *self)
{
    if (self->ready) {
        if (self->rt.started) {
            /* never leave the thread running on freed memory: stop it, wait for it */
            self->cmd.force_stop = 1;
            bl_mailbox_write(&self->rt.mbox, &self->cmd);
            Py_BEGIN_ALLOW_THREADS
            bl_rt_join(&self->rt, -1);
            Py_END_ALLOW_THREADS
        }
        bl_rt_free(&self->rt);
        self->loop->rt_busy = 0;
        Py_DECREF(self->loop);
    }
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *RealTime_start(RealTimeObject *self, PyObject *unused)
{
    int rc;
    (void)unused;
    if (self->rt.started || atomic_load(&self->rt.st.periods) > 0) {
        PyErr_SetString(PyExc_RuntimeError, "RealTime has already been started");
        return NULL;
    }
    rc = bl_rt_start(&self->rt);
    if (rc) {
        errno = rc;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    return Py_BuildValue(
        "{s:i,s:i,s:O,s:i,s:O,s:i,s:O,s:i,s:i}", "policy", self->rt.sched_policy, "priority",
        self->rt.sched_priority, "rt_fallback", self->rt.rt_fallback ? Py_True : Py_False,
        "sched_errno", self->rt.sched_errno, "mlocked", self->rt.mlock_ok ? Py_True : Py_False,
        "mlock_errno", self->rt.mlock_errno, "affinity", self->rt.affinity_ok ? Py_True : Py_False,
        "affinity_errno", self->rt.affinity_errno, "cpu", self->rt.rp.cpu);
}

/* command(kp=, kv=, kd=, pe=, estop=, stop=, force_stop=, reset=, inject_busy_ns=,
 * inject_nan=): write the mailbox; the loop applies it at its next period boundary. */
static PyObject *RealTime_command(RealTimeObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"kp",         "kv",      "kd",
                             "pe",         "estop",   "stop",
                             "force_stop", "reset",   "inject_busy_ns",
                             "inject_nan", "tmax_ns", NULL};
    bl_command c = self->cmd;
    int estop = -1, stop = -1, force = -1, reset = 0, nan = 0;
    long long busy = -1, tmax = -1;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "|$ddddiiipLpL", kwlist, &c.kp, &c.kv, &c.kd, &c.pe,
                                     &estop, &stop, &force, &reset, &busy, &nan, &tmax))
        return NULL;
    if (tmax >= 0)
        c.tmax_ns = tmax;
    if (estop >= 0)
        c.estop = estop;
    if (stop >= 0)
        c.stop = stop;
    if (force >= 0)
        c.force_stop = force;
    if (reset)
        c.reset_count++;
    if (busy >= 0)
        c.inject_busy_ns = busy;
    if (nan)
        c.inject_nan_count++;
    self->cmd = c;
    bl_mailbox_write(&self->rt.mbox, &c);
    Py_RETURN_NONE;
}

static PyObject *RealTime_heartbeat(RealTimeObject *self, PyObject *unused)
{
    (void)unused;
    atomic_fetch_add(&self->rt.st.sup_heartbeat, 1);
    Py_RETURN_NONE;
}

/* drain(out): move up to len(out)/stride records from the ring into out; returns the count. */
static PyObject *RealTime_drain(RealTimeObject *self, PyObject *args)
{
    Py_buffer buf;
    uint64_t n, max;
    if (!PyArg_ParseTuple(args, "w*", &buf))
        return NULL;
    max = (uint64_t)buf.len / (self->rt.ring.stride * sizeof(double));
    n = bl_ring_pop(&self->rt.ring, (double *)buf.buf, max);
    PyBuffer_Release(&buf);
    return PyLong_FromUnsignedLongLong(n);
}

/* join(timeout=-1): wait for the thread (GIL released); True when it has ended. */
static PyObject *RealTime_join(RealTimeObject *self, PyObject *args)
{
    double timeout = -1.0;
    int rc;
    if (!PyArg_ParseTuple(args, "|d", &timeout))
        return NULL;
    Py_BEGIN_ALLOW_THREADS
    rc = bl_rt_join(&self->rt, timeout < 0 ? -1 : (int64_t)(timeout * 1e9));
    Py_END_ALLOW_THREADS
    return PyBool_FromLong(rc == 0);
}

static PyObject *RealTime_status(RealTimeObject *self, PyObject *unused)
{
    bl_status *st = &self->rt.st;
    /* read first (acquire; the runner stores it last with release), so the fault word and
     * reset_pending below are at least those of the period that took this reset request */
    unsigned reset_seen = (unsigned)atomic_load_explicit(&st->reset_seen, memory_order_acquire);
    (void)unused;
    return Py_BuildValue("{s:K,s:K,s:K,s:K,s:L,s:L,s:L,s:L,s:L,s:I,s:I,s:i,s:O,s:L,s:i,s:I,s:I}",
                         "periods", (unsigned long long)atomic_load(&st->periods), "overruns",
                         (unsigned long long)atomic_load(&st->overruns), "missed",
                         (unsigned long long)atomic_load(&st->missed), "drops",
                         (unsigned long long)atomic_load(&self->rt.ring.drops), "last_latency_ns",
                         (long long)atomic_load(&st->last_latency_ns), "max_latency_ns",
                         (long long)atomic_load(&st->max_latency_ns), "last_compute_ns",
                         (long long)atomic_load(&st->last_compute_ns), "max_compute_ns",
                         (long long)atomic_load(&st->max_compute_ns), "last_period_ns",
                         (long long)atomic_load(&st->last_period_ns), "fault",
                         (unsigned)atomic_load(&st->fault_latched), "fault_active",
                         (unsigned)atomic_load(&st->fault_active), "state",
                         (int)atomic_load(&st->state), "running",
                         atomic_load(&st->running) ? Py_True : Py_False, "t_start_ns",
                         (long long)atomic_load(&self->rt.t_start_ns), "reset_pending",
                         (int)atomic_load(&st->reset_pending), "reset_seen", reset_seen,
                         "reset_requested", (unsigned)self->cmd.reset_count);
}

/* histogram(out): copy the wake-latency histogram (BL_HIST_BINS uint64 counts, 1 us bins). */
static PyObject *RealTime_histogram(RealTimeObject *self, PyObject *args)
{
    Py_buffer buf;
    int i;
    if (!PyArg_ParseTuple(args, "w*", &buf))
        return NULL;
    if ((size_t)buf.len < BL_HIST_BINS * sizeof(uint64_t)) {
        PyBuffer_Release(&buf);
        PyErr_SetString(PyExc_ValueError, "histogram buffer too small");
        return NULL;
    }
    for (i = 0; i < BL_HIST_BINS; i++)
        ((uint64_t *)buf.buf)[i] = atomic_load_explicit(&self->rt.st.hist[i], memory_order_relaxed);
    PyBuffer_Release(&buf);
    Py_RETURN_NONE;
}

static PyMethodDef RealTime_methods[] = {
    {"start", (PyCFunction)RealTime_start, METH_NOARGS, "Start the thread; returns what it got."},
    {"command", (PyCFunction)(void (*)(void))RealTime_command, METH_VARARGS | METH_KEYWORDS,
     "Write the mailbox (gains, estop, stop, reset, fault injection)."},
    {"heartbeat", (PyCFunction)RealTime_heartbeat, METH_NOARGS, "The supervisor is alive."},
    {"drain", (PyCFunction)RealTime_drain, METH_VARARGS, "drain(out) -> records copied"},
    {"join", (PyCFunction)RealTime_join, METH_VARARGS, "join(timeout=-1) -> ended"},
    {"status", (PyCFunction)RealTime_status, METH_NOARGS, "Status counters."},
    {"histogram", (PyCFunction)RealTime_histogram, METH_VARARGS, "histogram(out)"},
    {NULL, NULL, 0, NULL}};

PyTypeObject RealTimeType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.RealTime",
    .tp_basicsize = sizeof(RealTimeObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The hard-period runner of a Loop: RealTime(loop, params).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)RealTime_init,
    .tp_dealloc = (destructor)RealTime_dealloc,
    .tp_methods = RealTime_methods,
};
