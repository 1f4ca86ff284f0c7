/* can_emu_py.c - _rt.CanEmu, the Python face of can_emu.c for hil/can_emulator.py.
 *
 * CanEmu(plant, fd, nodes, n_joints, lockstep, period, h, saturation): the C path over the
 * emulator's _rt.Plant (referenced and held: Plant.__init__ refuses to re-initialise it until
 * stop(); the thread touches it only while engaged) and its own dup of the bus fd (closed by
 * stop() once the thread is joined, so the caller may close the bus any time).  The state
 * moves as dicts of the field names below, which hil/can_emulator.py maps to its drives'
 * attributes.  A method holds the process lock only to copy the state in or out: every Python
 * object is built outside it (a GC run there could switch threads while the lock is held).
 * engaged() and alive() are atomic reads; wait() releases the GIL.  Not RT-safe, all of it
 * (the thread it starts is).
 *
 * Compiled only with Python's headers (the extension's build); tests/c/run.sh builds the core
 * without them, and this file is empty there.
 */
#if __has_include(<Python.h>)
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <stddef.h>
#include <unistd.h>

#include "can_emu.h"
#include "module.h"

typedef struct {
    PyObject_HEAD
    bl_can_emu *emu; /* NULL until initialised */
    PyObject *plant; /* the _rt.Plant it integrates (held, see module_plant.c, until stop()) */
    int holds;       /* it holds the Plant */
} CanEmuObject;

enum { F_INT, F_I32, F_I64, F_DBL, F_U8, F_U16, F_U64 };
typedef struct {
    const char *name;
    size_t off;
    int kind;
} field;

#define DF(n, k)                                                                                   \
    {                                                                                              \
#n, offsetof(bl_can_emu_drive, n), k                                                       \
    }
static const field drive_fields[] = {DF(nmt, F_INT),
                                     DF(state, F_INT),
                                     DF(cw, F_U16),
                                     DF(answered, F_INT),
                                     DF(error_code, F_U16),
                                     DF(error_register, F_U8),
                                     DF(cause_active, F_INT),
                                     DF(command_uv, F_I32),
                                     DF(output, F_DBL),
                                     DF(pending, F_INT),
                                     DF(pend_cw, F_INT),
                                     DF(pend_tag, F_INT),
                                     DF(pend_cmd, F_I32),
                                     DF(armed, F_INT),
                                     DF(pd_k, F_I64),
                                     DF(pd_wall, F_DBL),
                                     DF(wd_s, F_DBL),
                                     DF(wd_periods, F_DBL),
                                     DF(wd_due, F_DBL),
                                     DF(wd_ms, F_INT),
                                     DF(hb_ms, F_INT),
                                     DF(hb_due, F_DBL),
                                     DF(last_enc, F_I64),
                                     DF(last_force_mv, F_I64),
                                     DF(last_echo, F_I64),
                                     DF(last_sw, F_I64),
                                     DF(watchdog_trips, F_U64),
                                     DF(fault_resets, F_U64),
                                     DF(fault_resets_refused, F_U64),
                                     {NULL, 0, 0}};
#define EF(n, k)                                                                                   \
    {                                                                                              \
#n, offsetof(bl_can_emu, n), k                                                             \
    }
static const field emu_fields[] = {
    EF(started, F_INT),       EF(k, F_I64),           EF(sub, F_I64), EF(wall_ref, F_DBL),
    EF(work_ns_total, F_I64), EF(work_ns_max, F_I64), {NULL, 0, 0}};
/* the counters' names, in the order of can_emu.h's enums (the Python counters' names) */
static const char *const drive_counts[BL_CANEMU_NC] = {
    "syncs",         "tpdos_sent",         "rpdos_received",
    "rpdos_ignored", "rpdo_length_errors", "rpdo_counter_errors",
    "emcys_sent",    "heartbeats_sent"};
static const char *const emu_counts[BL_CANEMU_NE] = {
    "syncs", "syncs_ignored", "sync_counter_errors", "frames_ignored", "send_errors"};

static int ready(CanEmuObject *self)
{
    if (!self->emu) {
        PyErr_SetString(PyExc_RuntimeError, "CanEmu is not initialised");
        return -1;
    }
    return 0;
}

