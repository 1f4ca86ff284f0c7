/* module_spec.c - the loop spec dict into bl_params: one table of {key, offset, type, lo, hi}
 * instead of a chain of getters, so every key's type and range is stated once, next to the
 * others.  The ranges are what the C core can run (the config's schema is narrower where the
 * analysis needs it: config/schema.py states those).  Not RT-safe.
 */
#include <float.h>
#include <math.h>
#include <stddef.h>

#include "module.h"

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

int bl_py_get_int(PyObject *d, const char *key, long long *out)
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
        bl_py_get_int(d, "has_wall", &has_wall) || get_double(d, "wall_q", &pp->wall_q) ||
        get_double(d, "wall_k", &pp->wall_k) || get_double(d, "wall_b", &pp->wall_b) ||
        bl_py_get_int(d, "has_profile", &has_profile) || get_double(d, "q0", &pp->q0) ||
        get_double(d, "v0", &pp->v0) || get_zoh(d, "step", pp->step) ||
        get_zoh(d, "sub", pp->sub) || bl_py_get_int(d, "has_release", &has_release) ||
        get_double(d, "release_t", &pp->release_t) || get_zoh(d, "step_rel", pp->step_rel) ||
        get_zoh(d, "sub_rel", pp->sub_rel))
        return -1;
    pp->has_wall = (int)has_wall;
    pp->has_profile = (int)has_profile;
    pp->has_release = (int)has_release;
    return 0;
}

typedef enum { SPEC_DOUBLE, SPEC_INT } spec_type;

typedef struct {
    const char *key;
    size_t offset; /* into bl_params */
    spec_type type;
    double lo, hi; /* inclusive; doubles must also be finite */
} spec_field;

#define SPEC_D(key, member, lo, hi)                                                                \
    {                                                                                              \
        key, offsetof(bl_params, member), SPEC_DOUBLE, lo, hi                                      \
    }
#define SPEC_I(key, member, lo, hi)                                                                \
    {                                                                                              \
        key, offsetof(bl_params, member), SPEC_INT, lo, hi                                         \
    }
#define ANY DBL_MAX

