# A waypoint path (not one of the paper's cases): a smooth C2 cubic spline through the corners
# and edge midpoints of a 1 m square about the origin and back to the start, the robot
# turning once about itself on the way. Everything here is ours:
#   - points [x, y, theta] [m, m, rad], 2 per edge: through the 4 corners alone the spline
#     bulges 0.2 m outside the square; with the midpoints it stays within 4 cm;
#   - theta: splined through the given angles, each step the shorter turn (unwrap_heading,
#     the default): -2.3562 after 3.1416 continues to 3.9270, and the final 0 is 6.2832,
#     one full turn over the path;
#   - timing: duration_s 40, shared out by the distance between points (5 s per half edge);
#     zero velocity at the first and last point (the robot starts and ends at rest, on the
#     path, so there is no reaching transient), then the reference holds the last point;
#     peak reference speed 0.14 m/s, acceleration 0.064 m/s^2, turn rate 0.21 rad/s;
#   - the path stays >= 0.9 m from the walls of the default lidar room map (x in [-2, 2],
#     y in [-1.5, 1.5] m, docs/estimation.md);
#   - a small sinusoidal disturbance (0.05 N m per wheel) and the EKF in the loop;
#   - gates: |e| within the paper's band 2 eps = 30 mm, 30 mm, 0.14 rad (Eq. 36) all the
#     way; CSMC gains as in experiments/paper_lemniscate.yaml (ours).
name: waypoints-square
description: >-
  Smooth waypoint path around a 1 m square (corners and edge midpoints), one full turn
  of the robot on the way, CSMC and BFANFTSMC, EKF feedback, small disturbance.
robot: {params: paper}
trajectory:
  type: waypoints
  points:
    - [-0.5, -0.5, 0.0]
    - [0.0, -0.5, 0.7854]
    - [0.5, -0.5, 1.5708]
    - [0.5, 0.0, 2.3562]
    - [0.5, 0.5, 3.1416]
    - [0.0, 0.5, -2.3562]
    - [-0.5, 0.5, -1.5708]
    - [-0.5, 0.0, -0.7854]
    - [-0.5, -0.5, 0.0]
  duration_s: 40                       # [s] (or speed_m_s, or times_s: one per point)
  start_offset: [0.0, 0.0, 0.0]
controllers:
  - {name: csmc, params: {lam: 2.0, K: [1.0, 1.0, 2.0]}}
  - bfanftsmc
control_rate_hz: 100
physics_rate_hz: 1000
duration_s: 45                         # 40 s of path, 5 s holding the last point
mode: lockstep
nodes: managed
feedback: estimate
estimator: {type: ekf}
plant:
  type: twin
  via: direct
  disturbances:
    - {type: sinusoid, amplitude: 0.05, frequency_hz: 0.2}
  u_max: 7
  seed: 1
pass:
  after_s: 0
  maxe: {x: 0.03, y: 0.03, theta: 0.14}
timeouts: {lockstep_s: 2.0, deadman_s: 0.1, startup_s: 20}
