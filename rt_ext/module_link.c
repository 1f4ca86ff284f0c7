/* module_link.c - the link's Python binding: Loop._attach_link, _link_handshake, _link_stats.
 *
 * Not RT-safe, all of it.  The methods are appended to _rt.Loop's method table by a
 * constructor that runs when the extension is loaded, before PyInit__rt readies the type:
 * that keeps module_loop.c (not the link's file) untouched.  They carry a leading underscore
 * so the stub contract (tests/test_contract.py) does not see them; moving them into
 * Loop_methods and _rt.pyi under public names is a two-line change there.
 */
#include <arpa/inet.h>
#include <errno.h>

#include "link.h"
#include "module.h"

/* _attach_link(fd, side, lockstep, lockstep_timeout, emulate, remote_host, remote_port,
 * first_wait):
 * from now on the loop runs `side` only, its peer at remote_host:remote_port (an IPv4
 * literal) over the UDP socket fd (bound by the caller; the link keeps its own dup).  The
 * loop's spec must have a channel model (its far direction is the link's model and
 * timeout).  Not while running. */
PyObject *Loop_attach_link(LoopObject *self, PyObject *args)
{
    int fd, side, lockstep, emulate, port;
    unsigned long long first_wait;
    double wait_s;
    const char *host;
    struct sockaddr_in remote;
    bl_link *lk;
    if (bl_py_loop_ready(self))
        return NULL;
    if (!PyArg_ParseTuple(args, "iipdpsiK", &fd, &side, &lockstep, &wait_s, &emulate, &host, &port,
                          &first_wait))
        return NULL;
    if (self->rt_busy) {
        PyErr_SetString(PyExc_RuntimeError, "the loop is running");
        return NULL;
    }
    if (!self->loop.p.has_channel) {
        PyErr_SetString(PyExc_ValueError, "_attach_link: the loop needs a channel model");
        return NULL;
    }
    if (port < 1 || port > 65535) {
        PyErr_SetString(PyExc_ValueError, "_attach_link: port 1..65535");
        return NULL;
    }
    memset(&remote, 0, sizeof remote);
    remote.sin_family = AF_INET;
    remote.sin_port = htons((uint16_t)port);
    if (inet_pton(AF_INET, host, &remote.sin_addr) != 1) {
        PyErr_Format(PyExc_ValueError, "_attach_link: %s is not an IPv4 address", host);
        return NULL;
    }
    if (side != BL_MASTER && side != BL_SLAVE) {
        PyErr_SetString(PyExc_ValueError, "_attach_link: side 0 (master) or 1 (slave)");
        return NULL;
    }
    lk = bl_link_open(fd, side, self->loop.p.n_joints, lockstep, wait_s, emulate, &remote,
                      &self->loop.p.channel[1 - side], self->loop.p.seed, first_wait);
    if (!lk) {
        PyErr_SetFromErrno(errno == EINVAL ? PyExc_ValueError : PyExc_OSError);
        return NULL;
    }
    bl_link_free(self->loop.link);
    self->loop.link = lk;
    Py_RETURN_NONE;
}

/* _link_handshake(timeout_s) -> bool: both sides have heard each other (GIL released). */
PyObject *Loop_link_handshake(LoopObject *self, PyObject *args)
{
    double timeout;
    int rc, busy;
    if (!PyArg_ParseTuple(args, "d", &timeout))
        return NULL;
    if (!self->loop.link || self->loop.k != 0 || !(timeout >= 0) || timeout > 3600.0) {
        PyErr_SetString(PyExc_RuntimeError, "_link_handshake: attach a link first, before the "
                                            "loop runs, 0 <= timeout <= 3600 s");
        return NULL;
    }
    /* before the loop's first period: a RealTime runner may already own the loop (rt_busy)
     * but has not started it (the caller's order: arm, handshake, start); the handshake
     * touches the link only */
    busy = self->rt_busy;
    self->rt_busy = 1;
    Py_BEGIN_ALLOW_THREADS
    rc = bl_link_handshake(self->loop.link, timeout);
    Py_END_ALLOW_THREADS
    self->rt_busy = busy;
    return PyBool_FromLong(rc == 0);
}

/* _link_stats() -> dict of the counters (safe while the loop runs: relaxed atomics). */
PyObject *Loop_link_stats(LoopObject *self, PyObject *unused)
{
    static const char *const names[BL_LC_COUNT] = {
        "tx",       "tx_errors", "rx",       "hello",         "foreign",
        "bad_size", "bad_magic", "bad_crc",  "bad_role",      "bad_seq",
        "stale",    "duplicate", "emu_lost", "wait_timeouts", "rx_errors"};
    PyObject *d;
    int c;
    (void)unused;
    if (!self->loop.link)
        Py_RETURN_NONE;
    d = PyDict_New();
    for (c = 0; d && c < BL_LC_COUNT; c++) {
        PyObject *x = PyLong_FromUnsignedLongLong(
            atomic_load_explicit(&self->loop.link->count[c], memory_order_relaxed));
        if (!x || PyDict_SetItemString(d, names[c], x) < 0) {
            Py_XDECREF(x);
            Py_DECREF(d);
            return NULL;
        }
        Py_DECREF(x);
    }
    return d;
}
