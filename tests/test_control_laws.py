"""Controllers: equivalent control forms, gain laws, parameter checker (spec section 5)."""

import math

import numpy as np
import pytest

from mwomr_hil.control import (CONTROLLERS, PHASE_BARRIER, PHASE_INTEGRAL, AdaptiveBarrierGain,
                               ParamError, barrier, check_params, make_controller, sig)
from mwomr_hil.experiment.spec import ControllerSpec
from mwomr_hil.model import PAPER, A_matrix, g, g_pinv, h_pinv, pose_accel
from mwomr_hil.trajectory import RefSample

rng = np.random.default_rng(7)
EPS = np.array([0.015, 0.015, 0.07])


def _ref(p=(0.1, 0.2, 0.3), v=(0.05, -0.02, 0.01), a=(0.001, 0.002, -0.003)):
    return RefSample(np.array(p, float), np.array(v, float), np.array(a, float))


def literal_u_eq(e, ed, pdot, theta, ref_a, alpha=5.0, beta=1.0, a=7, b=5, p=5, q=3):
    """Eqs. (27)-(28) as printed: u_eq = g+ [ -M^-1 (edot + N edot) - A Pdot + Pddot_d ] with
    N = diag(alpha (a/b) |e|^(a/b-1)), M = diag(beta (p/q) |edot|^(p/q-1)); singular at edot = 0."""
    N = np.diag(alpha * (a / b) * np.abs(e) ** (a / b - 1))
    M = np.diag(beta * (p / q) * np.abs(ed) ** (p / q - 1))
    edd = -np.linalg.inv(M) @ (ed + N @ ed)
    return g_pinv(theta + math.pi / 4) @ (edd - A_matrix(pdot[2]) @ pdot + ref_a)


def test_nonsingular_equivalent_control_equals_literal_form():
    # spec 5.1: the nonsingular form equals (27)-(28) wherever edot != 0 (1e-9 relative).
    ctrl = make_controller("nftsmc")
    for _ in range(50):
        ref = _ref(rng.normal(0, 1, 3), rng.normal(0, 0.2, 3), rng.normal(0, 0.05, 3))
        e = rng.normal(0, 0.05, 3)
        ed = rng.normal(0, 0.05, 3)
        pose, vel = ref.p + e, ref.v + ed
        out = ctrl.step(0.0, pose, vel, ref)
        lit = literal_u_eq(out.e, ed, vel, pose[2], ref.a)
        np.testing.assert_allclose(out.u_eq, lit, rtol=1e-9, atol=1e-12)


def test_equivalent_control_finite_at_rest():
    # edot = 0 (a robot starting at rest on a resting reference): the literal M^-1 is infinite;
    # the nonsingular form gives g+ [-A Pdot + Pddot_d], finite.
    ctrl = make_controller("bfanftsmc")
    ref = _ref(v=(0, 0, 0), a=(0.01, 0, 0))
    out = ctrl.step(0.0, ref.p + [0.02, 0, 0], ref.v, ref)
    assert np.all(np.isfinite(out.u))
    np.testing.assert_allclose(out.u_eq, g_pinv(ref.p[2] + math.pi / 4) @ ref.a, atol=1e-12)


def test_equivalent_control_holds_sliding_surface():
    # With u = u_eq, no disturbance and the nominal model, Eq. (19) gives
    # e'' = -(q/(beta p)) (1+N) sig(e')^(1/3), i.e. ds/dt = 0 by Eqs. (24)-(26).
    ctrl = make_controller("nftsmc")
    ref = _ref()
    e, ed = np.array([0.02, -0.01, 0.03]), np.array([0.01, 0.02, -0.015])
    pose, vel = ref.p + e, ref.v + ed
    out = ctrl.step(0.0, pose, vel, ref)
    pdd = pose_accel(pose[2], vel, out.u_eq, np.zeros(4))
    edd = pdd - ref.a
    N = 5 * 1.4 * np.abs(e) ** 0.4
    M = 1 * (5 / 3) * np.abs(ed) ** (2 / 3)
    sdot = ed + N * ed + M * edd
    np.testing.assert_allclose(sdot, 0.0, atol=1e-12)


