# Case 2 of Chen et al. 2025 (spec section 7) again, with the spec-section-8 fixes switched on
# as named options, next to the paper variant of experiments/paper_circle_saturation.yaml
# (read that file's header for what the paper does not give and what we chose: everything
# below the 'controllers' list is identical to it, keep them in step). docs/reproduction.md
# compares the two; scripts/reproduce.sh runs both.
#
# The fixes (mwomr_hil/control/params.py, OPTION_DEFAULTS; all off in the paper variant):
#   linear_zone           spec 8.2: chord of sig(edot)^(2-p/q) below delta_lz;
#   barrier_fallback      spec 8.3: near |s| = eps, back to the integral law with
#                         k_hat >= f_b((1 - kappa) eps) = 49 (kappa = 0.02);
#   freeze_on_saturation  spec 8.5: no phase-1 integration while the actuator saturates.
# k_bar stays the paper's (0.45, 0.4, 0.3): no option changes what the cap can reject
# (Assumption 1, |D_i| < k_bar_i, spec 5.2). Labels: '+lz' = linear_zone, '+fixes' = all three.
name: paper-circle-saturation-fixes
description: >-
  Case 2 of the paper (circle, large sinusoidal torque on the right-hand wheels, u_max = 7 V)
  with the spec-section-8 fixes enabled; the paper's gains and k_bar unchanged.
paper_table: 3
robot: {params: paper}
trajectory:
  type: circle
  radius_m: 0.5                        # ours
  period_s: 20                         # ours
  phase: 0
  center: [0, 0]
  heading: {offset: 0, amplitude: 0}   # ours: theta_d = 0
  start_offset: [0.0, 0.0, 0.0]        # ours
controllers:
  - {name: bfanftsmc, options: {linear_zone: true}, label: bfanftsmc+lz}
  - name: bfanftsmc
    options: {linear_zone: true, barrier_fallback: true, barrier_kappa: 0.02,
              freeze_on_saturation: true}
    label: bfanftsmc+fixes
  - {name: mbfanftsmc, options: {linear_zone: true}, label: mbfanftsmc+lz}
  - name: mbfanftsmc
    options: {linear_zone: true, barrier_fallback: true, barrier_kappa: 0.02,
              freeze_on_saturation: true}
    label: mbfanftsmc+fixes
control_rate_hz: 100                   # ours
physics_rate_hz: 1000                  # ours
duration_s: 40                         # ours
mode: lockstep
nodes: managed
feedback: estimate                     # as the paper variant (the EKF on the sensor models)
plant:
  type: twin
  via: direct
  mismatch: {J_scale: 1.1, b_scale: 1.1, Km_scale: 0.95}   # ours
  disturbances:                        # ours, chosen to saturate BFANFTSMC [N m]
    - {type: sinusoid, amplitude: 5.0, frequency_hz: 0.05, wheels: [1, 4]}
  initial_omega: 5.236                 # [rad/s] ours: moving with the reference at t = 0
  u_max: 7                             # [V] the paper's limit
  seed: 2
  sensors: {}
estimator: {type: ekf}                 # the paper's robot localises by lidar + wheel encoders +
                                       # MPU6050: the sensor models + EKF (docs/estimation.md)
windows:
  - {name: steady, start_s: 10}
timeouts: {lockstep_s: 2.0, deadman_s: 0.1, startup_s: 20}
robot_id: mwomr0
