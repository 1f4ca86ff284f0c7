/* module.c - the CPython binding of the real-time core; the only file that sees Python.h.
 *
 * Nothing here runs in the real-time path: it converts a params dict into plain structs
 * once, and the run methods release the GIL around the C loop.
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "bilateral_rt.h"
#include "rt.h"
#include "can_driver.h"

#include <pthread.h>
#include <sched.h>
#include <math.h>

typedef struct {
    PyObject_HEAD
    bl_loop loop;
    int ready;
    int rt_busy;       /* a RealTime runner owns the loop: lock-step runs are refused */
    bl_can_driver can; /* the `can` driver's state, once attached */
    PyObject *bus;     /* the python-can bus whose fd the driver uses (kept alive) */
} LoopObject;

/* ---- dict helpers: every failure names the key, so a bad spec is easy to trace ---------- */

static int get_double(PyObject *d, const char *key, double *out)
{
    PyObject *v = PyDict_GetItemString(d, key);
    if (!v) {
        PyErr_Format(PyExc_KeyError, "loop spec: missing key '%s'", key);
        return -1;
    }
    *out = PyFloat_AsDouble(v);
    if (*out == -1.0 && PyErr_Occurred()) {
        PyErr_Format(PyExc_TypeError, "loop spec: '%s' must be a number", key);
        return -1;
    }
    return 0;
}

static int get_int(PyObject *d, const char *key, long long *out)
{
    PyObject *v = PyDict_GetItemString(d, key);
    if (!v) {
        PyErr_Format(PyExc_KeyError, "loop spec: missing key '%s'", key);
        return -1;
    }
    *out = PyLong_AsLongLong(v);
    if (*out == -1 && PyErr_Occurred()) {
        PyErr_Format(PyExc_TypeError, "loop spec: '%s' must be an integer", key);
        return -1;
    }
    return 0;
}

