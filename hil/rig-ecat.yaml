# The two-motor rig on EtherCAT: two CoE CiA 402 drives, bus positions 0 (master) and 1
# (slave), checked against the ESI (bus/ethercat/bilateral-drive.xml).  On the RT PC:
# ethercat.interface is the NIC wired to the drives (docs/ethercat.md).  In CI and on a laptop
# it runs against the drive emulator on a veth pair: `sudo hil/setup-veth.sh` (ecat0 <->
# ecat0s), `bilateral hil hil/rig-ecat.yaml --bus ethercat --interface ecat0s`.  The rest is
# hil/rig.yaml's (the CAN rig): the same plant, gains, sensors and operator.
# Derived from Section V of the paper: the two-motor rig.
# M(s) = 19.34/(1.217 s + 1) (rad/s per V), 4096-count encoders, +-5 V drives, 50 Hz velocity
# filters, 4.054 V/N force sensors on a 0.1 m lever. The operator pushes the slave onto the
# wall at 3.5 rad three times, each time faster (the paper's Fig. 7-8).
name: rig-ecat
period: 0.001        # 1 kHz: with synchronous drives (next_sample) T_max is 2.07 ms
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
  actuation: next_sample   # a drive in synchronous mode applies the command at the next cycle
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
driver: ethercat
ethercat:
  interface: ecat0       # the NIC wired to the drives on the rig
  frame_wait_us: 500     # longest wait for the cyclic frame's return (of 1000)
  wkc_missing_limit: 10  # 10 ms of frames short or lost faults the loop
  dc: true               # SYNC0 at the period
  sm_watchdog_ms: 100
  drive_watchdog_ms: 50
rt:
  priority: 90
  spin_us: 0
