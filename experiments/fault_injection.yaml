# Fault injection on the paper's lemniscate (plant.faults, docs/faults.md): how each controller
# copes with a weak motor, a lost command link, a delayed one, a sagging supply and sensor
# faults, each in its own window (the report has one per fault; a window also holds the
# recovery from the fault before it, if that takes longer than the gap).
# Everything but plant.faults is paper_lemniscate.yaml's Case 1 (its gains, disturbances,
# mismatch; see that file for what is ours and what is the paper's).
name: fault-injection
description: >-
  Case 1 of the paper (lemniscate, bounded disturbances, 5-10 % mismatch) with injected faults:
  motor 2 at 30 % torque, 250 ms of lost commands (the board's 100 ms watchdog then zeroes
  the motors), 40 ms command delay, supply sag to 3 V, a 3 s lidar blackout, a stuck encoder.
robot: {params: paper}
trajectory:
  type: lemniscate
  size_m: 1.0
  period_s: 40
  heading: {offset: 0, amplitude: 0.3}
  start_offset: [0.01, -0.01, 0.0]
controllers:
  - {name: csmc, params: {lam: 2.0, K: [1.0, 1.0, 2.0]}}
  - {name: nftsmc, params: {K: [1.0, 1.0, 2.0]}}
  - bfanftsmc
control_rate_hz: 100
physics_rate_hz: 1000
duration_s: 60
mode: lockstep
feedback: estimate
plant:
  type: twin
  mismatch: {J_scale: 1.1, b_scale: [1.0, 1.1, 0.9, 1.05], Km_scale: 0.95}
  disturbances:
    - {type: sinusoid, amplitude: 0.05, frequency_hz: 0.2}
    - {type: random, bound: 0.02, hold_s: 0.5, seed: 3}
  u_max: 7
  seed: 1
  sensors: {}
  faults:
    - {type: motor_gain, wheels: [2], factor: 0.3, start_s: 20, end_s: 25}
    - {type: command_drop, start_s: 28, end_s: 28.25, deadman_s: 0.1}
    - {type: command_delay, delay_s: 0.04, start_s: 30, end_s: 33}
    - {type: supply_sag, u_max: 3.0, start_s: 35, end_s: 38}
    - {type: sensor_blackout, sensor: lidar, start_s: 40, end_s: 43}
    - {type: encoder_stuck, wheels: [1], start_s: 45, end_s: 46}  # last: the worst (docs/faults.md)
estimator: {type: ekf}                 # its wheel-consistency gate (on by default) isolates a
                                       # stuck encoder, fusing the other three (docs/faults.md)
windows:
  - {name: steady, start_s: 10, end_s: 20}   # before the first fault
