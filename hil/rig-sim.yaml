# The paper's rig on the in-process simulated plant, set up as the daemon runs it: the loop
# pinned to an isolated CPU, spin wake-up, limits that fault to zero command.  It drives no
# bus.  For the real rig start from rig.yaml (driver: can, 1 kHz, actuation next_sample).
name: rig-sim
period: 0.003
duration: 30.0
joints: 1
seed: 1
controller:
  kp: 8.4
  kv: 0.0
  kd: 0.0005
  pe: 0.0
  alpha: 1.0
  delay: {forward: 0, backward: 0}
  velocity: filtered
  filter_cutoff: 50.0
  actuation: immediate
  saturation: 5.0
plant:
  master: {gain: 19.34, time_constant: 1.217}
  slave: {gain: 19.34, time_constant: 1.217}
operator:
  stiffness: 0.5
  damping: 0.3
  force: {type: none}
environment:
  wall: {position: 3.5, stiffness: 20.0, damping: 0.2}
sensors:
  encoder: {counts_per_rev: 4096, register_bits: 18}
  force: {sensitivity: 4.054, arm: 0.1, noise_std: 0.01}
limits:
  position: 20.0
  velocity: 150.0
  tracking_error: 2.0
  tracking_time: 0.5
rt:
  priority: 90
  cpu: 1
  spin_us: 100
  overrun_policy: skip
  overrun_limit: 10
driver: sim
