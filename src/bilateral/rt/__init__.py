"""Real time: the daemon behind `bilateral run` and `bilateral ctl`, around the C loop (_rt).

* ``supervisor`` -- ``Supervisor``, one run's lifecycle: check (gate, scheduling) -> claim
  (locks) -> control socket -> arm (trace, loop, drives, runner) -> start -> watch (signals,
  status line, stop bound) -> finish (stop, drain, summary, trace); ``RunOptions``,
  ``max_stall``.
* ``drain`` -- the drain thread: the runner's ring into the trace and the summary, state and
  fault changes as events, the heartbeat the loop watches.
* ``commands`` -- what `bilateral ctl` can ask a run (status, estop, reset, set, stop): the
  control socket's handler.
* ``host`` -- the host's side: kernel preemption, the /dev/cpu_dma_latency hold, the default
  control socket path.
* ``faults`` -- names for the loop's fault bits, states and CAN fault causes.
* ``locks`` -- the single-instance locks (one run per bus channel and per control socket).
* ``control_server`` -- the JSON-lines Unix socket server (also used by `bilateral hil`).
* ``unix_socket`` -- claims the server's socket path, replacing only a stale socket of ours.
* ``control_client`` -- the client side: one request, one reply, retried to a deadline.

The supervisor never sits in the real-time path: it reaches the loop only through the C
runner's mailbox, ring and status counters.
"""