/* ---- state <-> dicts -------------------------------------------------------------------- */

static int put_fields(PyObject *d, const void *base, const field *fs)
{
    for (; fs->name; fs++) {
        const char *p = (const char *)base + fs->off;
        PyObject *v;
        if (fs->kind == F_INT)
            v = PyLong_FromLong(*(const int *)p);
        else if (fs->kind == F_I32)
            v = PyLong_FromLong(*(const int32_t *)p);
        else if (fs->kind == F_I64)
            v = PyLong_FromLongLong(*(const int64_t *)p);
        else if (fs->kind == F_U8)
            v = PyLong_FromLong(*(const uint8_t *)p);
        else if (fs->kind == F_U16)
            v = PyLong_FromLong(*(const uint16_t *)p);
        else if (fs->kind == F_U64)
            v = PyLong_FromUnsignedLongLong(*(const uint64_t *)p);
        else
            v = PyFloat_FromDouble(*(const double *)p);
        if (!v || PyDict_SetItemString(d, fs->name, v) < 0) {
            Py_XDECREF(v);
            return -1;
        }
        Py_DECREF(v);
    }
    return 0;
}

static int put_counts(PyObject *d, const uint64_t *c, const char *const *names, int n)
{
    int i;
    for (i = 0; i < n; i++) {
        PyObject *v = PyLong_FromUnsignedLongLong(c[i]);
        if (!v || PyDict_SetItemString(d, names[i], v) < 0) {
            Py_XDECREF(v);
            return -1;
        }
        Py_DECREF(v);
    }
    return 0;
}

static PyObject *req(PyObject *d, const char *name)
{
    PyObject *v = PyDict_GetItemString(d, name);
    if (!v)
        PyErr_Format(PyExc_KeyError, "CanEmu state: %s missing", name);
    return v;
}

static int get_fields(PyObject *d, void *base, const field *fs)
{
    for (; fs->name; fs++) {
        char *p = (char *)base + fs->off;
        PyObject *v = req(d, fs->name);
        if (!v)
            return -1;
        if (fs->kind == F_DBL) {
            double x = PyFloat_AsDouble(v);
            if (x == -1.0 && PyErr_Occurred())
                return -1;
            *(double *)p = x;
        } else if (fs->kind == F_U64) {
            unsigned long long x = PyLong_AsUnsignedLongLong(v);
            if (x == (unsigned long long)-1 && PyErr_Occurred())
                return -1;
            *(uint64_t *)p = x;
        } else {
            long long x = PyLong_AsLongLong(v);
            if (x == -1 && PyErr_Occurred())
                return -1;
            if ((fs->kind == F_U8 && (x < 0 || x > 0xFF)) ||
                (fs->kind == F_U16 && (x < 0 || x > 0xFFFF))) {
                PyErr_Format(PyExc_OverflowError, "CanEmu state: %s out of range", fs->name);
                return -1;
            }
            if (fs->kind == F_U8)
                *(uint8_t *)p = (uint8_t)x;
            else if (fs->kind == F_U16)
                *(uint16_t *)p = (uint16_t)x;
            else if (fs->kind == F_I64)
                *(int64_t *)p = x;
            else if (fs->kind == F_I32)
                *(int32_t *)p = (int32_t)x;
            else
                *(int *)p = (int)x;
        }
    }
    return 0;
}

static int get_counts(PyObject *d, uint64_t *c, const char *const *names, int n)
{
    int i;
    for (i = 0; i < n; i++) {
        PyObject *v = req(d, names[i]);
        unsigned long long x;
        if (!v)
            return -1;
        x = PyLong_AsUnsignedLongLong(v);
        if (x == (unsigned long long)-1 && PyErr_Occurred())
            return -1;
        c[i] = x;
    }
    return 0;
}

