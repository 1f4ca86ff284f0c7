/* module_plant.c - _rt.Plant: the plant alone (bl_plant_only), for the drive emulators.
 *
 * Plant(spec) takes the loop spec bilateral.model.loop_spec() builds, and reads of it only
 * what the plant needs (the controller's keys are parsed and ignored).  Every method runs
 * with the GIL held, so one Python thread at a time touches the plant through it; the one other
 * thread that may is a _rt.CanEmu's C thread (can_emu.h), which integrates the plant while the
 * emulator's C path is engaged, without the GIL.  Such a CanEmu holds the Plant
 * (bl_plant_hold): Plant.__init__, the one method that frees the plant, refuses meanwhile;
 * the others the CAN emulator calls only while it is not engaged.  Not RT-safe, all of it (the
 * C it calls is, but Python is not).
 */
#include "module.h"

int bl_plant_hold(PyObject *plant, int delta)
{
    if (!PyObject_TypeCheck(plant, &PlantType)) {
        PyErr_SetString(PyExc_TypeError, "a CanEmu integrates a _rt.Plant");
        return -1;
    }
    ((PlantObject *)plant)->holders += delta;
    return 0;
}

static int Plant_init(PlantObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"spec", NULL};
    PyObject *spec;
    bl_params p;
    double *tbuf, *fbuf;
    int rc;

    if (!PyArg_ParseTupleAndKeywords(args, kw, "O!", kwlist, &PyDict_Type, &spec))
        return -1;
    if (self->holders > 0) {
        PyErr_SetString(PyExc_RuntimeError,
                        "Plant: a CanEmu integrates it (re-initialising would free it under its "
                        "thread): stop the CanEmu first");
        return -1;
    }
    if (bl_spec_parse(spec, &p, &tbuf, &fbuf))
        return -1;
    if (self->ready) {
        bl_plant_only_free(&self->plant);
        self->ready = 0;
    }
    rc = bl_plant_only_init(&self->plant, &p, tbuf, fbuf);
    PyMem_Free(tbuf);
    PyMem_Free(fbuf);
    if (rc) {
        PyErr_SetString(PyExc_ValueError,
                        "plant spec: bl_plant_only_init refused it (out of memory?)");
        return -1;
    }
    self->ready = 1;
    return 0;
}

static void Plant_dealloc(PlantObject *self)
{
    if (self->ready)
        bl_plant_only_free(&self->plant);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int plant_ready(PlantObject *self)
{
    if (!self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "Plant is not initialised");
        return -1;
    }
    return 0;
}

/* sense(t, out): the plant's drive-side readings at t.  out gets, per side then joint, 6
 * float64: encoder register, force sensor (V), q, v, f_ext, f*. */
static PyObject *Plant_sense(PlantObject *self, PyObject *args)
{
    double t;
    Py_buffer buf;
    int side, j, n;
    if (plant_ready(self))
        return NULL;
    if (!PyArg_ParseTuple(args, "dw*", &t, &buf))
        return NULL;
    n = self->plant.p.n_joints;
    if ((size_t)buf.len < (size_t)(2 * n * 6) * sizeof(double)) {
        PyBuffer_Release(&buf);
        PyErr_SetString(PyExc_ValueError, "sense: out needs 12 * n_joints doubles");
        return NULL;
    }
    bl_plant_only_sense(&self->plant, t);
    for (side = 0; side < 2; side++)
        for (j = 0; j < n; j++) {
            const bl_measurement *m = &self->plant.meas[side][j];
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
static PyObject *Plant_advance(PlantObject *self, PyObject *args)
{
    double t;
    Py_buffer buf;
    int n_sub = -1, n;
    if (plant_ready(self))
        return NULL;
    if (!PyArg_ParseTuple(args, "dy*|i", &t, &buf, &n_sub))
        return NULL;
    n = self->plant.p.n_joints;
    if ((size_t)buf.len < (size_t)(2 * n) * sizeof(double) || n_sub > 100000000) {
        PyBuffer_Release(&buf);
        PyErr_SetString(PyExc_ValueError,
                        "advance: applied needs 2 * n_joints doubles, n_sub at most 1e8");
        return NULL;
    }
    bl_plant_only_advance(&self->plant, t, (const double *)buf.buf, n_sub);
    PyBuffer_Release(&buf);
    Py_RETURN_NONE;
}

static PyObject *Plant_reset(PlantObject *self, PyObject *unused)
{
    (void)unused;
    if (plant_ready(self))
        return NULL;
    bl_plant_only_reset(&self->plant);
    Py_RETURN_NONE;
}

static PyMethodDef Plant_methods[] = {
    {"sense", (PyCFunction)Plant_sense, METH_VARARGS, "sense(t, out): drive-side readings at t"},
    {"advance", (PyCFunction)Plant_advance, METH_VARARGS,
     "advance(t, applied, n_sub=-1): integrate the plant from t"},
    {"reset", (PyCFunction)Plant_reset, METH_NOARGS, "Back to q0, v0 and t = 0."},
    {NULL, NULL, 0, NULL}};

PyTypeObject PlantType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bilateral._rt.Plant",
    .tp_basicsize = sizeof(PlantObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The plant alone, for the drive emulators: Plant(spec) with the dict built by "
              "bilateral.model.loop_spec().",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Plant_init,
    .tp_dealloc = (destructor)Plant_dealloc,
    .tp_methods = Plant_methods,
};
