"""The ``waypoints`` trajectory (mwomr_hil.trajectory.Waypoints): a C2 cubic spline in time.

What the controllers need from a reference (spec section 5: e = P - P_d, edot = Pdot - Pdot_d,
and Pddot_d in u_eq, Eq. 27 and 5.3) is P_d, Pdot_d and Pddot_d consistent with each other;
these tests check that the spline's analytic v and a are the derivatives of its p, that it
passes through the points at their times, its continuity (C2), its end conditions and the
heading unwrapping, and that a closed loop tracks it.
"""

from __future__ import annotations

import json
import math
import re
import textwrap

import numpy as np
import pytest

from mwomr_hil.experiment.config import ConfigError, parse_experiment
from mwomr_hil.experiment.runner import run_trial_inprocess
from mwomr_hil.experiment.spec import ControllerSpec, PlantSpec, TrialSpec
from mwomr_hil.nodes.trials import trial_digest, trial_from_dict, trial_to_dict
from mwomr_hil.trajectory import TrajectoryError, Waypoints, make_trajectory

PI = math.pi
SQUARE = [[0, 0, 0], [1, 0, PI / 2], [1, 1, PI], [0, 1, -PI / 2], [0, 0, 0]]

CASES = {
    # open, explicit uneven times, theta per point (unwrapped: -pi/2 after pi is 3 pi / 2)
    "open-theta-times": dict(points=SQUARE, times_s=[1.0, 9.0, 14.0, 26.0, 31.0]),
    # open, [x, y] with a heading profile (constant for an open path unless omega is given)
    "open-xy-heading": dict(points=[[0.2, 0.1], [1.0, -0.4], [1.5, 0.6], [0.4, 1.2]],
                            duration_s=30.0, heading={"offset": 0.1, "amplitude": 0.3,
                                                      "omega": 0.2}),
    # closed loop, chord-length timing by speed, heading profile at the loop's frequency
    "closed-xy": dict(points=[[0, 0], [1, 0], [1.2, 0.8], [0.1, 1.0]], speed_m_s=0.15,
                      closed=True, heading={"amplitude": 0.3}),
    # closed loop whose heading turns once per lap (drift 2 pi)
    "closed-theta": dict(points=[[0, 0, 0], [1, 0, PI / 2], [1, 1, PI], [0, 1, -PI / 2]],
                         duration_s=24.0, closed=True),
}


def traj(name: str) -> Waypoints:
    tr = make_trajectory("waypoints", **CASES[name])
    assert isinstance(tr, Waypoints)
    return tr


# ------------------------------------------------------------------------ through the points
@pytest.mark.parametrize("name", sorted(CASES))
def test_passes_through_every_waypoint_at_its_time(name):
    tr = traj(name)
    pts = np.array(CASES[name]["points"], dtype=float)
    t = tr.knot_times[:len(pts)]
    P, _, _ = tr.sample_many(t)
    np.testing.assert_allclose(P[:, :2], pts[:, :2], rtol=0, atol=1e-12)
    if pts.shape[1] == 3:  # the given angles, up to whole turns (unwrapping)
        turns = (P[:, 2] - pts[:, 2]) / (2 * PI)
        np.testing.assert_allclose(turns, np.round(turns), rtol=0, atol=1e-12)
    if CASES[name].get("times_s"):
        np.testing.assert_array_equal(tr.knot_times, CASES[name]["times_s"])


