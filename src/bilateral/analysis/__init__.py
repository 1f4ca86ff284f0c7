"""Stability analysis: whether a configuration's period is safe, decided before anything
moves, and explained.

* ``stability``   the entry: `bilateral analyze`'s report (``analyze``) with the nonlinear
  check around T_max (``mode_config``, ``nonlinear_check``); the names of linear_loop,
  limits and the gate's verdict are importable from it too
* ``linear_loop`` the exact linear model: ``LinearLoop`` (what of a Config it needs), the
  closed loop x[k+1] = A x[k] per mode, its spectrum and spectral radius
* ``limits``      T_max per mode by scan plus bisection (``Limit``, ``find_limit``,
  ``limits``), and the paper's eq. 21 bound and Kd rule
* ``gate``        the verdict (``gate``, ``GateResult``) and ``gate_or_refuse``, which
  ``simulate`` and ``run`` call before they open a bus or a trace
* ``gate_worker`` the gate for the daemon's ``ctl set``, in a subprocess with a memory and
  time budget
* ``maps``        stability maps over one or two parameters, and design suggestions
"""