static const spec_field fields[] = {
    SPEC_I("n_joints", n_joints, 1, BL_MAX_JOINTS),
    SPEC_D("period", period, DBL_MIN, ANY),
    SPEC_I("substeps", substeps, 1, BL_MAX_SUBSTEPS),
    SPEC_I("flush_tiny", flush_tiny, 0, 1),
    SPEC_D("kp", ctl.kp, 0, ANY),
    SPEC_D("kv", ctl.kv, 0, ANY),
    SPEC_D("kd", ctl.kd, 0, ANY),
    SPEC_D("pe", ctl.pe, 0, ANY),
    SPEC_D("alpha", ctl.alpha, DBL_MIN, ANY),
    SPEC_I("d1", ctl.d1, 0, BL_MAX_DELAY),
    SPEC_I("d2", ctl.d2, 0, BL_MAX_DELAY),
    SPEC_I("velocity", ctl.velocity, BL_VEL_EXACT, BL_VEL_FILTERED),
    SPEC_D("filter_a", ctl.filter_a, -ANY, ANY),
    SPEC_I("actuation", ctl.actuation, BL_ACT_IMMEDIATE, BL_ACT_NEXT_SAMPLE),
    SPEC_D("u_max", ctl.u_max, -ANY, ANY),
    SPEC_I("architecture", ctl.architecture, BL_ARCH_POSITION_POSITION, BL_ARCH_IDENTIFY),
    SPEC_D("c2", ctl.c2, -ANY, ANY),
    SPEC_D("c3", ctl.c3, -ANY, ANY),
    SPEC_D("c5", ctl.c5, -ANY, ANY),
    SPEC_D("c6", ctl.c6, -ANY, ANY),
    SPEC_I("passivity", ctl.passivity, BL_PASSIVITY_NONE, BL_PASSIVITY_TDPA),
    SPEC_D("max_damping", ctl.max_damping, 0, ANY),
    SPEC_I("ident_side", ctl.ident_side, BL_MASTER, BL_SLAVE),
    SPEC_I("ident_joint", ctl.ident_joint, 0, BL_MAX_JOINTS - 1),
    SPEC_D("ident_kc", ctl.ident_kc, 0, ANY),
    SPEC_I("has_encoder", sensor.has_encoder, 0, 1),
    SPEC_D("rad_per_count", sensor.rad_per_count, -ANY, ANY),
    SPEC_I("register_bits", sensor.register_bits, BL_MIN_REGISTER_BITS, BL_MAX_REGISTER_BITS),
    SPEC_I("has_force", sensor.has_force, 0, 1),
    SPEC_D("sensitivity", sensor.sensitivity, -ANY, ANY),
    SPEC_D("arm", sensor.arm, -ANY, ANY),
    SPEC_D("noise_std", sensor.noise_std, 0, ANY),
    SPEC_D("limit_position", limits.position, -ANY, ANY),
    SPEC_D("limit_velocity", limits.velocity, -ANY, ANY),
    SPEC_D("limit_command", limits.command, -ANY, ANY),
    SPEC_D("limit_tracking", limits.tracking, -ANY, ANY),
    SPEC_I("tracking_periods", limits.tracking_periods, 1, BL_MAX_COUNT_PERIODS),
    SPEC_I("reset_periods", reset_periods, 1, BL_MAX_COUNT_PERIODS),
    SPEC_D("engage_periods", engage_periods, -ANY, ANY),
    SPEC_D("engage_step_max", engage_step_max, -ANY, ANY),
    SPEC_I("has_channel", has_channel, 0, 1),
    SPEC_I("jitter_sub", jitter_sub, 0, BL_MAX_SUBSTEPS),
#define SPEC_CHANNEL(dir, i)                                                                       \
    SPEC_I("chan_" dir "_delay_type", channel[i].delay_type, BL_CHAN_DELAY_CONSTANT,               \
           BL_CHAN_DELAY_TRACE),                                                                   \
        SPEC_I("chan_" dir "_d_min", channel[i].d_min, 0, BL_MAX_DELAY),                           \
        SPEC_I("chan_" dir "_d_max", channel[i].d_max, 0, BL_MAX_DELAY),                           \
        SPEC_I("chan_" dir "_loss_type", channel[i].loss_type, BL_CHAN_LOSS_NONE,                  \
               BL_CHAN_LOSS_GILBERT),                                                              \
        SPEC_D("chan_" dir "_loss_rate", channel[i].loss_rate, 0, 1),                              \
        SPEC_D("chan_" dir "_p_gb", channel[i].p_gb, 0, 1),                                        \
        SPEC_D("chan_" dir "_p_bg", channel[i].p_bg, 0, 1),                                        \
        SPEC_D("chan_" dir "_loss_good", channel[i].loss_good, 0, 1),                              \
        SPEC_D("chan_" dir "_loss_bad", channel[i].loss_bad, 0, 1),                                \
        SPEC_I("chan_" dir "_max_age", channel[i].max_age, 0, BL_MAX_DELAY)
    SPEC_CHANNEL("fwd", 0),
    SPEC_CHANNEL("bwd", 1),
};

/* The replayed delay tables, chan_fwd_trace and chan_bwd_trace: sequences of ints in
 * [0, BL_MAX_DELAY], at most BL_MAX_CHANNEL_TRACE each (empty unless the delay is 'trace').
 * Their lengths in n[2]; -1 with an exception set. */
static int trace_lengths(PyObject *spec, Py_ssize_t n[2])
{
    static const char *keys[2] = {"chan_fwd_trace", "chan_bwd_trace"};
    int i;
    for (i = 0; i < 2; i++) {
        PyObject *x = PyDict_GetItemString(spec, keys[i]);
        if (!x) {
            PyErr_Format(PyExc_KeyError, "loop spec: missing '%s'", keys[i]);
            return -1;
        }
        n[i] = PySequence_Size(x);
        if (n[i] < 0)
            return -1;
        if (n[i] > BL_MAX_CHANNEL_TRACE) {
            PyErr_Format(PyExc_ValueError, "loop spec: '%s' has %zd entries, over %d", keys[i],
                         n[i], BL_MAX_CHANNEL_TRACE);
            return -1;
        }
    }
    return 0;
}

static int read_trace(PyObject *spec, const char *key, int32_t *out, Py_ssize_t n)
{
    PyObject *x = PyDict_GetItemString(spec, key);
    Py_ssize_t i;
    for (i = 0; i < n; i++) {
        PyObject *e = PySequence_GetItem(x, i);
        long long v;
        if (!e)
            return -1;
        v = PyLong_AsLongLong(e);
        Py_DECREF(e);
        if (v == -1 && PyErr_Occurred())
            return -1;
        if (v < 0 || v > BL_MAX_DELAY) {
            PyErr_Format(PyExc_ValueError, "loop spec: '%s'[%zd] = %lld is out of range 0..%d", key,
                         i, v, BL_MAX_DELAY);
            return -1;
        }
        out[i] = (int32_t)v;
    }
    return 0;
}

