/* module_ecat.c - _rt.EcatSlaves, the emulated EtherCAT segment (ecat_emu.h): its creation,
 * the frame path, the socket and the thread, the method table; the control and query methods
 * are in module_ecat_ctl.c.  Also the CiA 402 state machine's _rt.cia402_next /
 * cia402_statusword / CIA402_STATES (cia402.h).
 *
 * The frame path is C: process() runs a frame through the segment in the caller's thread with
 * the GIL released, and start() hands the socket to a C thread that does the same for each
 * frame.  The other methods are the emulator's Python side (the CoE server, fault injection,
 * the CLI): they never block the frame path.  While the thread runs, a control call is queued
 * for it (it wakes at once) and the readings come from the slaves' published snapshots; with
 * no thread, the call takes the segment's process lock and applies at once.  Not RT-safe, all
 * of it (Python).
 */
#include <errno.h>
#include <string.h>
#include <unistd.h>

#include "cia402.h"
#include "ecat_emu.h"
#include "ecat_emu_py.h"
#include "module.h"

int bl_py_ecat_ready(EcatSlavesObject *self)
{
    if (!self->emu) {
        PyErr_SetString(PyExc_RuntimeError, "EcatSlaves is not initialised");
        return -1;
    }
    return 0;
}

static int opt_int(PyObject *opts, const char *key, long long dflt, long long *out)
{
    PyObject *v = opts ? PyDict_GetItemString(opts, key) : NULL; /* borrowed */
    if (!v) {
        *out = dflt;
        return 0;
    }
    if (PyBool_Check(v)) {
        *out = v == Py_True;
        return 0;
    }
    *out = PyLong_AsLongLong(v);
    if (*out == -1 && PyErr_Occurred()) {
        PyErr_Format(PyExc_TypeError, "options[%s]: expected an int or a bool", key);
        return -1;
    }
    return 0;
}

static int Ecat_init(EcatSlavesObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"spec", "eeprom", "options", NULL};
    static const char *const known[] = {
        "complete_access",   "watchdog_off", "lockstep",    "watchdog_ms",
        "eeprom_read_bytes", "priority",     "sample_ring", NULL};
    PyObject *spec, *eeprom, *opts = NULL, *key;
    Py_ssize_t pos = 0, i, n;
    bl_params p;
    double *tbuf, *fbuf;
    long long ca, wdoff, ls, wdms, rb, prio, ring;
    const uint8_t *img[BL_EMU_MAX_SLAVES];
    size_t len[BL_EMU_MAX_SLAVES];
    const char *why = "";

    if (!PyArg_ParseTupleAndKeywords(args, kw, "O!O|O!", kwlist, &PyDict_Type, &spec, &eeprom,
                                     &PyDict_Type, &opts))
        return -1;
    if (self->emu) {
        PyErr_SetString(PyExc_RuntimeError, "EcatSlaves is initialised once");
        return -1;
    }
    if (opts) {
        PyObject *v;
        while (PyDict_Next(opts, &pos, &key, &v)) {
            const char *k = PyUnicode_Check(key) ? PyUnicode_AsUTF8(key) : NULL;
            int j, ok = 0;
            for (j = 0; k && known[j]; j++)
                ok |= !strcmp(k, known[j]);
            if (!ok) {
                PyErr_Format(PyExc_ValueError, "options: unknown key %R", key);
                return -1;
            }
        }
    }
    if (opt_int(opts, "complete_access", 1, &ca) || opt_int(opts, "watchdog_off", 0, &wdoff) ||
        opt_int(opts, "lockstep", 1, &ls) || opt_int(opts, "watchdog_ms", 50, &wdms) ||
        opt_int(opts, "eeprom_read_bytes", 8, &rb) || opt_int(opts, "priority", 0, &prio) ||
        opt_int(opts, "sample_ring", 0, &ring))
        return -1;
    if ((rb != 4 && rb != 8) || wdms < 0 || wdms > 0xFFFF || prio < 0 || prio > 99 || ring < 0 ||
        ring > (1 << 20) || (ring & (ring - 1)) || ring == 1) {
        PyErr_SetString(PyExc_ValueError, "options: eeprom_read_bytes is 4 or 8, watchdog_ms "
                                          "0..65535, priority 0..99, sample_ring 0 or a power "
                                          "of two 2..2**20");
        return -1;
    }
    if (bl_spec_parse(spec, &p, &tbuf, &fbuf))
        return -1;
    if (!PySequence_Check(eeprom) || (n = PySequence_Size(eeprom)) != 2 * p.n_joints) {
        PyMem_Free(tbuf);
        PyMem_Free(fbuf);
        PyErr_Format(PyExc_ValueError, "eeprom: one image per slave, 2 x joints = %d",
                     2 * p.n_joints);
        return -1;
    }
    {
        PyObject *items = PySequence_Fast(eeprom, "eeprom: a sequence of bytes");
        if (!items) {
            PyMem_Free(tbuf);
            PyMem_Free(fbuf);
            return -1;
        }
        for (i = 0; i < n; i++) {
            PyObject *b = PySequence_Fast_GET_ITEM(items, i);
            if (!PyBytes_Check(b)) {
                Py_DECREF(items);
                PyMem_Free(tbuf);
                PyMem_Free(fbuf);
                PyErr_Format(PyExc_TypeError, "eeprom[%zd]: expected bytes", i);
                return -1;
            }
            img[i] = (const uint8_t *)PyBytes_AS_STRING(b);
            len[i] = (size_t)PyBytes_GET_SIZE(b);
        }
        self->emu = bl_ecat_emu_create(&p, tbuf, fbuf, img, len, (int)ls, (int)wdoff, (int)ca,
                                       (int)wdms, rb == 8, &why);
        Py_DECREF(items);
    }
    PyMem_Free(tbuf);
    PyMem_Free(fbuf);
    if (!self->emu) {
        PyErr_Format(PyExc_ValueError, "EcatSlaves: %s", why);
        return -1;
    }
    self->emu->priority = (int)prio;
    if (ring) {
        bl_ring *r = (bl_ring *)aligned_alloc(64, (sizeof(bl_ring) + 63) / 64 * 64);
        if (!r || bl_ring_init(r, BL_STRIDE(self->emu->n_joints), (uint64_t)ring)) {
            free(r);
            return PyErr_NoMemory(), -1;
        }
        /* every page touched here, not on the frame thread's first laps (the emulator does
         * not mlockall; calloc's pages are mapped on first write).  Any byte pattern does:
         * samples() copies only records the thread wrote. */
        memset(r->buf, 0xff, r->capacity * r->stride * sizeof(double));
        self->emu->samples = r;
    }
    return 0;
}