/* (emu dict, [drive dicts]) of a copy of the state (taken under the lock, built outside it). */
static PyObject *state_tuple(const bl_can_emu *E)
{
    PyObject *emu = PyDict_New(), *drives = PyList_New(E->n_drives), *applied;
    int i;
    if (!emu || !drives)
        goto fail;
    if (put_fields(emu, E, emu_fields) || put_counts(emu, E->counts, emu_counts, BL_CANEMU_NE))
        goto fail;
    applied = PyList_New(E->n_drives);
    if (!applied)
        goto fail;
    for (i = 0; i < E->n_drives; i++) {
        PyObject *x = PyFloat_FromDouble(E->applied[i]);
        if (!x) {
            Py_DECREF(applied);
            goto fail;
        }
        PyList_SET_ITEM(applied, i, x);
    }
    if (PyDict_SetItemString(emu, "applied", applied) < 0) {
        Py_DECREF(applied);
        goto fail;
    }
    Py_DECREF(applied);
    for (i = 0; i < E->n_drives; i++) {
        PyObject *d = PyDict_New();
        if (!d)
            goto fail;
        PyList_SET_ITEM(drives, i, d);
        if (put_fields(d, &E->drive[i], drive_fields) ||
            put_counts(d, E->drive[i].counts, drive_counts, BL_CANEMU_NC))
            goto fail;
    }
    return Py_BuildValue("(NN)", emu, drives);
fail:
    Py_XDECREF(emu);
    Py_XDECREF(drives);
    return NULL;
}

static int CanEmu_init(CanEmuObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"plant",  "fd", "nodes",      "n_joints", "lockstep",
                             "period", "h",  "saturation", "priority", NULL};
    PyObject *plant, *nodes, *sat;
    int fd, n_joints, lockstep, rc, priority = 0;
    double period, h;
    Py_ssize_t n, i;
    bl_can_emu *E;
    if (self->emu) {
        PyErr_SetString(PyExc_RuntimeError, "CanEmu is initialised already");
        return -1;
    }
    if (!PyArg_ParseTupleAndKeywords(args, kw, "O!iOipddO|i", kwlist, &PlantType, &plant, &fd,
                                     &nodes, &n_joints, &lockstep, &period, &h, &sat, &priority))
        return -1;
    if (!((PlantObject *)plant)->ready) {
        PyErr_SetString(PyExc_ValueError, "CanEmu: the Plant is not initialised");
        return -1;
    }
    if (n_joints != ((PlantObject *)plant)->plant.p.n_joints) {
        PyErr_Format(PyExc_ValueError, "CanEmu: n_joints %d, but the Plant has %d joints", n_joints,
                     ((PlantObject *)plant)->plant.p.n_joints);
        return -1;
    }
    if (sat != Py_None) {
        double x = PyFloat_AsDouble(sat);
        if (x == -1.0 && PyErr_Occurred())
            return -1;
    }
    n = PySequence_Size(nodes);
    if (n < 0)
        return -1;
    if (n < 1 || n > BL_CANEMU_MAX_DRIVES || n != 2 * n_joints || !(h > 0) || !(period > 0)) {
        PyErr_SetString(PyExc_ValueError, "CanEmu: 2 x n_joints nodes, period and h > 0");
        return -1;
    }
    E = (bl_can_emu *)PyMem_Calloc(1, sizeof *E);
    if (!E) {
        PyErr_NoMemory();
        return -1;
    }
    E->n_drives = (int)n;
    E->n_joints = n_joints;
    E->lockstep = lockstep;
    E->fd = -1; /* its own dup, below, once everything else is checked */
    E->priority = priority < 0 ? 0 : (priority > 99 ? 99 : priority);
    E->period = period;
    E->h = h;
    E->saturation = sat == Py_None ? NAN : PyFloat_AsDouble(sat);
    E->plant = &((PlantObject *)plant)->plant;
    E->wake_fd = E->notify_fd = -1;
    for (i = 0; i < n; i++) {
        PyObject *it = PySequence_GetItem(nodes, i);
        int node, index;
        if (!it || !PyArg_ParseTuple(it, "ii", &node, &index) || node < 1 || node > 127 ||
            index < 0 || index >= n) {
            Py_XDECREF(it);
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "CanEmu: nodes are (node id 1..127, index)");
            PyMem_Free(E);
            return -1;
        }
        Py_DECREF(it);
        E->drive[i].node_id = node;
        E->drive[i].index = index;
        E->drive[i].tpdo_id = 0x180u + (uint32_t)node;
        E->drive[i].rpdo_id = 0x200u + (uint32_t)node;
        E->drive[i].emcy_id = 0x080u + (uint32_t)node;
        E->drive[i].hb_id = 0x700u + (uint32_t)node;
        E->drive[i].hb_due = E->drive[i].wd_due = INFINITY;
        E->drive[i].last_sw = -1;
    }
    if (PyErr_Occurred() || (rc = bl_can_emu_init(E)) != 0) {
        if (!PyErr_Occurred()) {
            errno = -rc;
            PyErr_SetFromErrno(PyExc_OSError);
        }
        PyMem_Free(E);
        return -1;
    }
    E->fd = dup(fd);
    if (E->fd >= 0)
        (void)fcntl(E->fd, F_SETFD, FD_CLOEXEC);
    if (E->fd < 0 || bl_plant_hold(plant, 1) < 0) {
        if (E->fd < 0)
            PyErr_SetFromErrno(PyExc_OSError);
        bl_can_emu_close(E);
        PyMem_Free(E);
        return -1;
    }
    Py_INCREF(plant);
    self->plant = plant;
    self->holds = 1;
    self->emu = E;
    return 0;
}

