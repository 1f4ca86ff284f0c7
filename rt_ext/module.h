/* module.h - private to the CPython binding (module*.c): the Python types over the core.
 *
 * Only these files include Python.h.  Nothing in them runs in the real-time path: they turn a
 * spec dict into plain structs once, and the run methods release the GIL around the C loop.
 * Not RT-safe, all of it.
 */
#ifndef BILATERAL_MODULE_H
#define BILATERAL_MODULE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "bilateral_rt.h"
#include "can_driver.h"
#include "ecat_driver.h"
#include "ecat_pdo.h"
#include "rt.h"

/* _rt.Loop: the loop, lock-step or handed to a RealTime runner. */
typedef struct {
    PyObject_HEAD
    bl_loop loop;
    int ready;
    int rt_busy;         /* a RealTime runner owns the loop: lock-step runs are refused */
    bl_can_driver can;   /* the `can` driver's state, once attached */
    bl_ecat_driver ecat; /* the `ethercat` driver's state (ecat.is_open once attached) */
    PyObject *bus;       /* the python-can bus whose fd the driver uses (kept alive) */
} LoopObject;

/* _rt.RealTime: the hard-period runner of a Loop. */

typedef struct {
    PyObject_HEAD
    bl_rt rt;
    LoopObject *loop;
    int ready;
    bl_command cmd; /* the supervisor's copy of what it last wrote */
} RealTimeObject;

/* _rt.Plant: the plant alone, for the drive emulators (module_plant.c).  Its fields are
 * touched only with the GIL held; the plant itself also by a CanEmu's thread while that
 * CanEmu holds it (holders > 0, see module_plant.c). */
typedef struct {
    PyObject_HEAD
    bl_plant_only plant;
    int ready;
    int holders; /* CanEmus whose thread may integrate the plant (the GIL held) */
} PlantObject;

/* A CanEmu's hold on a Plant its thread integrates: delta +1 holds, -1 releases; while held,
 * Plant.__init__ refuses (it would free the plant under the thread).  0, or -1 with TypeError
 * when plant is not a Plant.  Not RT-safe (the GIL held). */
int bl_plant_hold(PyObject *plant, int delta);

/* _rt.EcatSlaves: an emulated EtherCAT segment (module_ecat.c over ecat_emu.h). */
struct bl_ecat_emu_s;
typedef struct {
    PyObject_HEAD
    struct bl_ecat_emu_s *emu; /* NULL until initialised */
} EcatSlavesObject;

extern PyTypeObject LoopType, RealTimeType, PlantType;
extern PyTypeObject EcatSlavesType;
/* _rt.TraceEncoder: sample records to MCAP message records (module_trace.c) */
extern PyTypeObject TraceEncoderType;
/* _rt.VcanHub: the virtual CAN hub's forwarding core (vcan_hub_py.c) */
extern PyTypeObject VcanHubType;
/* _rt.CanEmu: the CAN drive emulator's per-frame path (can_emu_py.c) */
extern PyTypeObject CanEmuType;
/* _rt.cia402_next, cia402_statusword and CIA402_STATES (module_ecat.c) */
PyObject *bl_py_cia402_next(PyObject *m, PyObject *args);
PyObject *bl_py_cia402_statusword(PyObject *m, PyObject *args);
PyObject *bl_py_cia402_states(void);

/* The loop spec (bilateral.model.loop_spec) into params and the force table; on success the
 * caller owns *t and *f (PyMem_Free).  0, or -1 with a Python exception that names the key. */
int bl_spec_parse(PyObject *spec, bl_params *p, double **t, double **f);

/* An integer from a dict; the error names the key (module_spec.c). */
int bl_py_get_int(PyObject *d, const char *key, long long *out);
/* 0 when the Loop is initialised, else -1 with RuntimeError (module_loop.c). */
int bl_py_loop_ready(LoopObject *self);
/* module_link.c: Loop's link methods (not real-time: set-up and counters) */
PyObject *Loop_attach_link(LoopObject *self, PyObject *args);
PyObject *Loop_link_handshake(LoopObject *self, PyObject *args);
PyObject *Loop_link_stats(LoopObject *self, PyObject *unused);

#endif