def test_switching_term_maps_to_gain_times_sign():
    # Eqs. (29)-(30): g u_bf = -(R/(4 J0)) diag(k) sign(s) (h h+ = I).
    ctrl = make_controller("csmc", )
    ref = _ref()
    out = ctrl.step(0.0, ref.p + [0.01, -0.02, 0.05], ref.v, ref)
    phi = ref.p[2] + 0.05 + math.pi / 4
    np.testing.assert_allclose(g(phi) @ out.u_bf,
                               -(PAPER.R / (4 * PAPER.J0)) * out.k_hat * np.sign(out.s),
                               atol=1e-12)
    np.testing.assert_allclose(out.u, out.u_eq + out.u_bf, atol=1e-15)


def test_surfaces_hand_values():
    ref = _ref(v=(0, 0, 0), a=(0, 0, 0))
    e = np.array([0.01, -0.02, 0.0])
    ed = np.array([0.1, 0.0, -0.2])
    # CSMC: s = edot + lam e, lam = 5 (our default)
    out = make_controller("csmc").step(0, ref.p + e, ed, ref)
    np.testing.assert_allclose(out.s, ed + 5 * e, atol=1e-15)
    # NTSMC: s = e + (1/beta) sig(edot)^(5/3)
    out = make_controller("ntsmc").step(0, ref.p + e, ed, ref)
    np.testing.assert_allclose(out.s, e + sig(ed, 5 / 3), atol=1e-15)
    # Eq. (23): s = e + 5 sig(e)^1.4 + sig(edot)^(5/3); x axis by hand:
    # 0.01 + 5*10**-2.8 + 10**(-5/3) = 0.01 + 0.0079245 + 0.0215443 = 0.0394688
    out = make_controller("bfanftsmc").step(0, ref.p + e, ed, ref)
    assert out.s[0] == pytest.approx(0.01 + 5 * 0.01 ** 1.4 + 0.1 ** (5 / 3), rel=1e-12)
    assert out.s[0] == pytest.approx(0.0394688, abs=1e-7)


def test_theta_error_wrapped():
    ref = _ref(p=(0, 0, math.pi - 0.01))
    out = make_controller("csmc").step(0, [0, 0, -math.pi + 0.01], ref.v, ref)
    assert out.e[2] == pytest.approx(0.02, abs=1e-12)


# -- gain laws -----------------------------------------------------------------------------

def test_phase1_integral_law_and_switch_at_half_eps():
    # Eq. (31) with explicit Euler: k += dt rho exp(sigma |s|) |s|; switch once |s| <= eps/2.
    law = AdaptiveBarrierGain([0.3, 0.3, 1e-4], [0.2, 0.2, 1e-3], EPS)
    s = np.array([0.5, 0.02, 0.2])
    k0, ph, _ = law.step(0.0, s)
    np.testing.assert_allclose(k0, 0.0)  # k(0) = 0
    assert list(ph) == [PHASE_INTEGRAL] * 3
    k1, _, _ = law.step(0.01, s)
    np.testing.assert_allclose(k1[0], 0.01 * 0.3 * math.exp(0.2 * 0.5) * 0.5, rtol=1e-12)
    # axis 1 reaches |s| = eps/2 exactly: phase 2, k = f_b = 0.0075/(0.015-0.0075) = 1
    k2, ph2, _ = law.step(0.02, np.array([0.5, 0.0075, 0.2]))
    assert list(ph2) == [PHASE_INTEGRAL, PHASE_BARRIER, PHASE_INTEGRAL]
    assert k2[1] == pytest.approx(1.0, rel=1e-12)
    assert law.t_switch[1] == 0.02
    # and stays in phase 2 when |s| grows again (no switch back in the paper variant)
    k3, ph3, _ = law.step(0.03, np.array([0.5, 0.012, 0.2]))
    assert ph3[1] == PHASE_BARRIER
    assert k3[1] == pytest.approx(0.012 / (0.015 - 0.012), rel=1e-12)  # = 4


