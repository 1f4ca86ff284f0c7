"""`bilateral identify`: measure the motor model m q'' + b q' = u on the rig.

* ``excitation`` the PRBS or chirp the driven drive gets, as the loop's table
* ``plan``       the centring loop's gain, the run's predicted excursion against the limits,
  and the centring loop's stability: what is checked before anything moves
* ``fit``        the model from the applied voltage and the measured position (scipy)
* ``data``       the records a fit reads, from a run or a trace
* ``report``     the text, JSON and plot of a fit, and what the gate's T_max becomes
* ``config_edit`` the plant block of a config file rewritten in place, comments kept
"""