static int get_doubles(PyObject *d, const char *key, double *out, Py_ssize_t n)
{
    PyObject *v = PyDict_GetItemString(d, key), *seq;
    Py_ssize_t i;
    if (!v) {
        PyErr_Format(PyExc_KeyError, "loop spec: missing key '%s'", key);
        return -1;
    }
    seq = PySequence_Fast(v, "sequence expected");
    if (!seq)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != n) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "loop spec: '%s' must have %zd numbers", key, n);
        return -1;
    }
    for (i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

static int get_zoh(PyObject *d, const char *key, bl_zoh z[2])
{
    double v[12];
    int m;
    if (get_doubles(d, key, v, 12) < 0)
        return -1;
    for (m = 0; m < 2; m++) {
        memcpy(z[m].phi, v + 6 * m, 4 * sizeof(double));
        memcpy(z[m].gam, v + 6 * m + 4, 2 * sizeof(double));
    }
    return 0;
}

static int parse_plant(PyObject *d, bl_plant_params *pp)
{
    long long has_wall, has_profile, has_release;
    if (!PyDict_Check(d)) {
        PyErr_SetString(PyExc_TypeError, "loop spec: plant entries must be dicts");
        return -1;
    }
    if (get_double(d, "mass", &pp->mass) || get_double(d, "damping", &pp->damping) ||
        get_double(d, "ground_k", &pp->ground_k) || get_double(d, "ground_b", &pp->ground_b) ||
        get_int(d, "has_wall", &has_wall) || get_double(d, "wall_q", &pp->wall_q) ||
        get_double(d, "wall_k", &pp->wall_k) || get_double(d, "wall_b", &pp->wall_b) ||
        get_int(d, "has_profile", &has_profile) || get_double(d, "q0", &pp->q0) ||
        get_double(d, "v0", &pp->v0) || get_zoh(d, "step", pp->step) ||
        get_zoh(d, "sub", pp->sub) || get_int(d, "has_release", &has_release) ||
        get_double(d, "release_t", &pp->release_t) || get_zoh(d, "step_rel", pp->step_rel) ||
        get_zoh(d, "sub_rel", pp->sub_rel))
        return -1;
    pp->has_wall = (int)has_wall;
    pp->has_profile = (int)has_profile;
    pp->has_release = (int)has_release;
    return 0;
}

static int Loop_init(LoopObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"spec", NULL};
    PyObject *spec, *plants, *pt = NULL, *pf = NULL;
    bl_params p;
    long long n_joints, substeps, seed_lo, seed_hi, d1, d2, velocity, actuation, has_enc, bits,
        has_force, flush_tiny, tracking_periods, reset_periods;
    double *tbuf = NULL, *fbuf = NULL;
    Py_ssize_t np_ = 0;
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
    memset(&p, 0, sizeof p);
    if (get_int(spec, "n_joints", &n_joints) || get_double(spec, "period", &p.period) ||
        get_int(spec, "substeps", &substeps) || get_int(spec, "flush_tiny", &flush_tiny) ||
        get_int(spec, "seed_lo", &seed_lo) || get_int(spec, "seed_hi", &seed_hi) ||
        get_double(spec, "kp", &p.ctl.kp) || get_double(spec, "kv", &p.ctl.kv) ||
        get_double(spec, "kd", &p.ctl.kd) || get_double(spec, "pe", &p.ctl.pe) ||
        get_double(spec, "alpha", &p.ctl.alpha) || get_int(spec, "d1", &d1) ||
        get_int(spec, "d2", &d2) || get_int(spec, "velocity", &velocity) ||
        get_double(spec, "filter_a", &p.ctl.filter_a) || get_int(spec, "actuation", &actuation) ||
        get_double(spec, "u_max", &p.ctl.u_max) || get_int(spec, "has_encoder", &has_enc) ||
        get_double(spec, "rad_per_count", &p.sensor.rad_per_count) ||
        get_int(spec, "register_bits", &bits) || get_int(spec, "has_force", &has_force) ||
        get_double(spec, "sensitivity", &p.sensor.sensitivity) ||
        get_double(spec, "arm", &p.sensor.arm) ||
        get_double(spec, "noise_std", &p.sensor.noise_std) ||
        get_double(spec, "limit_position", &p.limits.position) ||
        get_double(spec, "limit_velocity", &p.limits.velocity) ||
        get_double(spec, "limit_command", &p.limits.command) ||
        get_double(spec, "limit_tracking", &p.limits.tracking) ||
        get_int(spec, "tracking_periods", &tracking_periods) ||
        get_int(spec, "reset_periods", &reset_periods) ||
        get_double(spec, "engage_periods", &p.engage_periods) ||
        get_double(spec, "engage_step_max", &p.engage_step_max))
        return -1;
    if (reset_periods < 1 || reset_periods > 1000000000LL) {
        PyErr_SetString(PyExc_ValueError, "loop spec: reset_periods must be 1..1e9");
        return -1;
    }
    p.limits.tracking_periods = (int)tracking_periods;
    p.reset_periods = (int)reset_periods;
    /* range checks before narrowing to int: 2**32 must not become 0 */
    if (n_joints < 1 || n_joints > BL_MAX_JOINTS || substeps < 1 || substeps > BL_MAX_SUBSTEPS ||
        d1 < 0 || d1 > 1000000 || d2 < 0 || d2 > 1000000 || velocity < 0 || velocity > 2 ||
        actuation < 0 || actuation > 1 || tracking_periods < 1 || tracking_periods > 1000000000LL ||
        !(p.period > 0.0) || !(p.ctl.alpha > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "loop spec: a value is out of range (joints 1..16, "
                                          "substeps 1..1000, delays 0..1e6, known codes, period "
                                          "and alpha > 0)");
        return -1;
    }
    p.n_joints = (int)n_joints;
    p.substeps = (int)substeps;
    p.flush_tiny = (int)flush_tiny;
    p.seed = ((uint64_t)seed_hi << 32) | (uint64_t)(uint32_t)seed_lo;
    p.ctl.d1 = (int)d1;
    p.ctl.d2 = (int)d2;
    p.ctl.velocity = (int)velocity;
    p.ctl.actuation = (int)actuation;
    p.sensor.has_encoder = (int)has_enc;
    p.sensor.register_bits = (int)bits;
    p.sensor.has_force = (int)has_force;
    {
        double home[2];
        if (get_doubles(spec, "enc_home", home, 2))
            return -1;
        if (!(fabs(home[0]) < 4e18 && fabs(home[1]) < 4e18)) {
            PyErr_SetString(PyExc_ValueError, "loop spec: enc_home out of range");
            return -1;
        }
        p.sensor.home[0] = (int64_t)home[0];
        p.sensor.home[1] = (int64_t)home[1];
    }
    if (bits < 2 || bits > 32) {
        PyErr_SetString(PyExc_ValueError, "loop spec: register_bits must be 2..32");
        return -1;
    }

    plants = PyDict_GetItemString(spec, "plant");
    if (!plants || !PyList_Check(plants) || PyList_GET_SIZE(plants) != 2) {
        PyErr_SetString(PyExc_ValueError, "loop spec: 'plant' must be a list [master, slave]");
        return -1;
    }
    if (parse_plant(PyList_GET_ITEM(plants, 0), &p.plant[0]) ||
        parse_plant(PyList_GET_ITEM(plants, 1), &p.plant[1]))
        return -1;

    pt = PyDict_GetItemString(spec, "profile_t");
    pf = PyDict_GetItemString(spec, "profile_f");
    if (!pt || !pf) {
        PyErr_SetString(PyExc_KeyError, "loop spec: missing 'profile_t'/'profile_f'");
        return -1;
    }
    np_ = PySequence_Size(pt);
    if (np_ < 0 || PySequence_Size(pf) != np_) {
        PyErr_SetString(PyExc_ValueError, "loop spec: profile_t and profile_f differ in length");
        return -1;
    }
    tbuf = PyMem_Calloc((size_t)np_ + 1, sizeof(double));
    fbuf = PyMem_Calloc((size_t)np_ + 1, sizeof(double));
    if (!tbuf || !fbuf) {
        PyMem_Free(tbuf);
        PyMem_Free(fbuf);
        PyErr_NoMemory();
        return -1;
    }
    if (get_doubles(spec, "profile_t", tbuf, np_) || get_doubles(spec, "profile_f", fbuf, np_)) {
        PyMem_Free(tbuf);
        PyMem_Free(fbuf);
        return -1;
    }
    p.profile.n = (int)np_;
    rc = bl_loop_init(&self->loop, &p, tbuf, fbuf);
    PyMem_Free(tbuf);
    PyMem_Free(fbuf);
    if (rc) {
        PyErr_SetString(PyExc_ValueError,
                        "loop spec: out of range (joints 1..16, substeps 1..1000, delays >= 0)");
        return -1;
    }
    self->ready = 1;
    return 0;
}