def test_barrier_value():
    # Eq. (32): f_b(s) = |s|/(eps-|s|); f_b(eps/2) = 1; undefined (inf) at |s| >= eps.
    np.testing.assert_allclose(barrier(0.0075, 0.015), 1.0)
    np.testing.assert_allclose(barrier(-0.01, 0.015), 0.01 / 0.005)
    assert np.isinf(barrier(0.015, 0.015)) and np.isinf(barrier(0.02, 0.015))


def test_mbf_cap_binds_where_spec_says():
    # spec 5.2: the cap binds at |s| = eps kbar/(kbar+1), e.g. x: 0.015*0.45/1.45.
    kbar = np.array([0.45, 0.4, 0.3])
    law = AdaptiveBarrierGain([0.3, 0.3, 1e-4], [0.2, 0.2, 1e-3], EPS, k_bar=kbar)
    law.step(0.0, np.zeros(3))  # all axes inside eps/2 at t = 0: phase 2
    s_bind = EPS * kbar / (kbar + 1)
    k, ph, _ = law.step(0.01, s_bind * (1 - 1e-9))
    np.testing.assert_allclose(k, kbar, rtol=1e-6)
    assert np.all(k < kbar)
    k, _, _ = law.step(0.02, s_bind * 1.01)
    np.testing.assert_allclose(k, kbar, rtol=0, atol=0)  # capped exactly
    k, _, _ = law.step(0.03, EPS * 3)  # |s| >= eps: f_b = +inf -> k = k_bar (spec 5.2)
    np.testing.assert_allclose(k, kbar, rtol=0, atol=0)


def test_non_finite_gain_never_reaches_output():
    # spec 8.3: paper variant, |s| >= eps in phase 2: the barrier is undefined; the last finite
    # gain is held and an event is reported; the controller output stays finite.
    law = AdaptiveBarrierGain([0.3] * 3, [0.2] * 3, EPS)
    law.step(0.0, np.array([0.005, 0.0, 0.0]))
    k_prev, _, _ = law.step(0.01, np.array([0.01, 0.0, 0.0]))  # f_b = 2
    k, _, ev = law.step(0.02, np.array([0.03, 0.0, 0.0]))
    assert k[0] == k_prev[0] == pytest.approx(2.0)
    assert any("barrier undefined" in e for e in ev)
    k, _, ev = law.step(0.03, np.array([np.nan, 0.0, 0.0]))
    assert np.all(np.isfinite(k)) and np.all(k >= 0)
    # the whole controller: non-finite input gives 0 V, reported
    ctrl = make_controller("bfanftsmc")
    out = ctrl.step(0.0, [np.nan, 0, 0], [0, 0, 0], _ref())
    assert np.all(np.isfinite(out.u)) and np.all(out.u == 0)
    assert any("non-finite" in e for e in out.events)


def test_barrier_fallback_option():
    # spec 8.3 option: at |s| >= (1-kappa) eps go back to phase 1 with k >= f_b((1-kappa)eps) = 49.
    law = AdaptiveBarrierGain([0.3] * 3, [0.2] * 3, EPS, barrier_fallback=True, barrier_kappa=0.02)
    law.step(0.0, np.zeros(3))
    k, ph, ev = law.step(0.01, np.array([0.0148, 0.0, 0.0]))  # 0.0148 >= 0.98*0.015 = 0.0147
    assert ph[0] == PHASE_INTEGRAL
    assert k[0] >= 49.0 - 1e-9
    assert any("fallback" in e for e in ev)
    k, ph, _ = law.step(0.02, np.array([0.007, 0.0, 0.0]))  # re-switch at eps/2
    assert ph[0] == PHASE_BARRIER and k[0] == pytest.approx(0.007 / 0.008)


