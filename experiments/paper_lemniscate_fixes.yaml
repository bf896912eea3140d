# Case 1 of Chen et al. 2025 (spec section 7) again, with the spec-section-8 fixes switched on
# as named options, next to the paper variant of experiments/paper_lemniscate.yaml (read that
# file's header for what the paper does not give and what we chose: everything below the
# 'controllers' list is identical to it, keep them in step). docs/reproduction.md compares
# the two; scripts/reproduce.sh runs both.
#
# The fixes (mwomr_hil/control/params.py, OPTION_DEFAULTS; all off in the paper variant):
#   linear_zone           spec 8.2: sig(edot)^(2-p/q) replaced by its chord below
#                         delta_lz = (c (1+N) Ts)^(3/2), c = q/(beta p): the sampled loop no
#                         longer limit-cycles on the unbounded slope of sig(edot)^(1/3);
#   barrier_fallback      spec 8.3: at |s| >= (1 - kappa) eps leave the barrier for the phase-1
#                         integral law with k_hat >= f_b((1 - kappa) eps) = 49 (kappa = 0.02);
#   freeze_on_saturation  spec 8.5: no phase-1 integration while the actuator saturates.
# None of them touches the paper's gains: the slow reaching of spec 8.6 (reaching speed
# ~ k_hat^3) is a property of those gains and is NOT fixed here. CSMC has no section-8
# option; it is repeated unchanged as the common reference. The labels say which fixes
# each trial has ('+lz' = linear_zone, '+fixes' = all three).
name: paper-lemniscate-fixes
description: >-
  Case 1 of the paper (lemniscate, off-path start, bounded disturbances, 5-10 % mismatch)
  with the spec-section-8 fixes enabled; the paper's gains unchanged.
paper_table: 2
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
  - {name: csmc, params: {lam: 2.0, K: [1.0, 1.0, 2.0]}}    # no section-8 option; reference
  - {name: ntsmc, params: {K: [1.0, 1.0, 2.0]}, options: {linear_zone: true}, label: ntsmc+lz}
  - {name: nftsmc, params: {K: [1.0, 1.0, 2.0]}, options: {linear_zone: true}, label: nftsmc+lz}
  - {name: bfanftsmc, options: {linear_zone: true}, label: bfanftsmc+lz}
  - name: bfanftsmc
    options: {linear_zone: true, barrier_fallback: true, barrier_kappa: 0.02,
              freeze_on_saturation: true}
    label: bfanftsmc+fixes
control_rate_hz: 100                   # ours
physics_rate_hz: 1000                  # ours
duration_s: 60                         # ours
mode: lockstep
nodes: managed
feedback: estimate                     # as the paper variant (the EKF on the sensor models)
plant:
  type: twin
  via: direct
  mismatch:                            # ours: true J, b, Km as multiples of J0, b0, Km
    J_scale: 1.1
    b_scale: [1.0, 1.1, 0.9, 1.05]
    Km_scale: 0.95
  disturbances:                        # ours: bounded torque on every wheel [N m]
    - {type: sinusoid, amplitude: 0.05, frequency_hz: 0.2}
    - {type: random, bound: 0.02, hold_s: 0.5, seed: 3}
  u_max: 7                             # [V] Table 1
  seed: 1
  sensors: {}
estimator: {type: ekf}                 # the paper's robot localises by lidar + wheel encoders +
                                       # MPU6050: the sensor models + EKF (docs/estimation.md)
windows:
  - {name: steady, start_s: 20}        # after the reaching phase
timeouts: {lockstep_s: 2.0, deadman_s: 0.1, startup_s: 20}
robot_id: mwomr0