static void Loop_dealloc(LoopObject *self)
{
    Py_XDECREF(self->bus);
    if (self->ready)
        bl_loop_free(&self->loop);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int check_ready(LoopObject *self)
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
    if (check_ready(self))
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
    if (check_ready(self))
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
    if (check_ready(self))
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
    if (check_ready(self))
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

/* sense(t, out): the plant's drive-side readings at t, for the drive emulator.  out gets,
 * per side then joint, 6 float64: encoder register, force sensor (V), q, v, f_ext, f*. */
static PyObject *Loop_sense(LoopObject *self, PyObject *args)
{
    double t;
    Py_buffer buf;
    int side, j, n;
    if (check_ready(self))
        return NULL;
    if (!PyArg_ParseTuple(args, "dw*", &t, &buf))
        return NULL;
    n = self->loop.p.n_joints;
    if ((size_t)buf.len < (size_t)(2 * n * 6) * sizeof(double) || self->rt_busy) {
        PyBuffer_Release(&buf);
        PyErr_SetString(PyExc_ValueError,
                        "sense: out needs 12 * n_joints doubles (and an idle loop)");
        return NULL;
    }
    bl_plant_only_sense(&self->loop, t);
    for (side = 0; side < 2; side++)
        for (j = 0; j < n; j++) {
            const bl_measurement *m = &self->loop.meas[side][j];
            double *o = (double *)buf.buf + (side * n + j) * 6;
            o[0] = (double)m->enc_reg;
            o[1] = m->force_v;
            o[2] = m->q_true;
            o[3] = m->v_true;
            o[4] = m->f_ext;
            o[5] = m->f_star;
        }
    PyBuffer_Release(&buf);
    Py_RETURN_NONE;
}

/* advance(t, applied, n_sub=-1): hold `applied` (2 * n_joints float64, master joints first)
 * and integrate from t: one period (n_sub < 0) or n_sub sub-steps of T/substeps. */
static PyObject *Loop_advance(LoopObject *self, PyObject *args)
{
    double t;
    Py_buffer buf;
    int n_sub = -1, n;
    if (check_ready(self))
        return NULL;
    if (!PyArg_ParseTuple(args, "dy*|i", &t, &buf, &n_sub))
        return NULL;
    n = self->loop.p.n_joints;
    if ((size_t)buf.len < (size_t)(2 * n) * sizeof(double) || self->rt_busy || n_sub > 100000000) {
        PyBuffer_Release(&buf);
        PyErr_SetString(PyExc_ValueError, "advance: applied needs 2 * n_joints doubles");
        return NULL;
    }
    bl_plant_only_advance(&self->loop, t, (const double *)buf.buf, n_sub);
    PyBuffer_Release(&buf);
    Py_RETURN_NONE;
}

/* attach_can(bus, fd, master_nodes, slave_nodes, wait_s, missing_limit): from now on the
 * loop reads and writes CANopen frames on fd (the bus's fileno(); the bus object is kept
 * alive).  Not while running. */
static PyObject *Loop_attach_can(LoopObject *self, PyObject *args)
{
    PyObject *bus, *mn, *sn;
    int fd, limit, j;
    double wait_s;
    if (check_ready(self))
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

static PyMethodDef Loop_methods[] = {
    {"attach_can", (PyCFunction)Loop_attach_can, METH_VARARGS,
     "attach_can(bus, fd, master_nodes, slave_nodes, wait_s, missing_limit)"},
    {"can_stats", (PyCFunction)Loop_can_stats, METH_NOARGS, "the can driver's counters"},
    {"sense", (PyCFunction)Loop_sense, METH_VARARGS, "sense(t, out): drive-side readings at t"},
    {"advance", (PyCFunction)Loop_advance, METH_VARARGS,
     "advance(t, applied, n_sub=-1): integrate the plant from t"},
    {"run", (PyCFunction)(void (*)(void))Loop_run, METH_VARARGS | METH_KEYWORDS,
     "run(out, n): n lock-step periods, records into out."},
    {"reset", (PyCFunction)Loop_reset, METH_NOARGS, "Back to the initial state."},
    {"command", (PyCFunction)(void (*)(void))Loop_command, METH_VARARGS | METH_KEYWORDS,
     "command(estop=None, reset=False): e-stop and reset between lock-step batches"},
    {"status", (PyCFunction)Loop_status, METH_NOARGS, "fault, fault_active, state, reset_pending"},
    {NULL, NULL, 0, NULL}};

static PyGetSetDef Loop_getset[] = {
    {"k", (getter)Loop_get_k, NULL, "periods done", NULL},
    {"stride", (getter)Loop_get_stride, NULL, "float64 values per record", NULL},
    {NULL, NULL, NULL, NULL, NULL}};

static PyTypeObject LoopType = {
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

/* ---- RealTime: the hard-period runner ------------------------------------------------ */

typedef struct {
    PyObject_HEAD
    bl_rt rt;
    LoopObject *loop;
    int ready;
    bl_command cmd; /* the supervisor's copy of what it last wrote */
} RealTimeObject;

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
    if (check_ready((LoopObject *)loop))
        return -1;
    if (((LoopObject *)loop)->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop already has a real-time runner");
        return -1;
    }
    if (get_int(d, "period_ns", &period_ns) || get_int(d, "priority", &priority) ||
        get_int(d, "cpu", &cpu) || get_int(d, "spin_ns", &spin_ns) ||
        get_int(d, "catch_up", &catch_up) || get_int(d, "overrun_limit", &overrun_limit) ||
        get_int(d, "period_limit_periods", &plp) || get_int(d, "tmax_ns", &tmax_ns) ||
        get_int(d, "heartbeat_timeout_ns", &hb_ns) || get_int(d, "max_periods", &max_periods) ||
        get_int(d, "stop_periods", &stop_periods) || get_int(d, "lock_memory", &lock_memory) ||
        get_int(d, "ring_capacity", &ring_capacity))
        return -1;
    {
        /* optional: a runner built without it does not check stalls */
        PyObject *ms = PyDict_GetItemString(d, "max_stall_ns");
        max_stall_ns = 0;
        if (ms && get_int(d, "max_stall_ns", &max_stall_ns))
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

static PyTypeObject RealTimeType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.RealTime",
    .tp_basicsize = sizeof(RealTimeObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The hard-period runner of a Loop: RealTime(loop, params).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)RealTime_init,
    .tp_dealloc = (destructor)RealTime_dealloc,
    .tp_methods = RealTime_methods,
};

/* filter_run(a, x, y, y0): the controller's velocity smoother over a buffer. */
static PyObject *mod_filter_run(PyObject *m, PyObject *args)
{
    Py_buffer x, y;
    double a, y0;
    (void)m;
    if (!PyArg_ParseTuple(args, "dy*w*d", &a, &x, &y, &y0))
        return NULL;
    if (x.len != y.len || x.len % (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(&x);
        PyBuffer_Release(&y);
        PyErr_SetString(PyExc_ValueError, "x and y must be float64 buffers of equal length");
        return NULL;
    }
    bl_filter_run(a, (const double *)x.buf, (double *)y.buf, (size_t)x.len / sizeof(double), y0);
    PyBuffer_Release(&x);
    PyBuffer_Release(&y);
    Py_RETURN_NONE;
}

/* gauss(seed, stream, out): the sensor noise stream, for conformance tests. */
static PyObject *mod_gauss(PyObject *m, PyObject *args)
{
    unsigned long long seed, stream;
    Py_buffer out;
    bl_rng r;
    size_t i, n;
    (void)m;
    if (!PyArg_ParseTuple(args, "KKw*", &seed, &stream, &out))
        return NULL;
    bl_rng_seed(&r, seed, stream);
    n = (size_t)out.len / sizeof(double);
    for (i = 0; i < n; i++)
        ((double *)out.buf)[i] = bl_rng_gauss(&r);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

static PyObject *names_tuple(const char *const *names, int n)
{
    PyObject *t = PyTuple_New(n);
    int i;
    if (!t)
        return NULL;
    for (i = 0; i < n; i++) {
        PyObject *s = PyUnicode_FromString(names[i]);
        if (!s) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, s);
    }
    return t;
}

/* probe_rt(priority): can a thread get SCHED_FIFO here?  0 if so, else the errno. */
static void *probe_thread(void *arg)
{
    (void)arg;
    return NULL;
}

static PyObject *mod_probe_rt(PyObject *m, PyObject *args)
{
    int prio, rc;
    pthread_attr_t attr;
    pthread_t th;
    struct sched_param sp;
    (void)m;
    if (!PyArg_ParseTuple(args, "i", &prio))
        return NULL;
    pthread_attr_init(&attr);
    pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED);
    pthread_attr_setschedpolicy(&attr, SCHED_FIFO);
    memset(&sp, 0, sizeof sp);
    sp.sched_priority = prio;
    pthread_attr_setschedparam(&attr, &sp);
    rc = pthread_create(&th, &attr, probe_thread, NULL);
    pthread_attr_destroy(&attr);
    if (rc == 0)
        pthread_join(th, NULL);
    return PyLong_FromLong(rc);
}

static PyMethodDef mod_methods[] = {
    {"probe_rt", mod_probe_rt, METH_VARARGS, "probe_rt(priority) -> 0 or errno"},
    {"filter_run", mod_filter_run, METH_VARARGS, "filter_run(a, x, y, y0)"},
    {"gauss", mod_gauss, METH_VARARGS, "gauss(seed, stream, out)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef rt_module = {PyModuleDef_HEAD_INIT, "_rt",
                                       "bilateral's real-time core (C).", -1, mod_methods};

PyMODINIT_FUNC PyInit__rt(void)
{
    /* Field names in the order of the enums in bilateral_rt.h; record.py must agree. */
    static const char *const header[BL_F_COUNT] = {
        "k", "t", "wake_latency_ns", "compute_ns", "overruns", "fault", "state"};
    static const char *const joint[BL_J_COUNT] = {"q",       "v",      "q_meas",  "v_est",
                                                  "enc_reg", "tau",    "command", "applied",
                                                  "f_ext",   "f_meas", "f_star"};
    PyObject *m;
    if (PyType_Ready(&LoopType) < 0 || PyType_Ready(&RealTimeType) < 0)
        return NULL;
    m = PyModule_Create(&rt_module);
    if (!m)
        return NULL;
    Py_INCREF(&LoopType);
    Py_INCREF(&RealTimeType);
    if (PyModule_AddObject(m, "Loop", (PyObject *)&LoopType) < 0 ||
        PyModule_AddObject(m, "RealTime", (PyObject *)&RealTimeType) < 0 ||
        PyModule_AddIntConstant(m, "HIST_BINS", BL_HIST_BINS) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_OVERRUN", BL_FAULT_OVERRUN) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_NONFINITE", BL_FAULT_NONFINITE) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_POSITION", BL_FAULT_POSITION) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_VELOCITY", BL_FAULT_VELOCITY) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_COMMAND", BL_FAULT_COMMAND) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_TRACKING", BL_FAULT_TRACKING) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_HEARTBEAT", BL_FAULT_HEARTBEAT) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_ESTOP", BL_FAULT_ESTOP) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_PERIOD", BL_FAULT_PERIOD) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_DRIVER", BL_FAULT_DRIVER) < 0 ||
        PyModule_AddIntConstant(m, "FAULT_STALL", BL_FAULT_STALL) < 0 ||
        PyModule_AddIntConstant(m, "STATE_CONFIGURED", BL_STATE_CONFIGURED) < 0 ||
        PyModule_AddIntConstant(m, "STATE_ARMED", BL_STATE_ARMED) < 0 ||
        PyModule_AddIntConstant(m, "STATE_RUNNING", BL_STATE_RUNNING) < 0 ||
        PyModule_AddIntConstant(m, "STATE_STOPPING", BL_STATE_STOPPING) < 0 ||
        PyModule_AddIntConstant(m, "STATE_STOPPED", BL_STATE_STOPPED) < 0 ||
        PyModule_AddIntConstant(m, "STATE_FAULT", BL_STATE_FAULT) < 0 ||
        PyModule_AddIntConstant(m, "STATE_ENGAGING", BL_STATE_ENGAGING) < 0 ||
        PyModule_AddObject(m, "HEADER_FIELDS", names_tuple(header, BL_F_COUNT)) < 0 ||
        PyModule_AddObject(m, "JOINT_FIELDS", names_tuple(joint, BL_J_COUNT)) < 0 ||
        PyModule_AddIntConstant(m, "MAX_JOINTS", BL_MAX_JOINTS) < 0 ||
        PyModule_AddIntConstant(m, "MAX_SUBSTEPS", BL_MAX_SUBSTEPS) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