def test_freeze_on_saturation_option():
    law = AdaptiveBarrierGain([0.3] * 3, [0.2] * 3, EPS, freeze_on_saturation=True)
    s = np.array([0.5, 0.5, 0.5])
    law.step(0.0, s)
    k1, _, _ = law.step(0.01, s, saturated=True)
    np.testing.assert_allclose(k1, 0.0)
    k2, _, _ = law.step(0.02, s, saturated=False)
    assert np.all(k2 > 0)


def test_linear_zone_option_replaces_cube_root_near_zero():
    # spec 8.2: below delta_lz = (c (1+N) Ts)^(3/2) the curve is replaced by its chord.
    ref = _ref(v=(0, 0, 0), a=(0, 0, 0))
    ed = np.array([1e-6, 0.0, 0.0])
    plain = make_controller("nftsmc").step(0, ref.p, ed, ref)
    lz = make_controller(ControllerSpec("nftsmc", options={"linear_zone": True}),
                         control_period_s=0.01).step(0, ref.p, ed, ref)
    c = 3 / 5  # q/(beta p), e = 0 so 1 + N = 1
    delta = (c * 0.01) ** 1.5
    # plain: u_eq target -c sig(ed)^(1/3); linear zone: -c ed delta^(-2/3)
    # minus A Pdot with Pdot = (1e-6, 0, 0), thetadot = 0: +(b0/J0) 1e-6 on x
    drift = (0.09 / 0.095) * 1e-6
    target_plain = -c * (1e-6) ** (1 / 3) + drift
    target_lz = -c * 1e-6 * delta ** (-2 / 3) + drift
    hp = h_pinv(ref.p[2] + math.pi / 4) * (4 * 0.095 / (0.81 * 0.03))
    np.testing.assert_allclose(plain.u_eq, hp @ [target_plain, 0, 0], atol=1e-12)
    np.testing.assert_allclose(lz.u_eq, hp @ [target_lz, 0, 0], atol=1e-12)


# -- parameter checker ---------------------------------------------------------------------

def test_paper_parameters_give_the_known_warning():
    # spec 6.1: p/q = 5/3 > a/b = 7/5 violates the paper's own condition: a warning, not an error.
    w = check_params("bfanftsmc")
    assert len(w) == 1 and "p/q" in w[0] and "a/b" in w[0]
    assert check_params("csmc") == []


@pytest.mark.parametrize("params,match", [
    ({"a": 6}, "a = 6 must be a positive odd integer"),
    ({"p": 7, "q": 3}, r"p/q = 7/3 .* must lie in \(1, 2\)"),
    ({"p": 3, "q": 3}, r"must lie in \(1, 2\)"),
    ({"eps": [0.01, 0.0, 0.07]}, "eps .* must be > 0"),
    ({"a": 3, "b": 5}, "a/b = 3/5"),
    ({"alpha": [1, 2]}, "list of 3 numbers"),
    ({"gamma": 1}, r"unknown parameter\(s\) \['gamma'\]"),
    ({"rho": -1}, "rho .* must be >= 0"),
])
def test_invalid_parameters_rejected(params, match):
    with pytest.raises(ParamError, match=match):
        check_params("bfanftsmc", params)


def test_invalid_options_and_names():
    with pytest.raises(ParamError, match="unknown option"):
        check_params("csmc", {}, {"linear_zone": True})
    with pytest.raises(ParamError, match="barrier_kappa"):
        check_params("bfanftsmc", {}, {"barrier_kappa": 0.7})
    with pytest.raises(ParamError, match="unknown controller 'pid'"):
        make_controller("pid")


