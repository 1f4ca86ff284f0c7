# Section IV of the paper: the 1-DOF simulation.
# M(s) = 2/(2+s) = 1/(0.5 s + 1) on both sides; PD-like + dissipation gains of Section IV;
# a step of operator force from 10 s to 20 s pushes the slave onto a stiff wall at 4 rad.
name: paper-simulation
period: 0.006          # s, the paper's "maximum allowed sampling period"
duration: 30.0         # s
joints: 1
seed: 1
controller:
  kp: 1.0
  kv: 10.0
  kd: 2.0
  pe: 0.002
  alpha: 1.0
  delay:
    forward: 1         # d1, samples master -> slave
    backward: 1        # d2, samples slave -> master
  velocity: difference # eq. 20: backward difference (z - 1)/(T z)
  actuation: immediate
  saturation: null     # the simulation has no actuator limit
plant:
  master: {gain: 1.0, time_constant: 0.5}
  slave: {gain: 1.0, time_constant: 0.5}
operator:
  stiffness: 10.0      # K_h, paper: 10 N/m
  damping: 1.0         # B_h, paper: 1 Ns/m
  force:
    type: step
    start: 10.0
    end: 20.0
    amplitude: 60.0    # free-space rest would be 6 rad, so the slave meets the wall at 4 rad
environment:
  wall:
    position: 4.0
    stiffness: 1000.0
    damping: 1.0
  substeps: 10
sensors:
  encoder: null        # ideal position
  force: null          # ideal force