static int read_field(PyObject *spec, const spec_field *f, bl_params *p)
{
    char *at = (char *)p + f->offset;
    if (f->type == SPEC_DOUBLE) {
        double x;
        if (get_double(spec, f->key, &x))
            return -1;
        if (!isfinite(x) || x < f->lo || x > f->hi) {
            PyErr_Format(PyExc_ValueError, "loop spec: '%s' = %R is out of range", f->key,
                         PyDict_GetItemString(spec, f->key));
            return -1;
        }
        *(double *)at = x;
    } else {
        long long x; /* range-checked before narrowing to int: 2**32 must not become 0 */
        if (bl_py_get_int(spec, f->key, &x))
            return -1;
        if ((double)x < f->lo || (double)x > f->hi) {
            PyErr_Format(PyExc_ValueError, "loop spec: '%s' = %lld is out of range %.0f..%.0f",
                         f->key, x, f->lo, f->hi);
            return -1;
        }
        *(int *)at = (int)x;
    }
    return 0;
}

int bl_spec_parse(PyObject *spec, bl_params *p, double **t, double **f)
{
    PyObject *plants, *pt, *pf;
    long long seed_lo, seed_hi;
    Py_ssize_t np_;
    size_t i;
    memset(p, 0, sizeof *p);
    *t = *f = NULL;
    for (i = 0; i < sizeof fields / sizeof fields[0]; i++)
        if (read_field(spec, &fields[i], p))
            return -1;
    if (bl_py_get_int(spec, "seed_lo", &seed_lo) || bl_py_get_int(spec, "seed_hi", &seed_hi))
        return -1;
    p->seed = ((uint64_t)seed_hi << 32) | (uint64_t)(uint32_t)seed_lo;
    if (p->ctl.ident_joint >= p->n_joints) {
        PyErr_Format(PyExc_ValueError, "loop spec: 'ident_joint' = %d is not a joint (n_joints %d)",
                     p->ctl.ident_joint, p->n_joints);
        return -1;
    }
    {
        double home[2];
        if (get_doubles(spec, "enc_home", home, 2))
            return -1;
        if (!(fabs(home[0]) < 4e18 && fabs(home[1]) < 4e18)) {
            PyErr_SetString(PyExc_ValueError, "loop spec: enc_home out of range");
            return -1;
        }
        p->sensor.home[0] = (int64_t)home[0];
        p->sensor.home[1] = (int64_t)home[1];
    }

    plants = PyDict_GetItemString(spec, "plant");
    if (!plants || !PyList_Check(plants) || PyList_GET_SIZE(plants) != 2) {
        PyErr_SetString(PyExc_ValueError, "loop spec: 'plant' must be a list [master, slave]");
        return -1;
    }
    if (parse_plant(PyList_GET_ITEM(plants, 0), &p->plant[0]) ||
        parse_plant(PyList_GET_ITEM(plants, 1), &p->plant[1]))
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
    {
        /* the delay tables ride at the end of the profile's time buffer, which the caller
         * frees once bl_loop_init has copied both */
        Py_ssize_t nt[2];
        int32_t *tail;
        if (trace_lengths(spec, nt))
            return -1;
        *t = PyMem_Calloc((size_t)np_ + 1 + ((size_t)(nt[0] + nt[1]) + 1) / 2, sizeof(double));
        *f = PyMem_Calloc((size_t)np_ + 1, sizeof(double));
        if (*t) {
            tail = (int32_t *)(*t + np_ + 1);
            p->channel[0].trace = tail;
            p->channel[0].trace_len = (int)nt[0];
            p->channel[1].trace = tail + nt[0];
            p->channel[1].trace_len = (int)nt[1];
            if (read_trace(spec, "chan_fwd_trace", tail, nt[0]) ||
                read_trace(spec, "chan_bwd_trace", tail + nt[0], nt[1])) {
                PyMem_Free(*t);
                PyMem_Free(*f);
                *t = *f = NULL;
                return -1;
            }
        }
    }
    if (!*t || !*f || get_doubles(spec, "profile_t", *t, np_) ||
        get_doubles(spec, "profile_f", *f, np_)) {
        PyMem_Free(*t);
        PyMem_Free(*f);
        *t = *f = NULL;
        if (!PyErr_Occurred())
            PyErr_NoMemory();
        return -1;
    }
    p->profile.n = (int)np_;
    return 0;
}