def test_describe_names_enabled_fixes():
    c = make_controller(ControllerSpec("mbfanftsmc", options={"linear_zone": True}))
    d = c.describe()
    assert d["enabled_fixes"] == ["linear_zone"]
    assert d["params"]["k_bar"] == [0.45, 0.4, 0.3]
    assert set(CONTROLLERS) == {"csmc", "ntsmc", "nftsmc", "bfanftsmc", "mbfanftsmc"}


# -- gaps found in review: each of these would survive a one-line mutation otherwise ---------

def test_mbf_caps_the_phase1_integral_too():
    # Eq. (70): k = min(k_bar, rho int exp(sigma|s|)|s| dt) in phase 1 as well. With |s| = 0.5
    # held (> eps/2 on every axis), x and y integrals pass k_bar within a few seconds:
    # 0.3 exp(0.1) 0.5 = 0.1658 per second -> 0.45 after 2.7 s.
    kbar = np.array([0.45, 0.4, 0.3])
    law = AdaptiveBarrierGain([0.3, 0.3, 1e-4], [0.2, 0.2, 1e-3], EPS, k_bar=kbar)
    s = np.full(3, 0.5)
    for k in range(2001):  # 20 s at 100 Hz
        gain, ph, _ = law.step(k * 0.01, s)
    assert list(ph) == [PHASE_INTEGRAL] * 3
    assert law.integral[0] > kbar[0] and law.integral[1] > kbar[1]
    np.testing.assert_array_equal(gain[:2], kbar[:2])
    # theta: 1e-4 exp(5e-4) 0.5 * 20 s = 1.0005e-3 < k_bar: not capped
    assert gain[2] == pytest.approx(1e-4 * math.exp(1e-3 * 0.5) * 0.5 * 20.0, rel=1e-9)


def test_freeze_on_saturation_exact_and_wired_into_the_controller():
    law = AdaptiveBarrierGain([0.3] * 3, [0.2] * 3, EPS, freeze_on_saturation=True)
    s = np.array([0.5, 0.5, 0.5])
    law.step(0.0, s)
    law.step(0.01, s, saturated=True)
    k2, _, _ = law.step(0.02, s, saturated=False)
    # one unfrozen step of Eq. (31): 0.01 * 0.3 * exp(0.2*0.5) * 0.5
    np.testing.assert_allclose(k2, 0.01 * 0.3 * math.exp(0.1) * 0.5, rtol=1e-12)
    # controller level: a large error saturates u; with the option the gain stays at 0
    ref = _ref(v=(0, 0, 0), a=(0, 0, 0))
    far = ref.p + [0.5, 0.5, 0.0]
    for opt, frozen in ((True, True), (False, False)):
        c = make_controller(ControllerSpec("bfanftsmc", options={"freeze_on_saturation": opt}))
        outs = [c.step(0.01 * k, far, [1.0, 1.0, 0.0], ref) for k in range(5)]
        assert outs[0].saturated.any()
        assert bool(outs[-1].k_hat[0] == 0.0) is frozen


