# Case 1 of Chen et al. 2025 (spec section 7), repeated over 8 seeds (`seeds:`): the
# comparison of the four controllers on 8 realisations of the sensor noise and the random
# disturbance instead of one (docs/reproduction.md, 'Over seeds'). Otherwise as
# paper_lemniscate.yaml, except that the random disturbance takes its seed from each repeat.
#
# Case 1 of Chen et al. 2025 (spec section 7): lemniscate, start point off the trajectory,
# CSMC, NTSMC, NFTSMC and BFANFTSMC compared under bounded disturbances (paper's Table 2).
#
# What the paper does NOT give, and what we chose (spec sections 5.3, 7):
#   - trajectory size and period: lemniscate of Gerono, A = 1 m, period 40 s, heading
#     theta_d = 0.3 sin(Wt) (spec section 7 defaults);
#   - the start point: "off the trajectory", coordinates not given. We start 10 mm off in x
#     and y (the paper's MAX X of 11.3 mm for BFANFTSMC bounds any offset it could have used);
#     the robot starts at rest while the reference already moves at |v| = 0.22 m/s, so the
#     start transient, not the offset, sets most of each MAXE (see the 'steady' window);
#   - control rate 100 Hz, physics 1 kHz, duration 60 s (1.5 laps);
#   - the disturbances and the parameter mismatch (below);
#   - every baseline gain: CSMC lam and K, NTSMC K, NFTSMC K are ours (the paper gives none).
#     K is per axis (x, y, theta); theta gets more because D3 = (d1-d2-d3+d4)/(L+W) is about
#     5x larger than D1, D2 for the same wheel torque (spec Eq. 20).
# The NTSMC/NFTSMC/BFANFTSMC exponents, alpha, beta, rho, sigma, eps are the paper's
# (spec 5.4), left at their defaults; the parameter checker reports the paper's own
# p/q < a/b violation (spec 6.1).
name: paper-lemniscate-seeds
description: >-
  Case 1 of the paper (lemniscate from an off-path start, four controllers, bounded
  disturbances, 5-10 % parameter mismatch), each controller repeated over 8 seeds.
paper_table: 2
seeds: [1, 2, 3, 4, 5, 6, 7, 8]      # one repeat of every controller per seed
robot: {params: paper}                 # Table 1
trajectory:
  type: lemniscate
  size_m: 1.0                          # ours (not in the paper)
  period_s: 40                         # ours
  phase: 0
  center: [0, 0]
  heading: {offset: 0, amplitude: 0.3} # ours: theta_d = 0.3 sin(2 pi t / 40) [rad]
  start_offset: [0.01, -0.01, 0.0]     # ours: "off the trajectory" [m, m, rad]
controllers:
  - {name: csmc, params: {lam: 2.0, K: [1.0, 1.0, 2.0]}}    # lam [1/s] and K: ours
  - {name: ntsmc, params: {K: [1.0, 1.0, 2.0]}}             # K: ours; beta, p, q: paper's
  - {name: nftsmc, params: {K: [1.0, 1.0, 2.0]}}            # K: ours; surface (23): paper's
  - bfanftsmc                                               # paper's parameters (spec 5.4)
control_rate_hz: 100                   # ours
physics_rate_hz: 1000                  # ours
duration_s: 60                         # ours
mode: lockstep
nodes: managed
feedback: estimate                     # the controller sees the estimator's pose/velocity
plant:
  type: twin
  via: direct
  mismatch:                            # ours: true J, b, Km as multiples of J0, b0, Km
    J_scale: 1.1
    b_scale: [1.0, 1.1, 0.9, 1.05]
    Km_scale: 0.95
  disturbances:                        # ours: bounded torque on every wheel [N m]
    - {type: sinusoid, amplitude: 0.05, frequency_hz: 0.2}
    - {type: random, bound: 0.02, hold_s: 0.5}   # seed: from each repeat's plant seed
  u_max: 7                             # [V] Table 1
  sensors: {}                          # the sensor models' defaults
estimator: {type: ekf}                 # the paper's robot localises by lidar + wheel encoders +
                                       # MPU6050: the sensor models + EKF (docs/estimation.md)
windows:
  - {name: steady, start_s: 20}        # after the reaching phase
timeouts: {lockstep_s: 2.0, deadman_s: 0.1, startup_s: 20}
robot_id: mwomr0