/* The thread joined, the fd closed, the Plant's hold released: what stop() and dealloc do. */
static void finish(CanEmuObject *self)
{
    Py_BEGIN_ALLOW_THREADS
    bl_can_emu_stop(self->emu);
    Py_END_ALLOW_THREADS
    if (self->holds) {
        bl_plant_hold(self->plant, -1);
        self->holds = 0;
    }
}

static void CanEmu_dealloc(CanEmuObject *self)
{
    if (self->emu) {
        finish(self);
        bl_can_emu_close(self->emu);
        PyMem_Free(self->emu);
    }
    Py_XDECREF(self->plant);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *CanEmu_start(CanEmuObject *self, PyObject *unused)
{
    int rc;
    (void)unused;
    if (ready(self))
        return NULL;
    rc = bl_can_emu_start(self->emu);
    if (rc == EBADF) {
        PyErr_SetString(PyExc_RuntimeError, "CanEmu: stopped (its fd is closed)");
        return NULL;
    }
    if (rc) {
        errno = rc;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    return PyBool_FromLong(self->emu->priority_ok);
}

static PyObject *CanEmu_stop(CanEmuObject *self, PyObject *unused)
{
    (void)unused;
    if (ready(self))
        return NULL;
    finish(self);
    Py_RETURN_NONE;
}

/* engage(emu, drives): the state into C, then the thread reads the bus. */
static PyObject *CanEmu_engage(CanEmuObject *self, PyObject *args)
{
    PyObject *emu, *drives, *applied;
    bl_can_emu *E;
    bl_can_emu tmp_counts;
    bl_can_emu_drive tmp[BL_CANEMU_MAX_DRIVES];
    double ap[BL_CANEMU_MAX_DRIVES];
    int i;
    if (ready(self) || !PyArg_ParseTuple(args, "O!O!", &PyDict_Type, &emu, &PyList_Type, &drives))
        return NULL;
    E = self->emu;
    /* only [sup] (this thread, the GIL held) sets it: no race between this check and the copy */
    if (atomic_load(&E->engaged)) {
        PyErr_SetString(PyExc_RuntimeError, "engage: the C path is engaged already");
        return NULL;
    }
    if (!atomic_load(&E->alive)) {
        PyErr_SetString(PyExc_RuntimeError, "engage: the C path's thread is not running");
        return NULL;
    }
    if (PyList_GET_SIZE(drives) != E->n_drives) {
        PyErr_SetString(PyExc_ValueError, "engage: one dict per drive");
        return NULL;
    }
    /* parse everything first, so a bad value changes nothing */
    memset(&tmp_counts, 0, sizeof tmp_counts);
    if (get_fields(emu, &tmp_counts, emu_fields) ||
        get_counts(emu, tmp_counts.counts, emu_counts, BL_CANEMU_NE))
        return NULL;
    applied = req(emu, "applied");
    if (!applied)
        return NULL;
    for (i = 0; i < E->n_drives; i++) {
        PyObject *x = PySequence_GetItem(applied, i);
        if (!x)
            return NULL;
        ap[i] = PyFloat_AsDouble(x);
        Py_DECREF(x);
        if (ap[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    for (i = 0; i < E->n_drives; i++) {
        PyObject *d = PyList_GET_ITEM(drives, i);
        tmp[i] = E->drive[i];
        if (!PyDict_Check(d)) {
            PyErr_SetString(PyExc_TypeError, "engage: drive states are dicts");
            return NULL;
        }
        if (get_fields(d, &tmp[i], drive_fields) ||
            get_counts(d, tmp[i].counts, drive_counts, BL_CANEMU_NC))
            return NULL;
    }
    bl_can_emu_lock(E);
    E->started = tmp_counts.started;
    E->k = tmp_counts.k;
    E->sub = tmp_counts.sub;
    E->wall_ref = tmp_counts.wall_ref;
    E->work_ns_total = tmp_counts.work_ns_total;
    E->work_ns_max = tmp_counts.work_ns_max;
    memcpy(E->counts, tmp_counts.counts, sizeof E->counts);
    memcpy(E->applied, ap, sizeof ap);
    memcpy(E->drive, tmp, (size_t)E->n_drives * sizeof tmp[0]);
    E->handoff = BL_CANEMU_H_NONE;
    atomic_store(&E->engaged, 1);
    bl_can_emu_unlock(E);
    bl_can_emu_wake(E);
    Py_RETURN_NONE;
}

/* disengage() -> (emu, drives, frame or None, why): the state back to Python, with why the
 * thread stopped reading (BL_CANEMU_H_*: 0 it did not, 1 the frame it handed off, 2 the bus
 * failed or the thread exited, 3 a non-finite force reading: emu["bad_force"]).  None when not
 * engaged.  On an error nothing changes (the C path stays engaged, the frame waits). */
static PyObject *CanEmu_disengage(CanEmuObject *self, PyObject *unused)
{
    bl_can_emu *E, *copy;
    PyObject *st = NULL, *frame = NULL, *out = NULL;
    (void)unused;
    if (ready(self))
        return NULL;
    E = self->emu;
    if (!atomic_load(&E->engaged))
        Py_RETURN_NONE;
    copy = (bl_can_emu *)PyMem_Malloc(sizeof *copy);
    if (!copy)
        return PyErr_NoMemory();
    bl_can_emu_lock(E);
    atomic_store(&E->engaged, 0); /* the thread stops touching the state */
    memcpy(copy, E, sizeof *copy);
    bl_can_emu_unlock(E);
    st = state_tuple(copy);
    if (st && copy->handoff == BL_CANEMU_H_FRAME)
        frame = PyBytes_FromStringAndSize((const char *)copy->handoff_frame, copy->handoff_len);
    else if (st) {
        frame = Py_None;
        Py_INCREF(frame);
    }
    if (frame && copy->handoff == BL_CANEMU_H_NONFINITE) {
        PyObject *x = PyFloat_FromDouble(copy->bad_force);
        if (!x || PyDict_SetItemString(PyTuple_GET_ITEM(st, 0), "bad_force", x) < 0)
            Py_CLEAR(frame);
        Py_XDECREF(x);
    }
    if (frame)
        out = Py_BuildValue("(OONi)", PyTuple_GET_ITEM(st, 0), PyTuple_GET_ITEM(st, 1), frame,
                            copy->handoff);
    Py_XDECREF(st);
    if (!out) { /* as it was: the thread owns the state again, the frame still waits */
        bl_can_emu_lock(E);
        atomic_store(&E->engaged, 1);
        bl_can_emu_unlock(E);
        bl_can_emu_wake(E);
    } else {
        bl_can_emu_lock(E);
        E->handoff = BL_CANEMU_H_NONE;
        bl_can_emu_unlock(E);
    }
    PyMem_Free(copy);
    return out;
}

static PyObject *CanEmu_snapshot(CanEmuObject *self, PyObject *unused)
{
    bl_can_emu *copy;
    PyObject *st;
    (void)unused;
    if (ready(self))
        return NULL;
    copy = (bl_can_emu *)PyMem_Malloc(sizeof *copy);
    if (!copy)
        return PyErr_NoMemory();
    bl_can_emu_lock(self->emu);
    memcpy(copy, self->emu, sizeof *copy);
    bl_can_emu_unlock(self->emu);
    st = state_tuple(copy);
    PyMem_Free(copy);
    return st;
}

static PyObject *CanEmu_engaged(CanEmuObject *self, PyObject *unused)
{
    (void)unused;
    if (ready(self))
        return NULL;
    return PyBool_FromLong(atomic_load(&self->emu->engaged));
}

static PyObject *CanEmu_alive(CanEmuObject *self, PyObject *unused)
{
    (void)unused;
    if (ready(self))
        return NULL;
    return PyBool_FromLong(atomic_load(&self->emu->alive));
}

/* wait(timeout_s) -> bool: the thread handed a frame off (or notify() was called) within the
 * timeout; the notification is consumed.  The GIL is released. */
static PyObject *CanEmu_wait(CanEmuObject *self, PyObject *args)
{
    double timeout;
    struct pollfd p;
    int rc, ms;
    if (ready(self) || !PyArg_ParseTuple(args, "d", &timeout))
        return NULL;
    ms = timeout < 0 ? -1 : (timeout > 3600 ? 3600000 : (int)(timeout * 1e3 + 0.999));
    p.fd = self->emu->notify_fd;
    p.events = POLLIN;
    p.revents = 0;
    Py_BEGIN_ALLOW_THREADS
    rc = poll(&p, 1, ms);
    Py_END_ALLOW_THREADS
    if (rc < 0 && errno != EINTR)
        return PyErr_SetFromErrno(PyExc_OSError);
    if (rc > 0) {
        uint64_t v;
        ssize_t r = read(self->emu->notify_fd, &v, sizeof v);
        (void)r;
    }
    if (PyErr_CheckSignals())
        return NULL;
    return PyBool_FromLong(rc > 0);
}

/* notify(): wake wait() (another thread took the state back). */
static PyObject *CanEmu_notify(CanEmuObject *self, PyObject *unused)
{
    uint64_t one = 1;
    ssize_t r;
    (void)unused;
    if (ready(self))
        return NULL;
    r = write(self->emu->notify_fd, &one, sizeof one);
    (void)r;
    Py_RETURN_NONE;
}

static PyMethodDef CanEmu_methods[] = {
    {"start", (PyCFunction)CanEmu_start, METH_NOARGS,
     "start the thread (disengaged) -> it runs at SCHED_FIFO `priority`"},
    {"stop", (PyCFunction)CanEmu_stop, METH_NOARGS, "stop and join the thread"},
    {"engage", (PyCFunction)CanEmu_engage, METH_VARARGS,
     "engage(emu, drives): the state into C; the thread reads the bus"},
    {"disengage", (PyCFunction)CanEmu_disengage, METH_NOARGS,
     "disengage() -> (emu, drives, handed-off frame or None, why) or None: not engaged"},
    {"snapshot", (PyCFunction)CanEmu_snapshot, METH_NOARGS,
     "snapshot() -> (emu, drives): the state as it is, without taking it back"},
    {"engaged", (PyCFunction)CanEmu_engaged, METH_NOARGS, "engaged() -> bool"},
    {"alive", (PyCFunction)CanEmu_alive, METH_NOARGS,
     "alive() -> bool: the thread runs (it has not exited, nor been stopped)"},
    {"wait", (PyCFunction)CanEmu_wait, METH_VARARGS,
     "wait(timeout_s) -> bool: a frame was handed off or notify() called"},
    {"notify", (PyCFunction)CanEmu_notify, METH_NOARGS, "wake wait()"},
    {NULL, NULL, 0, NULL}};

PyTypeObject CanEmuType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.CanEmu",
    .tp_basicsize = sizeof(CanEmuObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The CAN drive emulator's per-frame path in C (can_emu.h).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)CanEmu_init,
    .tp_dealloc = (destructor)CanEmu_dealloc,
    .tp_methods = CanEmu_methods,
};
#endif