/* samples(out): move up to len(out)/stride plant samples (options sample_ring) into the
 * float64 buffer out; returns the count (0 without a sample ring).  Never waits. */
static PyObject *Ecat_samples(EcatSlavesObject *self, PyObject *args)
{
    Py_buffer buf;
    uint64_t n = 0, max;
    bl_ring *r;
    if (bl_py_ecat_ready(self) || !PyArg_ParseTuple(args, "w*", &buf))
        return NULL;
    r = self->emu->samples;
    if (r) {
        max = (uint64_t)buf.len / (r->stride * sizeof(double));
        n = bl_ring_pop(r, (double *)buf.buf, max);
    }
    PyBuffer_Release(&buf);
    return PyLong_FromUnsignedLongLong(n);
}

static void Ecat_dealloc(EcatSlavesObject *self)
{
    if (self->emu) {
        Py_BEGIN_ALLOW_THREADS
        bl_ecat_emu_destroy(self->emu);
        Py_END_ALLOW_THREADS
        self->emu = NULL;
    }
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* A control command: queued for the thread, or applied now under the process lock. */
int bl_py_ecat_control(EcatSlavesObject *self, const bl_emu_cmd *c)
{
    bl_ecat_emu *E = self->emu;
    if (E->thread_started) {
        uint64_t one = 1;
        if (bl_ecat_emu_post(E, c)) {
            PyErr_SetString(PyExc_RuntimeError, "EcatSlaves: command queue full (the thread "
                                                "is not taking commands)");
            return -1;
        }
        (void)!write(E->wake_fd, &one, sizeof one);
        return 0;
    }
    if (bl_ecat_emu_post(E, c)) {
        PyErr_SetString(PyExc_RuntimeError, "EcatSlaves: command queue full");
        return -1;
    }
    Py_BEGIN_ALLOW_THREADS
    bl_ecat_emu_lock(E);
    bl_ecat_emu_idle(E, bl_ecat_now_ns());
    bl_ecat_emu_unlock(E);
    Py_END_ALLOW_THREADS
    return 0;
}

int bl_py_ecat_slave(EcatSlavesObject *self, int slave)
{
    if (bl_py_ecat_ready(self))
        return -1;
    if (slave < 0 || slave >= self->emu->n_slaves) {
        PyErr_Format(PyExc_IndexError, "slave %d: the segment has slaves 0..%d", slave,
                     self->emu->n_slaves - 1);
        return -1;
    }
    return 0;
}

static PyObject *Ecat_process(EcatSlavesObject *self, PyObject *args)
{
    Py_buffer in;
    uint8_t buf[BL_EMU_FRAME_MAX];
    int out;
    int64_t delay;
    bl_ecat_emu *E;
    if (bl_py_ecat_ready(self))
        return NULL;
    E = self->emu;
    if (!PyArg_ParseTuple(args, "y*", &in))
        return NULL;
    if (E->thread_started) {
        PyBuffer_Release(&in);
        PyErr_SetString(PyExc_RuntimeError, "process: the thread owns the segment (stop() it)");
        return NULL;
    }
    if (in.len > BL_EMU_FRAME_MAX) {
        PyBuffer_Release(&in);
        BL_EMU_BUMP(E->frames);
        BL_EMU_BUMP(E->malformed);
        Py_RETURN_NONE;
    }
    memcpy(buf, in.buf, (size_t)in.len);
    Py_BEGIN_ALLOW_THREADS
    int64_t now = bl_ecat_now_ns();
    bl_ecat_emu_lock(E);
    out = bl_ecat_emu_frame(E, buf, (size_t)in.len, now, &delay);
    bl_ecat_emu_unlock(E);
    if (out > 0 && delay > 0)
        bl_ecat_sleep_until(now + delay);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&in);
    if (out <= 0)
        Py_RETURN_NONE;
    return PyBytes_FromStringAndSize((const char *)buf, out);
}

