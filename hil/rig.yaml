# The two-motor rig on a CAN bus: two CiA 402 drives, node ids 1 (master) and 2 (slave).
# On the RT PC: can.interface socketcan, can.channel can0.  In CI and on a laptop it runs
# against the drive emulator (`bilateral hil hil/rig.yaml`) on the virtual bus.  The operator
# section is the emulated hand; on the real rig the person holding the handle replaces it.
# Derived from Section V of the paper: the two-motor rig.
# M(s) = 19.34/(1.217 s + 1) (rad/s per V), 4096-count encoders, +-5 V drives, 50 Hz velocity
# filters, 4.054 V/N force sensors on a 0.1 m lever. The operator pushes the slave onto the
# wall at 3.5 rad three times, each time faster (the paper's Fig. 7-8).
name: rig
period: 0.001        # 1 kHz: with CANopen synchronous drives T_max is 2.07 ms
duration: 30.0
joints: 1
seed: 1
controller:
  kp: 8.4
  kv: 0.0
  kd: 0.0005
  pe: 0.0
  alpha: 1.0
  delay:
    forward: 0         # both drives on one PC: no network delay
    backward: 0
  velocity: filtered
  filter_cutoff: 50.0  # Hz
  actuation: next_sample   # a CiA 402 drive applies the command at the next SYNC
  saturation: 5.0      # V
plant:
  master: {gain: 19.34, time_constant: 1.217}
  slave: {gain: 19.34, time_constant: 1.217}
operator:
  stiffness: 0.5       # V/rad: the hand's grip
  damping: 0.3         # V s/rad: a hand damps more than the motor's own friction
  force:
    type: table        # [time s, force V]: three pushes, each harder, then let the arm drift back
    points:
      - [0.0, 0.0]
      - [2.0, 0.0]
      - [3.0, 2.2]
      - [6.0, 2.2]
      - [7.0, 0.0]
      - [11.0, 0.0]
      - [11.5, 3.0]
      - [14.0, 3.0]
      - [15.0, 0.0]
      - [19.0, 0.0]
      - [19.2, 4.5]
      - [22.0, 4.5]
      - [23.0, 0.0]
      - [30.0, 0.0]
environment:
  wall:
    position: 3.5
    stiffness: 20.0    # V/rad
    damping: 0.2
  substeps: 10
sensors:
  encoder:
    counts_per_rev: 4096
    register_bits: 18  # the rig's counter wraps after 64 turns
  force:
    sensitivity: 4.054 # V of motor command per N at the handle (the paper's coefficient)
    arm: 0.1           # m, handle lever (joint torque = arm x force)
    noise_std: 0.01    # N
limits:                # faults that put both motors at zero command
  position: 20.0       # rad
  velocity: 150.0      # rad/s, above the motor's 97 rad/s top speed at 5 V
  tracking_error: 2.0  # rad ...
  tracking_time: 0.5   # ... for longer than this
driver: can
can:
  interface: bilateral   # socketcan on the rig
  channel: vcan0         # can0 on the rig
  master_node: 1
  slave_node: 2
  tpdo_wait_us: 850      # longest wait for the drives' TPDOs after SYNC (of 1000)
  tpdo_missing_limit: 10 # 10 ms without a drive's TPDO faults the loop
  drive_watchdog_ms: 50
  heartbeat_ms: 100
rt:
  priority: 90
  spin_us: 0