def test_ntsmc_linear_zone():
    # spec 8.2 for NTSMC: target -beta (q/p) sig(edot)^(1/3), chord below
    # delta = (beta (q/p) Ts)^(1/(p/q-1)) = (0.6 * 0.01)^1.5.
    ref = _ref(v=(0, 0, 0), a=(0, 0, 0))
    ed = np.array([1e-6, 0.0, 0.0])
    lz = make_controller(ControllerSpec("ntsmc", options={"linear_zone": True}),
                         control_period_s=0.01).step(0, ref.p, ed, ref)
    delta = (0.6 * 0.01) ** 1.5
    drift = (0.09 / 0.095) * 1e-6  # -A Pdot
    hp = h_pinv(ref.p[2] + math.pi / 4) * (4 * 0.095 / (0.81 * 0.03))
    np.testing.assert_allclose(lz.u_eq, hp @ [-0.6 * 1e-6 * delta ** (-2 / 3) + drift, 0, 0],
                               atol=1e-12)
    # with p/q = 7/5 the exponent is 1/(p/q - 1) = 2.5
    c = make_controller(ControllerSpec("ntsmc", params={"p": 7, "q": 5},
                                       options={"linear_zone": True}))
    assert c._lz_exp == pytest.approx(2.5)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_equivalent_control_holds_every_surface(name):
    # For every controller, u = u_eq on the nominal model without disturbance gives ds/dt = 0
    # (spec 5.1 and 5.3), ds/dt computed from each surface's own derivative.
    ctrl = make_controller(name)
    ref = _ref()
    e, ed = np.array([0.02, -0.01, 0.03]), np.array([0.01, 0.02, -0.015])
    pose, vel = ref.p + e, ref.v + ed
    out = ctrl.step(0.0, pose, vel, ref)
    edd = pose_accel(pose[2], vel, out.u_eq, np.zeros(4)) - ref.a
    if name == "csmc":  # s = edot + lam e (lam = 5, our default)
        sdot = edd + 5 * ed
    elif name == "ntsmc":  # s = e + sig(edot)^(5/3)
        sdot = ed + (5 / 3) * np.abs(ed) ** (2 / 3) * edd
    else:  # Eq. (24)-(26)
        sdot = ed + 5 * 1.4 * np.abs(e) ** 0.4 * ed + (5 / 3) * np.abs(ed) ** (2 / 3) * edd
    np.testing.assert_allclose(sdot, 0.0, atol=1e-12)


def test_theta_error_wrap_boundary():
    # an error of exactly pi is +pi, as model.wrap_angle (spec section 1: (-pi, pi])
    ref = _ref(p=(0, 0, 0.0))
    out = make_controller("csmc").step(0, [0, 0, math.pi], ref.v, ref)
    assert out.e[2] == math.pi
    out = make_controller("csmc").step(0, [0, 0, -math.pi], ref.v, ref)
    assert out.e[2] == math.pi


def test_exponential_overflow_holds_the_gain():
    # sigma |s| > 709 overflows exp: the gain is held finite instead of raising (spec 8.3)
    law = AdaptiveBarrierGain([0.3] * 3, [0.2] * 3, EPS)
    law.step(0.0, np.full(3, 1.0))
    k1, _, _ = law.step(0.01, np.full(3, 1.0))
    k2, _, ev = law.step(0.02, np.array([4000.0, 1.0, 1.0]))
    assert k2[0] == k1[0] and np.isfinite(k2).all()
    assert any("last finite gain held" in e for e in ev)
    with pytest.raises(ParamError, match="positive odd integer"):
        check_params("bfanftsmc", {"a": float("inf")})


def test_powers_give_the_floats_of_array_power_scalar() -> None:
    # the controllers batch their powers in one np.power call; numpy's `array ** scalar`
    # (what the array form of Eqs. 23-28 wrote) takes square / sqrt / reciprocal for the
    # exponents 2, 0.5, -1 and differs from np.power in the last bit in ~5 % of cases, so
    # NFTSMC with a = 3b (|e|^(a/b - 1) = |e|^2) moved (review finding). Exponents from
    # spec 5.4's p/q = 5/3 and a/b = 5/3 too.
    from mwomr_hil.control.smc import _fast_indices, _power, _powers
    rng = np.random.default_rng(3)
    x = rng.uniform(0.0, 3.0, 4000).tolist() + [0.0]
    for e in (2.0, 0.5, -1.0, 5 / 3, 1 / 3, 2.0 - 5 / 3, 1.0, 0.0):
        with np.errstate(divide="ignore"):
            want = (np.asarray(x) ** e).tolist()
        exps = np.full(len(x), e)
        with np.errstate(divide="ignore"):  # 0 ** negative: inf, as the array form gives
            assert _powers(x, exps, _fast_indices(exps)) == want, e
            assert _power(x, e) == want, e