def test_chord_length_timing_hand_values():
    # chords 3 m and 4 m (a 3-4-5 triangle): duration 14 s is shared 6 s / 8 s; speed_m_s
    # 0.5 gives duration 7 m / 0.5 m/s = 14 s, the same knots.
    pts = [[0, 0], [3, 0], [3, 4]]
    by_duration = make_trajectory("waypoints", points=pts, duration_s=14.0)
    by_speed = make_trajectory("waypoints", points=pts, speed_m_s=0.5)
    np.testing.assert_allclose(by_duration.knot_times, [0.0, 6.0, 14.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(by_speed.knot_times, [0.0, 6.0, 14.0], rtol=0, atol=1e-12)
    # closed: the chord back to points[0] (5 m) is part of the loop: 12 m at 0.5 m/s = 24 s
    loop = make_trajectory("waypoints", points=pts, speed_m_s=0.5, closed=True)
    np.testing.assert_allclose(loop.knot_times, [0.0, 6.0, 14.0, 24.0], rtol=0, atol=1e-12)


def test_two_points_is_the_cubic_hermite_rest_to_rest_move():
    # two points, zero end velocities: p = p0 + (p1 - p0)(3 s^2 - 2 s^3), s = t / T (the
    # cubic Hermite basis); at s = 1/2: the midpoint, v = 1.5 (p1 - p0) / T, a = 0.
    tr = make_trajectory("waypoints", points=[[0.0, 0.0], [0.4, -0.2]], duration_s=8.0)
    r = tr.sample(4.0)
    np.testing.assert_allclose(r.p[:2], [0.2, -0.1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.v[:2], [1.5 * 0.4 / 8, -1.5 * 0.2 / 8], rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.a[:2], [0.0, 0.0], rtol=0, atol=1e-15)
    # at s = 1/4: 3/16 - 2/64 = 5/32 of the way; a = (p1 - p0)(6 - 12 s)/T^2 = 3 (p1 - p0)/T^2
    r = tr.sample(2.0)
    np.testing.assert_allclose(r.p[:2], [0.4 * 5 / 32, -0.2 * 5 / 32], rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.a[:2], [3 * 0.4 / 64, -3 * 0.2 / 64], rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------ derivatives
@pytest.mark.parametrize("name", sorted(CASES))
def test_derivatives_match_finite_differences(name):
    # Central differences with step d. A cubic piece has a constant third derivative, and the
    # spline is C2 with |p'''| <= J (spline.max_jerk()), so by Taylor's theorem
    #   |(p(t+d) - p(t-d)) / 2d - v(t)| <= J d^2 / 6,  |(v(t+d) - v(t-d)) / 2d - a(t)| <= J d / 2
    # also across a knot (v is C1 with |v''| <= J). Rounding adds about eps |p| / d
    # = 2.2e-16 * 7 / 1e-5 < 2e-10 (|p| <= 7 here, theta up to 2 pi): 1e-9 covers it.
    # Excluded: within d of an open path's ends, where a jumps to the hold's 0 (C1 there).
    tr = traj(name)
    d = 1e-5
    J = tr.spline.max_jerk().max()
    k = tr.knot_times
    t = np.concatenate([np.linspace(k[0] + 2 * d, k[-1] - 2 * d, 701), k[1:-1] + d / 2,
                        k[1:-1] - d / 2])
    if tr.closed:  # later laps, the wrap at the period, and before t_0
        t = np.concatenate([t, t + 2.3 * tr.spline.period, k[[0, -1]] + d / 3, [-1.7]])
    P, V, A = tr.sample_many(t)
    Pp, Vp, _ = tr.sample_many(t + d)
    Pm, Vm, _ = tr.sample_many(t - d)
    np.testing.assert_allclose(V, (Pp - Pm) / (2 * d), rtol=0, atol=J * d * d / 6 + 1e-9)
    np.testing.assert_allclose(A, (Vp - Vm) / (2 * d), rtol=0, atol=J * d / 2 + 1e-9)
    assert J * d / 2 < 1e-6  # the bound is tight enough to see a wrong a (|a| ~ 1e-2 here)
    # the scalar path equals the vectorised one exactly
    for i in (0, 17, 350):
        r = tr.sample(t[i])
        assert np.array_equal(r.p, P[i]) and np.array_equal(r.v, V[i])
        assert np.array_equal(r.a, A[i])


@pytest.mark.parametrize("name", sorted(CASES))
def test_c2_continuity_at_the_knots(name):
    # left and right of each interior knot (and of the wrap of a closed loop), delta apart:
    # a continuous f with |f'| <= F changes by at most 2 delta F. F: the largest |v|, |a|
    # over a fine grid with a 10 % margin, and J for a. A jump in a (a C1-only spline) would
    # be of the order of |a| ~ 1e-2, far above these bounds (<< 1e-7).
    tr = traj(name)
    k = tr.knot_times
    knots = k[1:] if tr.closed else k[1:-1]
    delta = 1e-8
    grid = np.linspace(k[0], k[-1], 20001)
    _, Vg, Ag = tr.sample_many(grid)
    vmax, amax = 1.1 * np.abs(Vg).max(0), 1.1 * np.abs(Ag).max(0)
    J = tr.spline.max_jerk().max()
    Pl, Vl, Al = tr.sample_many(knots - delta)
    Pr, Vr, Ar = tr.sample_many(knots + delta)
    assert np.all(np.abs(Pr - Pl) <= 2 * delta * vmax + 1e-14)
    assert np.all(np.abs(Vr - Vl) <= 2 * delta * amax + 1e-14)
    assert np.all(np.abs(Ar - Al) <= 2 * delta * J + 1e-14)


def test_periodic_spline_approximates_a_circle_within_hall_meyer_bounds():
    # 32 points on the unit circle, one lap in 2 pi s (so x = cos t, y = sin t, |f''''| = 1).
    # The periodic cubic spline's errors are at most (5/384) h^4, (1/24) h^3, (3/8) h^2 for
    # p, v, a (Hall & Meyer 1976, J. Approx. Theory 16, optimal bounds), h = 2 pi / 32.
    # Independent of the moment equations: a wrong row gives O(h^0..h^2) errors.
    n = 32
    th = 2 * PI * np.arange(n) / n
    tr = make_trajectory("waypoints", points=np.c_[np.cos(th), np.sin(th)], closed=True,
                         times_s=list(th) + [2 * PI])
    t = np.linspace(-1.0, 4 * PI, 4001)
    P, V, A = tr.sample_many(t)
    h = 2 * PI / n
    np.testing.assert_allclose(P[:, :2], np.c_[np.cos(t), np.sin(t)], rtol=0,
                               atol=5 / 384 * h ** 4)
    np.testing.assert_allclose(V[:, :2], np.c_[-np.sin(t), np.cos(t)], rtol=0,
                               atol=h ** 3 / 24)
    np.testing.assert_allclose(A[:, :2], np.c_[-np.cos(t), -np.sin(t)], rtol=0,
                               atol=3 / 8 * h ** 2)


def test_clamped_spline_approximates_a_rest_to_rest_curve_within_hall_meyer_bounds():
    # f(t) = 1 - cos t on [0, 2 pi] has f'(0) = f'(2 pi) = 0: the clamped spline with zero
    # end slopes is then the complete spline, with the same Hall & Meyer bounds (|f''''| = 1).
    n = 17
    t_k = np.linspace(0.0, 2 * PI, n)
    tr = make_trajectory("waypoints", points=np.c_[1 - np.cos(t_k), np.sin(t_k / 2)],
                         times_s=t_k)
    t = np.linspace(0.0, 2 * PI, 3001)[:-1]  # at 2 pi itself: the hold (a = 0)
    P, V, A = tr.sample_many(t)
    h = 2 * PI / (n - 1)
    np.testing.assert_allclose(P[:, 0], 1 - np.cos(t), rtol=0, atol=5 / 384 * h ** 4)
    np.testing.assert_allclose(V[:, 0], np.sin(t), rtol=0, atol=h ** 3 / 24)
    np.testing.assert_allclose(A[:, 0], np.cos(t), rtol=0, atol=3 / 8 * h ** 2)


# ---------------------------------------------------------------------------- end conditions
def test_open_path_starts_and_ends_at_rest_and_holds_its_ends():
    tr = traj("open-theta-times")  # times 1 .. 31 s
    t0, t1 = tr.knot_times[0], tr.knot_times[-1]
    P, V, A = tr.sample_many(np.array([t0, t1]))
    np.testing.assert_allclose(V, 0.0, rtol=0, atol=1e-12)
    # before the first time: the first point, at rest; after the last: the last point
    # (theta 2 pi: the unwrapped 0 after -pi/2 -> 3 pi/2)
    Pb, Vb, Ab = tr.sample_many(np.array([-5.0, 0.0, 0.5]))
    np.testing.assert_array_equal(Pb, np.tile([0.0, 0.0, 0.0], (3, 1)))
    Pa, Va, Aa = tr.sample_many(np.array([t1, t1 + 1e-9, 100.0]))
    np.testing.assert_allclose(Pa, np.tile([0.0, 0.0, 2 * PI], (3, 1)), rtol=0, atol=1e-12)
    for z in (Vb, Ab, Va, Aa):
        np.testing.assert_array_equal(z, 0.0)
    # and it really moves in between (not a held point throughout)
    _, Vm, _ = tr.sample_many(np.linspace(t0, t1, 301))
    assert np.abs(Vm[:, :2]).max() > 0.05
    assert np.allclose(tr.start_pose(), [0.0, 0.0, 0.0])


def test_closed_loop_repeats_every_period():
    for name, drift in (("closed-xy", 0.0), ("closed-theta", 2 * PI)):
        tr = traj(name)
        T = tr.spline.period
        t = np.linspace(-3.0, 2 * T, 997)
        P, V, A = tr.sample_many(t)
        P2, V2, A2 = tr.sample_many(t + T)
        np.testing.assert_allclose(P2 - P, np.tile([0.0, 0.0, drift], (len(t), 1)), rtol=0,
                                   atol=1e-12)
        np.testing.assert_allclose(V2, V, rtol=0, atol=1e-12)
        np.testing.assert_allclose(A2, A, rtol=0, atol=1e-12)
        # a closed loop does not stop: it moves at its start (like the circle)
        assert np.abs(V[:, :2]).max() > 0.05
    # the heading profile of an [x, y] loop runs at the loop's frequency 2 pi / T
    tr = traj("closed-xy")
    assert tr.heading_omega() == pytest.approx(2 * PI / tr.spline.period, rel=1e-15)


# ---------------------------------------------------------------------------------- heading
def test_heading_is_unwrapped_to_the_shorter_turn():
    # 3.0 then -3.0 rad: the shorter turn is +0.283 rad (to 2 pi - 3), not -6 rad
    pts = [[0, 0, 3.0], [1, 0, -3.0], [2, 0, 3.0], [3, 0, -1.0]]
    tr = make_trajectory("waypoints", points=pts, duration_s=9.0)
    P, _, _ = tr.sample_many(tr.knot_times)
    # -1 after 3: +2.283 (to 2 pi - 1 = 5.283), the shorter way
    np.testing.assert_allclose(P[:, 2], [3.0, 2 * PI - 3.0, 3.0, 2 * PI - 1.0], rtol=0,
                               atol=1e-12)
    # continuous: over the first two segments theta stays within 3 +- 0.5 (the spline
    # overshoots a little ahead of the next turn); wrapped angles would swing to -3
    Pt, _, _ = tr.sample_many(np.linspace(0.0, tr.knot_times[2], 501))
    assert 2.5 < Pt[:, 2].min() and Pt[:, 2].max() < 3.5
    # unwrap_heading: false takes the angles as given (a -6 rad turn)
    raw = make_trajectory("waypoints", points=pts, duration_s=9.0, unwrap_heading=False)
    Pr, _, _ = raw.sample_many(raw.knot_times)
    np.testing.assert_allclose(Pr[:, 2], [3.0, -3.0, 3.0, -1.0], rtol=0, atol=1e-12)


def test_closed_loop_heading_gains_whole_turns():
    tr = traj("closed-theta")  # 0, pi/2, pi, -pi/2 (-> 3 pi/2), back to 0 (-> 2 pi)
    T = tr.spline.period
    P, _, _ = tr.sample_many(np.array([0.0, 0.75 * T, T, 2 * T]))
    np.testing.assert_allclose(P[:, 2], [0.0, 1.5 * PI, 2 * PI, 4 * PI], rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kw,key,match", [
    (dict(points=[[0, 0]], duration_s=5), "points", "need at least 2 points, got 1"),
    (dict(points=[[0, 0], [1, 0]], duration_s=5, closed=True), "points",
     "need at least 3 points for a closed loop"),
    (dict(points=[[0, 0], [1, 0, 0]], duration_s=5), "points[1]",
     "has 3 values but points[0] has 2"),
    (dict(points=[[0, 0], [1, 0, 0, 1]], duration_s=5), "points[1]",
     "expected [x, y] or [x, y, theta], got 4 values"),
    (dict(points=[[0, 0], [1, float("nan")]], duration_s=5), "points[1]", "must be finite"),
    (dict(points=[[0, 0], [1, 0], [1, 0], [2, 0]], duration_s=5), "points[2]",
     "repeats points[1]"),
    (dict(points=[[0, 0], [1, 0], [1, 1], [0, 0]], duration_s=5, closed=True), "points[3]",
     "repeats points[0]: with closed: true the loop returns to points[0] by itself"),
    (dict(points=[[0, 0, 0], [0, 0, 1]], duration_s=5), "points[1]",
     "same (x, y) as points[0]: duration_s times the path by its length"),
    (dict(points=[[0, 0], [1, 0]]), "", "one of times_s, duration_s or speed_m_s"),
    (dict(points=[[0, 0], [1, 0]], duration_s=5, speed_m_s=1), "speed_m_s",
     "give only one of"),
    (dict(points=[[0, 0], [1, 0], [2, 0]], times_s=[0, 2, 2]), "times_s[2]",
     "must be > times_s[1] (2 s)"),
    (dict(points=[[0, 0], [1, 0], [2, 0]], times_s=[0, 3, 2]), "times_s[2]",
     "times increase strictly"),
    (dict(points=[[0, 0], [1, 0], [2, 0]], times_s=[0, 1, float("inf")]), "times_s[2]",
     "must be finite"),
    (dict(points=[[0, 0], [1, 0], [2, 1]], times_s=[0, 1, 2], closed=True), "times_s",
     "expected 4 times (one per point, and the time back at points[0]), got 3"),
    (dict(points=[[0, 0], [1, 0]], duration_s=-1), "duration_s", "must be a number > 0"),
    (dict(points=[[0, 0, 0], [1, 0, 1]], duration_s=5, heading={"amplitude": 0.2}),
     "heading", "the points give theta"),
    # given at all is the error, even the default profile (was accepted: it equals Heading())
    (dict(points=[[0, 0, 0], [1, 0, 1]], duration_s=5, heading={"offset": 0}),
     "heading", "the points give theta"),
    (dict(points=[[0, 0, 0], [1, 0, 1]], duration_s=5, heading={}),
     "heading", "the points give theta"),
    # near-duplicates (were accepted: NaN/inf spline coefficients, NaN start pose): a chord
    # within float rounding (eps = 2.2e-16) of the path length, ...
    (dict(points=[[0, 0], [1e-300, 0], [1, 0]], duration_s=10), "points[1]",
     "is only 1e-300 m from points[0], the same point at the 1 m path's float precision"),
    (dict(points=[[0, 0], [1, 0], [1, 1e-17], [2, 2]], speed_m_s=0.1), "points[2]",
     "is only 1e-17 m from points[1]"),
    # ... a loop's last point next to points[0] is named (as for 'repeats points[0]') ...
    (dict(points=[[0, 0], [1, 0], [1, 1], [1e-300, 0]], duration_s=10, closed=True),
     "points[3]", "is only 1e-300 m from points[0]"),
    # ... and, with times_s, a piece so short the spline's moment equations overflow
    (dict(points=[[0, 0], [1e-300, 0], [1, 0]], times_s=[0, 1e-300, 1]), "times_s[1]",
     "is only 1e-300 s after times_s[0]: the spline through the points overflows"),
])
def test_invalid_waypoints_raise_naming_the_key(kw, key, match):
    with pytest.raises(TrajectoryError, match=re.escape(match)) as ei:
        make_trajectory("waypoints", **kw)
    assert ei.value.key == key


def test_a_near_duplicate_raises_without_numpy_warnings():
    # the old code built this spline with only RuntimeWarnings (overflow, invalid value)
    # and a NaN start pose; now the TrajectoryError is all the caller sees
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(TrajectoryError) as ei:
            make_trajectory("waypoints", points=[[0, 0], [1e-300, 0], [1, 0]],
                            times_s=[0, 1e-300, 1])
    assert ei.value.key == "times_s[1]"


def test_short_but_representable_pieces_are_kept():
    # a chord well above float rounding of the path (1e-12 of 1 m) is a real, if sharp,
    # spline: finite coefficients, through the points (to 1e-12 as above), at rest at t = 0
    tr = make_trajectory("waypoints", points=[[0, 0], [1e-12, 0], [1, 0]], duration_s=10)
    s = tr.spline
    assert all(np.isfinite(c).all() for c in (s.c0, s.c1, s.c2, s.c3))
    np.testing.assert_allclose(tr.sample_many(tr.knot_times)[0][:, :2],
                               [[0, 0], [1e-12, 0], [1, 0]], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(tr.start_pose(), [0.0, 0.0, 0.0])


def test_the_trial_description_round_trips():
    # managed nodes rebuild the trial from its JSON and compare digests (nodes/trials.py)
    for name in sorted(CASES):
        t = TrialSpec(name="w", controller=ControllerSpec("csmc"), trajectory=traj(name))
        d = trial_to_dict(t)
        back = trial_from_dict(json.loads(json.dumps(d)))
        assert back.trajectory == t.trajectory and trial_digest(back) == trial_digest(t)
        # [x, y, theta] points: no heading given, none written (rebuilding it is no error)
        assert (d["trajectory"]["heading"] is None) == (len(CASES[name]["points"][0]) == 3)


# ----------------------------------------------------------------------------------- config
def errors_of(trajectory_yaml: str) -> list[str]:
    text = "name: t\ntrajectory:\n" + textwrap.indent(textwrap.dedent(trajectory_yaml), "  ") \
        + "controllers: [csmc]\n"
    with pytest.raises(ConfigError) as ei:
        parse_experiment(text, "x.yaml")
    return ei.value.errors


@pytest.mark.parametrize("body,expected", [
    ("""\
     type: waypoints
     points:
       - [0, 0]
       - [1, .nan]
     duration_s: 10
     """, "x.yaml:6:11: trajectory.points[1][1]: must be finite, got .nan"),
    ("""\
     type: waypoints
     points:
       - [0, 0]
       - [1, 0]
       - [1, 0]
     duration_s: 10
     """, "x.yaml:7:7: trajectory.points[2]: repeats points[1] ([1.0, 0.0])"),
    ("""\
     type: waypoints
     points: [[0, 0], [1, 0], [1, 1]]
     times_s:
       - 0
       - 5
       - 4
     """, "x.yaml:8:7: trajectory.times_s[2]: must be > times_s[1] (5 s)"),
    ("""\
     type: waypoints
     points: [[0, 0]]
     duration_s: 10
     """, "x.yaml:4:11: trajectory.points: need at least 2 points, got 1"),
    ("""\
     type: waypoints
     points: [[0, 0], [1, 0]]
     """, "x.yaml:3:3: trajectory: give the timing: one of times_s, duration_s or speed_m_s"),
    ("""\
     type: waypoints
     points: [[0, 0, 0], [1, 0, 1]]
     speed_m_s: 0.1
     heading: {amplitude: 0.3}
     """, "x.yaml:6:12: trajectory.heading: the points give theta"),
    ("""\
     type: waypoints
     points: [[0, 0, 0], [1, 0, 1]]
     speed_m_s: 0.1
     heading: {offset: 0}
     """, "x.yaml:6:12: trajectory.heading: the points give theta"),
    ("""\
     type: waypoints
     points:
       - [0, 0]
       - [1.0e-300, 0]
       - [1, 0]
     duration_s: 10
     """, "x.yaml:6:7: trajectory.points[1]: is only 1e-300 m from points[0]"),
    ("""\
     type: waypoints
     points: [[0, 0], [1, 0]]
     speed: 0.1
     """, "x.yaml:5:3: trajectory.speed: unknown key for trajectory type 'waypoints' "
          "(did you mean 'speed_m_s'?)"),
    ("""\
     type: waypoints
     duration_s: 10
     """, "x.yaml:3:3: trajectory.points: missing required key"),
    ("""\
     type: waypoints
     points: [[0, 0], [1, 0]]
     duration_s: 0
     """, "x.yaml:5:15: trajectory.duration_s: must be > 0 [s], got 0"),
    ("""\
     type: waypoints
     points: [[0, zero], [1, 0]]
     duration_s: 10
     """, "x.yaml:4:16: trajectory.points[0][1]: expected a number, got a string ('zero')"),
])
def test_config_errors_name_file_line_and_key(body, expected):
    errs = errors_of(body)
    assert len(errs) == 1, errs
    assert errs[0].startswith(expected), errs[0]


def test_config_builds_the_waypoints_trajectory():
    text = textwrap.dedent("""\
        name: t
        trajectory:
          type: waypoints
          points: [[0, 0, 0], [1, 0, 1], [1, 1, 2]]
          times_s: [0, 4, 10]
          start_offset: [0.01, 0, 0]
        controllers: [csmc]
        """)
    tr = parse_experiment(text, "x.yaml").trials[0].trajectory
    assert isinstance(tr, Waypoints) and tr.kind == "waypoints"
    np.testing.assert_array_equal(tr.knot_times, [0.0, 4.0, 10.0])
    np.testing.assert_allclose(tr.start_pose(), [0.01, 0.0, 0.0], rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------ closed loop
DIST = ({"type": "sinusoid", "amplitude": 0.05, "frequency_hz": 0.2},)
#: |e| bound [m, m, rad] on the open square (CASES' SQUARE over 40 s, disturbance DIST)
BOUND = np.array([5e-4, 5e-4, 1e-4])


def _square_trial(name: str, trajectory: Waypoints) -> TrialSpec:
    return TrialSpec(name=name, controller=ControllerSpec(name), trajectory=trajectory,
                     duration_s=45.0, feedback="truth", plant=PlantSpec(disturbances=DIST))


class _NoAcceleration(Waypoints):
    """The same path with Pddot_d dropped (a reference whose a is wrong)."""

    def _components(self, t):
        c = super()._components(t)
        z = 0.0 * np.asarray(c[0])
        return (*c[:6], z, z, z)


@pytest.mark.parametrize("name", ["csmc", "bfanftsmc"])
def test_closed_loop_tracks_an_open_waypoint_path(name):
    # The 1 m square with a quarter turn per corner, 40 s (peak 0.13 m/s, 0.22 rad/s), then
    # 5 s holding the end; 0.05 N m sinusoidal disturbance, exact model, true feedback. The
    # robot starts at rest on P_d(0) and the reference starts at rest too (clamped spline),
    # so there is no reaching transient: the whole error is tracking. Measured when written
    # (max |e| over all 45 s): csmc 0.072, 0.056 mm, 7.4e-5 rad; bfanftsmc 0.13, 0.27 mm,
    # 1.0e-5 rad. Bound 0.5 mm, 1e-4 rad: 1/60 of the paper's guaranteed band 2 eps (30 mm,
    # 0.14 rad, Eq. 36), and tight enough to fail without Pddot_d (the next test).
    tr = make_trajectory("waypoints", points=SQUARE, duration_s=40.0)
    r = run_trial_inprocess(_square_trial(name, tr))
    assert r.faulted is None and r.samples == 4500
    e = np.abs(r.error())
    assert np.all(e.max(axis=0) < BOUND), f"{name}: max |e| {e.max(axis=0)} vs {BOUND}"
    # it ends where the path ends, holding: the last point, one full turn
    np.testing.assert_allclose(r.ref[-1], [0.0, 0.0, 2 * PI], rtol=0, atol=1e-12)


def test_the_tracking_bound_fails_without_the_acceleration_feedforward():
    # The same BFANFTSMC trial with Pddot_d = 0 in the reference: measured max |e| 1.1 mm,
    # 1.1 mm, 1.1e-3 rad, outside BOUND: the bound above checks the derivatives, not only p.
    tr = _NoAcceleration(points=tuple(map(tuple, SQUARE)), duration_s=40.0)
    r = run_trial_inprocess(_square_trial("bfanftsmc", tr))
    e = np.abs(r.error()).max(axis=0)
    assert np.all(e > BOUND), e


def test_closed_loop_tracks_a_closed_waypoint_loop():
    # A loop around the 1 m square's corners, 40 s a lap, CSMC: the reference moves at t = 0
    # while the robot starts at rest, a ~9 mm transient (measured 9.3 mm); over the second
    # lap's last 10 s the measured max |e| is 0.08 mm in x, y: bound 0.5 mm as above.
    tr = make_trajectory("waypoints", points=[[0, 0], [1, 0], [1, 1], [0, 1]], duration_s=40.0,
                         closed=True)
    trial = TrialSpec(name="csmc", controller=ControllerSpec("csmc"), trajectory=tr,
                      duration_s=80.0, feedback="truth", plant=PlantSpec(disturbances=DIST))
    r = run_trial_inprocess(trial)
    e = np.abs(r.error())
    assert e[:, :2].max() > 5e-3  # the start transient is there (the bound below is not trivial)
    assert np.all(e[r.t >= 70.0, :2].max(axis=0) < BOUND[:2])


def test_report_says_how_the_heading_is_made() -> None:
    """report.md's configuration: a spline through the points' theta for [x, y, theta]
    waypoints, the heading profile otherwise (it used to print 'theta_d = 0 + 0 sin(...)')."""
    from mwomr_hil.experiment.report import _heading_line
    from mwomr_hil.trajectory import make_trajectory
    w3 = make_trajectory("waypoints", points=[[0, 0, 0], [1, 0, 1.0], [1, 1, 2.0]],
                         duration_s=10)
    assert "spline through the waypoints' θ" in _heading_line(w3, {})
    w2 = make_trajectory("waypoints", points=[[0, 0], [1, 0], [1, 1]], duration_s=10)
    assert _heading_line(w2, {"amplitude": 0.3}).startswith("- heading θ_d = 0 + 0.3 sin")