static PyObject *Ecat_open(EcatSlavesObject *self, PyObject *args)
{
    const char *ifname, *why = "";
    int rc;
    if (bl_py_ecat_ready(self) || !PyArg_ParseTuple(args, "s", &ifname))
        return NULL;
    rc = bl_ecat_emu_open(self->emu, ifname, &why);
    if (rc) {
        errno = -rc;
        PyErr_Format(PyExc_OSError, "EcatSlaves.open(%s): %s: %s", ifname, why, strerror(-rc));
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyObject *Ecat_start(EcatSlavesObject *self, PyObject *unused)
{
    int rc;
    (void)unused;
    if (bl_py_ecat_ready(self))
        return NULL;
    if (self->emu->fd < 0) {
        PyErr_SetString(PyExc_RuntimeError, "start: open(ifname) first");
        return NULL;
    }
    rc = bl_ecat_emu_start(self->emu);
    if (rc) {
        PyErr_Format(PyExc_OSError, "start: %s", strerror(rc));
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyObject *Ecat_stop(EcatSlavesObject *self, PyObject *unused)
{
    (void)unused;
    if (bl_py_ecat_ready(self))
        return NULL;
    Py_BEGIN_ALLOW_THREADS
    bl_ecat_emu_stop(self->emu);
    Py_END_ALLOW_THREADS
    Py_RETURN_NONE;
}

static PyObject *Ecat_close(EcatSlavesObject *self, PyObject *unused)
{
    (void)unused;
    if (bl_py_ecat_ready(self))
        return NULL;
    Py_BEGIN_ALLOW_THREADS
    bl_ecat_emu_close(self->emu);
    Py_END_ALLOW_THREADS
    Py_RETURN_NONE;
}

static PyObject *Ecat_get_n_slaves(EcatSlavesObject *self, void *closure)
{
    (void)closure;
    if (bl_py_ecat_ready(self))
        return NULL;
    return PyLong_FromLong(self->emu->n_slaves);
}

static PyMethodDef Ecat_methods[] = {
    {"process", (PyCFunction)Ecat_process, METH_VARARGS,
     "process(frame) -> bytes | None: one frame through every ESC (GIL released)"},
    {"open", (PyCFunction)Ecat_open, METH_VARARGS, "open(ifname): the AF_PACKET socket"},
    {"start", (PyCFunction)Ecat_start, METH_NOARGS, "start(): the frame thread"},
    {"stop", (PyCFunction)Ecat_stop, METH_NOARGS, "stop(): join the frame thread"},
    {"close", (PyCFunction)Ecat_close, METH_NOARGS, "close(): stop, and close the socket"},
    {"mailbox_take", (PyCFunction)bl_py_ecat_mailbox_take, METH_VARARGS,
     "mailbox_take(slave) -> bytes | None: what the master wrote into SM0, once"},
    {"mailbox_put", (PyCFunction)bl_py_ecat_mailbox_put, METH_VARARGS,
     "mailbox_put(slave, data) -> bool: fill SM1; False while the last one is unread"},
    {"mailbox_fd", (PyCFunction)bl_py_ecat_mailbox_fd, METH_NOARGS,
     "mailbox_fd() -> int: an eventfd readable when a mailbox message or EMCY waits"},
    {"emcy_take", (PyCFunction)bl_py_ecat_emcy_take, METH_VARARGS,
     "emcy_take(slave) -> (code, error_register) | None: the drive's next emergency"},
    {"al_status", (PyCFunction)bl_py_ecat_al_status, METH_VARARGS,
     "al_status(slave) -> (0x0130, 0x0134)"},
    {"inits", (PyCFunction)bl_py_ecat_inits, METH_VARARGS,
     "inits(slave) -> int: times the slave entered INIT (each a new mailbox session)"},
    {"set_al_error", (PyCFunction)bl_py_ecat_set_al_error, METH_VARARGS,
     "set_al_error(slave, code): error-flagged state with that code"},
    {"drive", (PyCFunction)bl_py_ecat_drive, METH_VARARGS, "drive(slave) -> dict: the drive model"},
    {"drive_set", (PyCFunction)bl_py_ecat_drive_set, METH_VARARGS,
     "drive_set(slave, key, value): controlword, error_code, overcurrent, watchdog_ms"},
    {"inject", (PyCFunction)(void (*)(void))bl_py_ecat_inject, METH_VARARGS | METH_KEYWORDS,
     "inject(name, n=1, **kw): drop, delay_us (us=), corrupt_wkc, silent, link_down, clear"},
    {"reset_plant", (PyCFunction)bl_py_ecat_reset_plant, METH_NOARGS,
     "reset_plant(): a fresh plant and drives at power-on"},
    {"reg_write", (PyCFunction)bl_py_ecat_reg_write, METH_VARARGS,
     "reg_write(slave, addr, data): as the master's write (<= 8 bytes)"},
    {"reg_read", (PyCFunction)bl_py_ecat_reg_read, METH_VARARGS,
     "reg_read(slave, addr, n) -> bytes: the ESC's memory (thread stopped)"},
    {"samples", (PyCFunction)Ecat_samples, METH_VARARGS,
     "samples(out) -> plant samples copied (options sample_ring; RT-safe, never waits)"},
    {"stats", (PyCFunction)bl_py_ecat_stats, METH_NOARGS,
     "stats() -> dict: the segment's counters"},
    {NULL, NULL, 0, NULL}};

static PyGetSetDef Ecat_getset[] = {
    {"n_slaves", (getter)Ecat_get_n_slaves, NULL, "slaves in the segment", NULL},
    {NULL, NULL, NULL, NULL, NULL}};

PyTypeObject EcatSlavesType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.EcatSlaves",
    .tp_basicsize = sizeof(EcatSlavesObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "An emulated EtherCAT segment: EcatSlaves(spec, eeprom, options={}), one slave per "
              "drive, the master side's joints first.",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Ecat_init,
    .tp_dealloc = (destructor)Ecat_dealloc,
    .tp_methods = Ecat_methods,
    .tp_getset = Ecat_getset,
};

PyObject *bl_py_cia402_next(PyObject *m, PyObject *args)
{
    int state, cw;
    (void)m;
    if (!PyArg_ParseTuple(args, "ii", &state, &cw))
        return NULL;
    if (state < 0 || state >= BL_402_COUNT || cw < 0 || cw > 0xFFFF) {
        PyErr_SetString(PyExc_ValueError, "cia402_next: state 0..7, controlword a u16");
        return NULL;
    }
    return PyLong_FromLong(bl_cia402_next(state, (uint16_t)cw));
}

PyObject *bl_py_cia402_statusword(PyObject *m, PyObject *args)
{
    int state;
    (void)m;
    if (!PyArg_ParseTuple(args, "i", &state))
        return NULL;
    if (state < 0 || state >= BL_402_COUNT) {
        PyErr_SetString(PyExc_ValueError, "cia402_statusword: state 0..7");
        return NULL;
    }
    return PyLong_FromLong(bl_cia402_statusword(state));
}

PyObject *bl_py_cia402_states(void)
{
    PyObject *t = PyTuple_New(BL_402_COUNT);
    int i;
    if (!t)
        return NULL;
    for (i = 0; i < BL_402_COUNT; i++) {
        PyObject *s = PyUnicode_FromString(bl_cia402_name(i));
        if (!s) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, s);
    }
    return t;
}
