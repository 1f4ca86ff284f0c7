/* module.c - the CPython module bilateral._rt: its functions and constants; the types are in
 * module_loop.c, module_realtime.c and module_plant.c, the spec parser in module_spec.c.
 * Not RT-safe.
 */
#define _GNU_SOURCE
#include <pthread.h>
#include <sched.h>

#include "module.h"
#include "trace_encode.h"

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
    {"cia402_next", bl_py_cia402_next, METH_VARARGS, "cia402_next(state, controlword) -> state"},
    {"cia402_statusword", bl_py_cia402_statusword, METH_VARARGS,
     "cia402_statusword(state) -> statusword"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef rt_module = {PyModuleDef_HEAD_INIT, "_rt",
                                       "bilateral's real-time core (C).", -1, mod_methods};

/* The ziggurat's table as a tuple of floats, for the twin (Not RT-safe; module init). */
static PyObject *zig_table(const double *t)
{
    PyObject *out = PyTuple_New(BL_ZIG_LAYERS + 1);
    int i;
    for (i = 0; out && i <= BL_ZIG_LAYERS; i++) {
        PyObject *v = PyFloat_FromDouble(t[i]);
        if (!v) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, i, v);
    }
    return out;
}

PyMODINIT_FUNC PyInit__rt(void)
{
    /* Field names in the order of the enums in bilateral_rt.h; record.py must agree. */
    static const char *const header[BL_F_COUNT] = {
        "k",     "t",     "wake_latency_ns", "compute_ns",     "overruns",
        "fault", "state", "delay_forward",   "delay_backward", "lost"};
    static const char *const joint[BL_J_COUNT] = {
        "q",       "v",     "q_meas", "v_est",  "enc_reg", "tau",    "command",
        "applied", "f_ext", "f_meas", "f_star", "energy",  "damping"};
    PyObject *m;
    if (PyType_Ready(&LoopType) < 0 || PyType_Ready(&RealTimeType) < 0 ||
        PyType_Ready(&PlantType) < 0 || PyType_Ready(&EcatSlavesType) < 0 ||
        PyType_Ready(&TraceEncoderType) < 0 || PyType_Ready(&VcanHubType) < 0 ||
        PyType_Ready(&CanEmuType) < 0)
        return NULL;
    m = PyModule_Create(&rt_module);
    if (!m)
        return NULL;
    Py_INCREF(&LoopType);
    Py_INCREF(&RealTimeType);
    Py_INCREF(&PlantType);
    Py_INCREF(&EcatSlavesType);
    Py_INCREF(&TraceEncoderType);
    Py_INCREF(&VcanHubType);
    Py_INCREF(&CanEmuType);
    if (PyModule_AddObject(m, "Loop", (PyObject *)&LoopType) < 0 ||
        PyModule_AddObject(m, "RealTime", (PyObject *)&RealTimeType) < 0 ||
        PyModule_AddObject(m, "Plant", (PyObject *)&PlantType) < 0 ||
        PyModule_AddObject(m, "EcatSlaves", (PyObject *)&EcatSlavesType) < 0 ||
        PyModule_AddObject(m, "TraceEncoder", (PyObject *)&TraceEncoderType) < 0 ||
        PyModule_AddObject(m, "VcanHub", (PyObject *)&VcanHubType) < 0 ||
        PyModule_AddObject(m, "CanEmu", (PyObject *)&CanEmuType) < 0 ||
        PyModule_AddObject(m, "CIA402_STATES", bl_py_cia402_states()) < 0 ||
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
        PyModule_AddIntConstant(m, "FAULT_CHANNEL", BL_FAULT_CHANNEL) < 0 ||
        PyModule_AddIntConstant(m, "STATE_CONFIGURED", BL_STATE_CONFIGURED) < 0 ||
        PyModule_AddIntConstant(m, "STATE_ARMED", BL_STATE_ARMED) < 0 ||
        PyModule_AddIntConstant(m, "STATE_RUNNING", BL_STATE_RUNNING) < 0 ||
        PyModule_AddIntConstant(m, "STATE_STOPPING", BL_STATE_STOPPING) < 0 ||
        PyModule_AddIntConstant(m, "STATE_STOPPED", BL_STATE_STOPPED) < 0 ||
        PyModule_AddIntConstant(m, "STATE_FAULT", BL_STATE_FAULT) < 0 ||
        PyModule_AddIntConstant(m, "STATE_ENGAGING", BL_STATE_ENGAGING) < 0 ||
        PyModule_AddObject(m, "HEADER_FIELDS", names_tuple(header, BL_F_COUNT)) < 0 ||
        PyModule_AddObject(m, "JOINT_FIELDS", names_tuple(joint, BL_J_COUNT)) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_ETHERTYPE", BL_ECAT_ETHERTYPE) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_CYCLIC_INDEX", BL_ECAT_CYCLIC_INDEX) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_LOGICAL_BASE", BL_ECAT_LOGICAL_BASE) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_RX_CONTROLWORD", BL_ECAT_RX_CONTROLWORD) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_RX_COMMAND", BL_ECAT_RX_COMMAND) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_RX_BYTES", BL_ECAT_RX_BYTES) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_TX_STATUSWORD", BL_ECAT_TX_STATUSWORD) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_TX_POSITION", BL_ECAT_TX_POSITION) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_TX_FORCE", BL_ECAT_TX_FORCE) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_TX_ERROR", BL_ECAT_TX_ERROR) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_TX_BYTES", BL_ECAT_TX_BYTES) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_CONTROLWORD", BL_ECAT_OD_CONTROLWORD) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_STATUSWORD", BL_ECAT_OD_STATUSWORD) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_POSITION", BL_ECAT_OD_POSITION) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_ERROR_CODE", BL_ECAT_OD_ERROR_CODE) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_COMMAND", BL_ECAT_OD_COMMAND) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_FORCE", BL_ECAT_OD_FORCE) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_RXPDO_MAP", BL_ECAT_OD_RXPDO_MAP) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_TXPDO_MAP", BL_ECAT_OD_TXPDO_MAP) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_RXPDO_ASSIGN", BL_ECAT_OD_RXPDO_ASSIGN) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_OD_TXPDO_ASSIGN", BL_ECAT_OD_TXPDO_ASSIGN) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_SM2_START", BL_ECAT_SM2_START) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_SM3_START", BL_ECAT_SM3_START) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_MBX_OUT_START", BL_ECAT_MBX_OUT_START) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_MBX_IN_START", BL_ECAT_MBX_IN_START) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_MBX_SIZE", BL_ECAT_MBX_SIZE) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_REG_SM1", BL_ECAT_REG_SM1) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_MBX_PEEK", BL_ECAT_MBX_PEEK) < 0 ||
        PyModule_AddIntConstant(m, "MAX_JOINTS", BL_MAX_JOINTS) < 0 ||
        PyModule_AddIntConstant(m, "MAX_DELAY", BL_MAX_DELAY) < 0 ||
        PyModule_AddIntConstant(m, "MIN_REGISTER_BITS", BL_MIN_REGISTER_BITS) < 0 ||
        PyModule_AddIntConstant(m, "MAX_REGISTER_BITS", BL_MAX_REGISTER_BITS) < 0 ||
        PyModule_AddIntConstant(m, "MAX_COUNT_PERIODS", BL_MAX_COUNT_PERIODS) < 0 ||
        PyModule_AddIntConstant(m, "SYNC_COUNTER_MAX", BL_SYNC_COUNTER_MAX) < 0 ||
        PyModule_AddObject(m, "WIRE_COMMAND_STEPS_PER_V",
                           PyFloat_FromDouble(BL_WIRE_COMMAND_STEPS_PER_V)) < 0 ||
        PyModule_AddObject(m, "WIRE_COMMAND_MAX_STEPS",
                           PyFloat_FromDouble(BL_WIRE_COMMAND_MAX_STEPS)) < 0 ||
        PyModule_AddObject(m, "WIRE_FORCE_STEPS_PER_N",
                           PyFloat_FromDouble(BL_WIRE_FORCE_STEPS_PER_N)) < 0 ||
        PyModule_AddObject(m, "WIRE_FORCE_MAX_STEPS", PyFloat_FromDouble(BL_WIRE_FORCE_MAX_STEPS)) <
            0 ||
        PyModule_AddObject(m, "TINY", PyFloat_FromDouble(BL_TINY)) < 0 ||
        PyModule_AddObject(m, "ZIG_X", zig_table(bl_zig_x)) < 0 ||
        PyModule_AddObject(m, "ZIG_F", zig_table(bl_zig_f)) < 0 ||
        PyModule_AddObject(m, "ZIG_R", PyFloat_FromDouble(BL_ZIG_R)) < 0 ||
        PyModule_AddIntConstant(m, "ZIG_MAX_TRIES", BL_ZIG_MAX_TRIES) < 0 ||
        PyModule_AddIntConstant(m, "TRACE_F64", BL_TRACE_F64) < 0 ||
        PyModule_AddIntConstant(m, "TRACE_U64", BL_TRACE_U64) < 0 ||
        PyModule_AddIntConstant(m, "TRACE_I64", BL_TRACE_I64) < 0 ||
        PyModule_AddIntConstant(m, "TRACE_U32", BL_TRACE_U32) < 0 ||
        PyModule_AddIntConstant(m, "TRACE_U8", BL_TRACE_U8) < 0 ||
        PyModule_AddIntConstant(m, "ARCH_POSITION_POSITION", BL_ARCH_POSITION_POSITION) < 0 ||
        PyModule_AddIntConstant(m, "ARCH_FORCE_POSITION", BL_ARCH_FORCE_POSITION) < 0 ||
        PyModule_AddIntConstant(m, "ARCH_FOUR_CHANNEL", BL_ARCH_FOUR_CHANNEL) < 0 ||
        PyModule_AddIntConstant(m, "ARCH_IDENTIFY", BL_ARCH_IDENTIFY) < 0 ||
        PyModule_AddIntConstant(m, "PASSIVITY_NONE", BL_PASSIVITY_NONE) < 0 ||
        PyModule_AddIntConstant(m, "PASSIVITY_OBSERVER", BL_PASSIVITY_OBSERVER) < 0 ||
        PyModule_AddIntConstant(m, "PASSIVITY_TDPA", BL_PASSIVITY_TDPA) < 0 ||
        PyModule_AddIntConstant(m, "CHAN_DELAY_CONSTANT", BL_CHAN_DELAY_CONSTANT) < 0 ||
        PyModule_AddIntConstant(m, "CHAN_DELAY_UNIFORM", BL_CHAN_DELAY_UNIFORM) < 0 ||
        PyModule_AddIntConstant(m, "CHAN_DELAY_TRACE", BL_CHAN_DELAY_TRACE) < 0 ||
        PyModule_AddIntConstant(m, "CHAN_LOSS_NONE", BL_CHAN_LOSS_NONE) < 0 ||
        PyModule_AddIntConstant(m, "CHAN_LOSS_BERNOULLI", BL_CHAN_LOSS_BERNOULLI) < 0 ||
        PyModule_AddIntConstant(m, "CHAN_LOSS_GILBERT", BL_CHAN_LOSS_GILBERT) < 0 ||
        PyModule_AddIntConstant(m, "MAX_CHANNEL_TRACE", BL_MAX_CHANNEL_TRACE) < 0 ||
        PyModule_AddIntConstant(m, "STREAM_CHANNEL", BL_STREAM_CHANNEL) < 0 ||
        PyModule_AddIntConstant(m, "STREAM_JITTER", BL_STREAM_JITTER) < 0 ||
        PyModule_AddIntConstant(m, "VEL_EXACT", BL_VEL_EXACT) < 0 ||
        PyModule_AddIntConstant(m, "VEL_DIFFERENCE", BL_VEL_DIFFERENCE) < 0 ||
        PyModule_AddIntConstant(m, "VEL_FILTERED", BL_VEL_FILTERED) < 0 ||
        PyModule_AddIntConstant(m, "ACT_IMMEDIATE", BL_ACT_IMMEDIATE) < 0 ||
        PyModule_AddIntConstant(m, "ACT_NEXT_SAMPLE", BL_ACT_NEXT_SAMPLE) < 0 ||
        PyModule_AddIntConstant(m, "MODE_FREE", BL_MODE_FREE) < 0 ||
        PyModule_AddIntConstant(m, "MODE_CONTACT", BL_MODE_CONTACT) < 0 ||
        PyModule_AddIntConstant(m, "CAN_ENCODER_BITS", BL_CAN_ENCODER_BITS) < 0 ||
        PyModule_AddIntConstant(m, "CAN_TPDO_MISSING", BL_CAN_TPDO_MISSING) < 0 ||
        PyModule_AddIntConstant(m, "CAN_EMCY", BL_CAN_EMCY) < 0 ||
        PyModule_AddIntConstant(m, "CAN_DRIVE_FAULT", BL_CAN_DRIVE_FAULT) < 0 ||
        PyModule_AddIntConstant(m, "CAN_NOT_ENABLED", BL_CAN_NOT_ENABLED) < 0 ||
        PyModule_AddIntConstant(m, "CAN_BUS_OFF", BL_CAN_BUS_OFF) < 0 ||
        PyModule_AddIntConstant(m, "CAN_ERROR_PASSIVE", BL_CAN_ERROR_PASSIVE) < 0 ||
        PyModule_AddIntConstant(m, "CAN_TX_ERROR", BL_CAN_TX_ERROR) < 0 ||
        PyModule_AddIntConstant(m, "CAN_BUS_GONE", BL_CAN_BUS_GONE) < 0 ||
        PyModule_AddIntConstant(m, "CAN_TPDO_STALE", BL_CAN_TPDO_STALE) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_WKC_SHORT", BL_ECAT_WKC_SHORT) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_FRAME_LOST", BL_ECAT_FRAME_LOST) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_LINK_DOWN", BL_ECAT_LINK_DOWN) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_NOT_OP", BL_ECAT_NOT_OP) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_EMCY", BL_ECAT_EMCY) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_DRIVE_FAULT", BL_ECAT_DRIVE_FAULT) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_NOT_ENABLED", BL_ECAT_NOT_ENABLED) < 0 ||
        PyModule_AddIntConstant(m, "ECAT_SEND_ERROR", BL_ECAT_SEND_ERROR) < 0 ||
        PyModule_AddIntConstant(m, "MAX_SUBSTEPS", BL_MAX_SUBSTEPS) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
