"""Sensor models of the twin (pure numpy): wheel encoders, an MPU6050-like IMU, a 2D lidar
ray-cast against a room map.

Frames (spec section 1): global X_r, Y_r; body x_b to the robot's right, y_b forward;
``theta`` is the counter-clockwise yaw of x_b from X_r. Every sensor sits at the body centre
(the lidar may be offset by ``mount_xy``); the IMU axes are x_b, y_b, z up.

Every sensor draws from its own :class:`numpy.random.Generator`, spawned from the suite's
seed (``SeedSequence(seed).spawn``), so the same seed gives the same samples and enabling one
sensor never changes another's noise.

Default parameters (every one can be overridden in ``plant.sensors`` of the trial YAML, SI
units):

* **Encoders** -- 1320 counts per wheel revolution: an 11-pulse hall encoder read in x4
  quadrature behind a 1:30 gearbox (the JGB37-520 class of geared motors used on small
  Mecanum kits). Counts are truncated to integers, as a quadrature counter does; sampled at
  100 Hz. The reported speed is the count difference over the sample period, as MCU firmware
  computes it (resolution 2 pi / 1320 / 0.01 s = 0.476 rad/s per count at 100 Hz).
* **IMU** (InvenSense PS-MPU-6000A-00 rev. 3.4, sections 6.1-6.2): gyro rate noise density
  0.005 deg/s/sqrt(Hz), +-250 deg/s range at 131 LSB/(deg/s); accelerometer noise density
  400 ug/sqrt(Hz), +-2 g range at 16384 LSB/g. The datasheet's zero-rate output tolerance
  (+-20 deg/s) and zero-g offset (+-50 mg) are what a start-up calibration removes; the
  *residual* biases (0.1 deg/s, 20 mg, one sigma) and the bias random walks are our
  assumptions (Allan-variance measurements of MPU6050 boards report a gyro bias instability
  of order 0.001 deg/s). Per-sample white noise sigma = density * sqrt(bandwidth), with the
  bandwidth (default: half the sample rate) standing in for the digital low-pass filter.
* **Lidar** (Slamtec RPLIDAR A1M8 datasheet): range 0.15-12 m, 360 samples per scan, scan
  rate 1-10 Hz (we take 10 Hz), distance resolution < 0.5 mm below 1.5 m; the protocol
  reports distances in quarter millimetres (the default quantum) and an invalid sample as
  distance 0, which is what a dropout or a missing return gives here (``invalid_range``).
  The datasheet gives resolution, not noise: we take a white range noise of 5 mm (one
  sigma) plus 0.2 % of the range, the order of what bench tests of the A1 report.

Simplifications, stated: by default a lidar scan is taken at one instant (``scan_time:
instantaneous``; ``rotating`` takes beam i at ``stamp - (N-1-i)/N / rate_hz`` from the pose
then, the motion distortion of a spinning lidar: up to 22 mm at the lemniscate's 0.22 m/s);
the wheels do not slip except through the optional per-wheel ``scale_error_sigma``; the
floor is level (no gravity in the IMU's x, y).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from ..hints import did_you_mean
from ..model.kinematics import quaternion_to_yaw, yaw_to_quaternion
from ..model.params import PAPER, RobotParams

__all__ = [
    "SensorConfigError", "RoomMap", "raycast", "EncoderConfig", "ImuConfig", "LidarConfig",
    "EncoderSample", "ImuSample", "LidarScan", "WheelEncoders", "Imu", "Lidar", "SensorSuite",
    "DEG", "SCAN_TIMES",
]

DEG = math.pi / 180.0
G0 = 9.80665  # [m/s^2] standard gravity (the MPU6050's g)


class SensorConfigError(ValueError):
    """Invalid sensor or map configuration. ``errors`` holds one ``key.path: what`` per
    problem; ``str()`` joins them, one per line."""

    def __init__(self, errors: list[str]) -> None:
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


# --------------------------------------------------------------------------------------------
# Small config helpers (shared with mwomr_hil.estimation)
# --------------------------------------------------------------------------------------------

def _unknown_keys(cfg: Mapping[str, Any], allowed: Sequence[str], where: str) -> list[str]:
    errs = []
    for k in cfg:
        if k not in allowed:
            hint = did_you_mean(k, allowed) or f" (allowed: {', '.join(sorted(allowed))})"
            errs.append(f"{where}.{k}: unknown key{hint}")
    return errs


def _as_mapping(cfg: Any, where: str, errs: list[str]) -> Mapping[str, Any]:
    if cfg is None:
        return {}
    if not isinstance(cfg, Mapping):
        errs.append(f"{where}: expected a mapping, got {type(cfg).__name__} {cfg!r}")
        return {}
    return cfg


def _dataclass_from(cls: type, cfg: Any, where: str, errs: list[str],
                    extra: Sequence[str] = ()) -> Any:
    """Build dataclass ``cls`` from mapping ``cfg`` with strict keys and type coercion.

    Each field's default decides its type: bool, int, float, tuple of floats, tuple of
    tuples. Problems are appended to ``errs`` (all of them, not just the first); the
    dataclass's own ``validate(where) -> list[str]`` adds range checks.
    """
    m = _as_mapping(cfg, where, errs)
    names = [f.name for f in fields(cls)]
    errs.extend(_unknown_keys(m, [*names, *extra], where))
    kw: dict[str, Any] = {}
    defaults = cls()
    for f in fields(cls):
        if f.name not in m:
            continue
        v = m[f.name]
        d = getattr(defaults, f.name)
        key = f"{where}.{f.name}"
        try:
            kw[f.name] = _coerce(v, d, key)
        except ValueError as exc:
            errs.append(str(exc))
    try:
        obj = cls(**kw)
    except (TypeError, ValueError) as exc:  # pragma: no cover - coerced above
        errs.append(f"{where}: {exc}")
        return defaults
    if hasattr(obj, "validate"):
        errs.extend(obj.validate(where))
    return obj


def _coerce(v: Any, default: Any, key: str) -> Any:
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise ValueError(f"{key}: expected true or false, got {v!r}")
        return v
    if isinstance(default, int) and not isinstance(default, bool):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or float(v) != int(v):
            raise ValueError(f"{key}: expected an integer, got {v!r}")
        return int(v)
    if isinstance(default, float) or default is None:
        if v is None and default is None:  # an optional number left unset, written `null`
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{key}: expected a number, got {v!r}")
        v = float(v)
        if math.isnan(v):
            raise ValueError(f"{key}: expected a number, got NaN")
        return v
    if isinstance(default, str):
        if not isinstance(v, str):
            raise ValueError(f"{key}: expected a string, got {v!r}")
        return v
    if isinstance(default, tuple):
        if not isinstance(v, (list, tuple)):
            raise ValueError(f"{key}: expected a list, got {v!r}")
        if default and isinstance(default[0], str):  # a list of names
            if not all(isinstance(x, str) for x in v):
                raise ValueError(f"{key}: expected a list of names, got {v!r}")
            return tuple(v)
        out = []
        for i, item in enumerate(v):
            if isinstance(item, (list, tuple)):
                out.append(tuple(_num(x, f"{key}[{i}]") for x in item))
            else:
                out.append(_num(item, f"{key}[{i}]"))
        return tuple(out)
    return v


def _num(x: Any, key: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
        raise ValueError(f"{key}: expected a finite number, got {x!r}")
    return float(x)


def _check(cond: bool, msg: str, errs: list[str]) -> None:
    if not cond:
        errs.append(msg)


# --------------------------------------------------------------------------------------------
# Room map and ray-caster
# --------------------------------------------------------------------------------------------

def _polygon_segments(pts: np.ndarray) -> np.ndarray:
    """Closed polygon (N, 2) -> its N edges as rows [x0, y0, x1, y1]."""
    return np.hstack([pts, np.roll(pts, -1, axis=0)])


@dataclass(frozen=True)
class RoomMap:
    """A 2D map made of line segments: the room's walls plus obstacles.

    ``segments`` has shape (S, 4), rows ``[x0, y0, x1, y1]`` [m] in the global frame.
    ``walls`` is the outer boundary polygon (K, 2) [m], used to check that the robot is inside.

    YAML (``plant.sensors.map``; every key optional)::

        walls: {type: rectangle, x_min: -2.0, x_max: 2.0, y_min: -1.5, y_max: 1.5}
        #  or  {type: rectangle, size: [4.0, 3.0], center: [0, 0]}
        #  or  {type: polygon, points: [[x, y], ...]}      (closed; at least 3 corners)
        obstacles:
          - {type: box, center: [1.5, 1.0], size: [0.3, 0.2], yaw: 0.0}
          - {type: polygon, points: [[x, y], ...]}
          - {type: segment, points: [[x0, y0], [x1, y1]]}
    """

    segments: np.ndarray
    walls: np.ndarray
    config: dict[str, Any] = field(default_factory=dict, compare=False)
    #: the corners of each obstacle that encloses an area (boxes, polygons; not segments)
    obstacle_polygons: tuple[np.ndarray, ...] = field(default=(), compare=False)

    #: the default room: 4 m x 3 m, centred on the origin (the default lemniscate spans
    #: x in [-1, 1] m, y in [-0.5, 0.5] m, so the walls stay 0.9 m or more from the path)
    DEFAULT_WALLS = {"type": "rectangle", "x_min": -2.0, "x_max": 2.0,
                     "y_min": -1.5, "y_max": 1.5}

    def __post_init__(self) -> None:
        seg = np.ascontiguousarray(np.asarray(self.segments, dtype=float).reshape(-1, 4))
        if seg.shape[0] == 0 or not np.all(np.isfinite(seg)):
            raise SensorConfigError(["map: needs at least one finite segment"])
        object.__setattr__(self, "segments", seg)
        object.__setattr__(self, "walls", np.asarray(self.walls, dtype=float).reshape(-1, 2))
        object.__setattr__(self, "_columns", _segment_columns(seg))

    # ---------------------------------------------------------------- constructors
    @classmethod
    def rectangle(cls, x_min: float = -2.0, x_max: float = 2.0, y_min: float = -1.5,
                  y_max: float = 1.5) -> "RoomMap":
        """An empty rectangular room [m]."""
        return cls.from_config({"walls": {"type": "rectangle", "x_min": x_min, "x_max": x_max,
                                          "y_min": y_min, "y_max": y_max}})

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, where: str = "map") -> "RoomMap":
        """Build from YAML-able dicts (see the class docstring); raises
        :class:`SensorConfigError` listing every problem."""
        errs: list[str] = []
        m = _as_mapping(cfg, where, errs)
        errs.extend(_unknown_keys(m, ["walls", "obstacles"], where))
        walls = _shape_points(m.get("walls", cls.DEFAULT_WALLS), f"{where}.walls", errs,
                              allow=("rectangle", "polygon"))
        segs = [] if walls is None else [_polygon_segments(walls)]
        obstacles = m.get("obstacles", []) or []
        polys: list[np.ndarray] = []
        if not isinstance(obstacles, (list, tuple)):
            errs.append(f"{where}.obstacles: expected a list of shapes, got {obstacles!r}")
            obstacles = []
        for i, ob in enumerate(obstacles):
            key = f"{where}.obstacles[{i}]"
            pts = _shape_points(ob, key, errs, allow=("box", "polygon", "segment"))
            if pts is None:
                continue
            if len(pts) == 2:
                segs.append(pts.reshape(1, 4))
            else:
                segs.append(_polygon_segments(pts))
                polys.append(pts)
        if errs:
            raise SensorConfigError(errs)
        out = {"walls": dict(m.get("walls", cls.DEFAULT_WALLS)),
               "obstacles": [dict(o) for o in obstacles]}
        return cls(np.vstack(segs), walls, out, tuple(polys))

    def to_config(self) -> dict[str, Any]:
        """The YAML-able description this map was built from."""
        return {"walls": dict(self.config.get("walls", {})),
                "obstacles": [dict(o) for o in self.config.get("obstacles", [])]}

    # ---------------------------------------------------------------- queries
    def contains(self, x: float, y: float) -> bool:
        """True if (x, y) is inside the wall polygon (even-odd rule)."""
        return bool(_inside(self.walls, np.array([[x, y]], dtype=float))[0])

    def free(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For points (N, 2) [m]: (inside the walls, inside no obstacle), two (N,) bools."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        clear = np.ones(len(xy), dtype=bool)
        for poly in self.obstacle_polygons:
            clear &= ~_inside(poly, xy)
        return _inside(self.walls, xy), clear

    @property
    def center(self) -> np.ndarray:
        """Centroid of the wall corners [m] (the rectangle's centre of symmetry)."""
        return self.walls.mean(axis=0)

    def raycast(self, origin: Sequence[float] | np.ndarray, angles: np.ndarray,
                max_range: float = math.inf) -> np.ndarray:
        """Distance [m] from ``origin`` (2,) along each global direction in ``angles`` (B,)
        [rad] to the nearest segment; ``inf`` where nothing is hit within ``max_range``."""
        return _raycast(self._columns, origin, angles, max_range)  # type: ignore[attr-defined]


def _inside(poly: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: the points (N, 2) inside the closed polygon (K, 2), even-odd rule."""
    px, py = poly[:, 0], poly[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    x, y = xy[:, 0:1], xy[:, 1:2]  # (N, 1) against the K edges
    crosses = (py > y) != (qy > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = px + (y - py) * (qx - px) / (qy - py)
    return np.count_nonzero(crosses & (x < xi), axis=1) % 2 == 1


def _pair(v: Any, key: str, errs: list[str]) -> tuple[float, float] | None:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        errs.append(f"{key}: expected [x, y] (two numbers), got {v!r}")
        return None
    try:
        return (_num(v[0], key), _num(v[1], key))
    except ValueError as exc:
        errs.append(str(exc))
        return None


def _shape_points(shape: Any, key: str, errs: list[str],
                  allow: Sequence[str]) -> np.ndarray | None:
    """A map shape dict -> its corner points (K, 2) (K = 2 for a segment)."""
    if not isinstance(shape, Mapping):
        errs.append(f"{key}: expected a mapping with 'type' ({'/'.join(allow)}), got {shape!r}")
        return None
    kind = shape.get("type")
    if kind not in allow:
        errs.append(f"{key}.type: {kind!r} is not one of {', '.join(allow)}")
        return None
    n0 = len(errs)
    if kind == "rectangle":
        if "size" in shape or "center" in shape:
            errs.extend(_unknown_keys(shape, ["type", "size", "center"], key))
            size = _pair(shape.get("size", [4.0, 3.0]), f"{key}.size", errs)
            c = _pair(shape.get("center", [0.0, 0.0]), f"{key}.center", errs)
            if size is None or c is None:
                return None
            x0, x1 = c[0] - size[0] / 2, c[0] + size[0] / 2
            y0, y1 = c[1] - size[1] / 2, c[1] + size[1] / 2
        else:
            errs.extend(_unknown_keys(shape, ["type", "x_min", "x_max", "y_min", "y_max"], key))
            vals = {}
            for k, d in (("x_min", -2.0), ("x_max", 2.0), ("y_min", -1.5), ("y_max", 1.5)):
                try:
                    vals[k] = _num(shape.get(k, d), f"{key}.{k}")
                except ValueError as exc:
                    errs.append(str(exc))
            if len(vals) < 4:
                return None
            x0, x1, y0, y1 = vals["x_min"], vals["x_max"], vals["y_min"], vals["y_max"]
        if not (x1 > x0 and y1 > y0):
            errs.append(f"{key}: empty rectangle x [{x0}, {x1}], y [{y0}, {y1}]: "
                        "need x_max > x_min and y_max > y_min")
            return None
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    if kind == "box":
        errs.extend(_unknown_keys(shape, ["type", "center", "size", "yaw"], key))
        c = _pair(shape.get("center"), f"{key}.center", errs)
        size = _pair(shape.get("size"), f"{key}.size", errs)
        try:
            yaw = _num(shape.get("yaw", 0.0), f"{key}.yaw")
        except ValueError as exc:
            errs.append(str(exc))
            return None
        if c is None or size is None:
            return None
        if size[0] <= 0 or size[1] <= 0:
            errs.append(f"{key}.size: {list(size)}: both sides must be > 0 [m]")
            return None
        hx, hy = size[0] / 2, size[1] / 2
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        cy, sy = math.cos(yaw), math.sin(yaw)
        return local @ np.array([[cy, sy], [-sy, cy]]) + np.asarray(c)
    # polygon / segment
    errs.extend(_unknown_keys(shape, ["type", "points"], key))
    pts_in = shape.get("points")
    need = 2 if kind == "segment" else 3
    if not isinstance(pts_in, (list, tuple)) or (kind == "segment" and len(pts_in) != 2) \
            or len(pts_in) < need:
        errs.append(f"{key}.points: a {kind} needs {'exactly 2' if kind == 'segment' else '>= 3'}"
                    f" [x, y] points, got {pts_in!r}")
        return None
    pts = [_pair(p, f"{key}.points[{i}]", errs) for i, p in enumerate(pts_in)]
    if len(errs) > n0 or any(p is None for p in pts):
        return None
    arr = np.array(pts, dtype=float)
    if kind == "segment" and np.allclose(arr[0], arr[1]):
        errs.append(f"{key}.points: the segment has zero length")
        return None
    if kind == "polygon":  # corners all repeated or on one line: the centred corners have
        # rank < 2 (a self-intersecting bow-tie, whose signed area can be 0, is still 2-D)
        sv = np.linalg.svd(arr - arr.mean(axis=0), compute_uv=False)
        if not sv[1] > 1e-9 * max(float(sv[0]), 1e-12):
            errs.append(f"{key}.points: the polygon encloses no area (its corners are repeated "
                        f"or on one line): give >= 3 corners that are not collinear")
            return None
    return arr


def raycast(segments: np.ndarray, origin: Sequence[float] | np.ndarray, angles: np.ndarray,
            max_range: float = math.inf) -> np.ndarray:
    """Vectorised ray / segment intersection.

    For ray ``o + t d`` (``d = [cos a, sin a]``) and segment ``p + u e`` (``e = q - p``),
    ``t = (w x e) / (d x e)`` and ``u = (w x d) / (d x e)`` with ``w = p - o`` and
    ``a x b = a_x b_y - a_y b_x``; a hit needs ``t > 0`` and ``0 <= u <= 1``.

    Parameters
    ----------
    segments : (S, 4) rows [x0, y0, x1, y1] [m]
    origin : (2,) ray origin [m], or (B, 2) one origin per ray
    angles : (B,) global ray directions [rad]
    max_range : rays longer than this return ``inf`` [m]

    Returns
    -------
    (B,) distance to the nearest hit [m], ``inf`` for none.
    """
    return _raycast(_segment_columns(np.asarray(segments, dtype=float)), origin, angles,
                    max_range)


def _segment_columns(segments: np.ndarray) -> tuple[np.ndarray, ...]:
    """(p_x, p_y, e_x, e_y) of :func:`raycast`, each (S, 1): what a map's scans share."""
    px, py = segments[:, 0:1], segments[:, 1:2]
    return px, py, segments[:, 2:3] - px, segments[:, 3:4] - py


def _raycast(cols: tuple[np.ndarray, ...], origin: Sequence[float] | np.ndarray,
             angles: np.ndarray, max_range: float) -> np.ndarray:
    """:func:`raycast` with the segments as :func:`_segment_columns`; the (S, B) arrays are
    computed in place (fewer temporaries, the same operations on the same floats)."""
    ang = np.asarray(angles, dtype=float).reshape(-1)
    o = np.asarray(origin, dtype=float)
    # (S, B) layout: the nearest hit is a reduction over the (few) segments along axis 0,
    # which numpy does as S - 1 elementwise minima (along a short last axis it is ~10x slower)
    dx, dy = np.cos(ang), np.sin(ang)  # (B,)
    px, py, ex, ey = cols  # (S, 1)
    if o.ndim == 1:
        wx, wy = px - o[0], py - o[1]  # (S, 1)
    else:
        wx, wy = px - o[:, 0], py - o[:, 1]  # (S, B)
    num_t = wx * ey - wy * ex  # w x e: (S, 1) for one origin, it does not depend on the ray
    den = dx * ey  # (S, B)
    den -= dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.divide(1.0, den)
        t = num_t * inv
        u = wx * dy
        u -= wy * dx
        u *= inv
    ok = np.abs(den) > 1e-12
    ok &= t > 1e-9
    ok &= u >= -1e-12
    ok &= u <= 1.0 + 1e-12
    t[~ok] = np.inf
    r = t.min(axis=0)
    if math.isfinite(max_range):
        r[r > max_range] = np.inf
    return r


# --------------------------------------------------------------------------------------------
# Samples (what the sensors produce; the twin node turns them into messages)
# --------------------------------------------------------------------------------------------

@dataclass
class EncoderSample:
    t_ns: int  # [ns] sample time
    counts: np.ndarray  # (4,) int64 cumulative quadrature counts, wheels 1..4
    omega: np.ndarray  # (4,) [rad/s] count difference over the last period (firmware speed)
    counts_per_rev: int  # [counts/rev]


@dataclass
class ImuSample:
    t_ns: int  # [ns]
    gyro_z: float  # [rad/s] yaw rate about z (up), incl. bias and noise
    accel: np.ndarray  # (2,) [m/s^2] specific force along x_b, y_b (level floor: no gravity)


@dataclass
class LidarScan:
    """One scan in the lidar frame; beam i has bearing ``angle_min + i * angle_increment``
    [rad, counter-clockwise about z up] from the lidar's zero axis, which is the body axis
    ``mount_yaw`` [rad] from x_b (pi/2: forward, y_b). Like ``foxglove.LaserScan`` the first
    and last bearings are stored and the increment derived, so the sample and its message
    give the same floats."""

    #: [ns] acquisition time: the whole scan's (``scan_time: instantaneous``) or the last
    #: beam's (``rotating``: beam i at t_ns - (N-1-i)/N / rate_hz)
    t_ns: int
    angle_min: float  # [rad] bearing of ranges[0]
    angle_max: float  # [rad] bearing of ranges[-1]
    ranges: np.ndarray  # (B,) [m]; invalid (dropout, no return) = invalid_range (default 0)
    range_min: float  # [m]
    range_max: float  # [m]
    mount_yaw: float  # [rad] lidar zero axis relative to x_b
    mount_xy: tuple[float, float] = (0.0, 0.0)  # [m] lidar centre in the body frame (x_b, y_b)

    @property
    def angle_increment(self) -> float:
        """[rad] (angle_max - angle_min) / (beams - 1)."""
        n = int(np.shape(self.ranges)[0])
        return (self.angle_max - self.angle_min) / (n - 1) if n > 1 else 0.0

    @property
    def angles(self) -> np.ndarray:
        """Bearings [rad] of every beam, lidar frame."""
        return self.angle_min + self.angle_increment * np.arange(np.shape(self.ranges)[0])


# --------------------------------------------------------------------------------------------
# Configurations (defaults documented in the module docstring)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EncoderConfig:
    enabled: bool = True
    counts_per_rev: int = 1320  # [counts/rev] 11 PPR x4 quadrature x 1:30 gearbox
    rate_hz: float = 100.0  # [Hz]
    dropout_prob: float = 0.0  # [-] probability that a sample is not sent at all
    #: [[t_start_s, t_end_s], ...] windows without any encoder sample (a cable fault)
    outages: tuple = ()
    #: [-] one sigma of a constant per-wheel relative error between the wheel's rotation and
    #: the motion it causes (radius mismatch, roller slip), drawn once per seed
    scale_error_sigma: float = 0.01

    def validate(self, where: str) -> list[str]:
        e: list[str] = []
        _check(self.counts_per_rev >= 1, f"{where}.counts_per_rev: must be >= 1", e)
        _check(math.isfinite(self.rate_hz) and self.rate_hz > 0, f"{where}.rate_hz: must be > 0",
               e)
        _check(0.0 <= self.dropout_prob < 1.0, f"{where}.dropout_prob: must be in [0, 1)", e)
        _check(0.0 <= self.scale_error_sigma < 0.5,
               f"{where}.scale_error_sigma: must be in [0, 0.5)", e)
        e.extend(_check_windows(self.outages, f"{where}.outages"))
        return e


@dataclass(frozen=True)
class ImuConfig:
    enabled: bool = True
    rate_hz: float = 100.0  # [Hz]
    noise_bandwidth_hz: float = 0.0  # [Hz] 0: rate_hz / 2
    gyro_noise_density: float = 0.005 * DEG  # [rad/s/sqrt(Hz)] datasheet 0.005 deg/s/sqrt(Hz)
    gyro_bias_sigma: float = 0.1 * DEG  # [rad/s] residual after start-up calibration (assumed)
    gyro_bias_walk: float = 0.0005 * DEG  # [rad/s/sqrt(s)] bias random walk (assumed)
    gyro_range: float = 250.0 * DEG  # [rad/s] FS_SEL = 0
    gyro_lsb: float = DEG / 131.0  # [rad/s] 131 LSB/(deg/s); 0: no quantisation
    accel_noise_density: float = 400e-6 * G0  # [m/s^2/sqrt(Hz)] datasheet 400 ug/sqrt(Hz)
    accel_bias_sigma: float = 0.02 * G0  # [m/s^2] residual after calibration (assumed)
    accel_bias_walk: float = 1e-4  # [m/s^2/sqrt(s)] (assumed)
    accel_range: float = 2.0 * G0  # [m/s^2] AFS_SEL = 0
    accel_lsb: float = G0 / 16384.0  # [m/s^2] 16384 LSB/g; 0: no quantisation
    dropout_prob: float = 0.0  # [-]

    def validate(self, where: str) -> list[str]:
        e: list[str] = []
        _check(math.isfinite(self.rate_hz) and self.rate_hz > 0, f"{where}.rate_hz: must be > 0",
               e)
        for k in ("noise_bandwidth_hz", "gyro_noise_density", "gyro_bias_sigma",
                  "gyro_bias_walk", "gyro_lsb", "accel_noise_density", "accel_bias_sigma",
                  "accel_bias_walk", "accel_lsb"):
            v = getattr(self, k)
            _check(math.isfinite(v) and v >= 0, f"{where}.{k}: must be a finite number >= 0", e)
        for k in ("gyro_range", "accel_range"):
            _check(getattr(self, k) > 0, f"{where}.{k}: must be > 0", e)
        _check(0.0 <= self.dropout_prob < 1.0, f"{where}.dropout_prob: must be in [0, 1)", e)
        return e

    @property
    def bandwidth(self) -> float:
        return self.noise_bandwidth_hz if self.noise_bandwidth_hz > 0 else self.rate_hz / 2.0


@dataclass(frozen=True)
class LidarConfig:
    enabled: bool = True
    beams: int = 360  # [-] samples per scan
    angle_min: float = 0.0  # [rad] bearing of the first beam (lidar frame, CCW)
    angle_max: float = 2.0 * math.pi * (1.0 - 1.0 / 360.0)  # [rad] bearing of the last beam
    rate_hz: float = 10.0  # [Hz] scans per second
    range_min: float = 0.15  # [m]
    range_max: float = 12.0  # [m]
    range_sigma: float = 0.005  # [m] white range noise, one sigma
    range_sigma_rel: float = 0.002  # [-] plus this fraction of the range
    range_quantum: float = 0.00025  # [m] quarter millimetre; 0: none
    dropout_prob: float = 0.01  # [-] per beam: no return (reported as invalid_range)
    invalid_range: float = 0.0  # [m] value reported for an invalid beam (RPLIDAR: 0)
    #: body axis of the lidar's zero bearing: "y_b" (forward, default) or "x_b" (right)
    zero_axis: str = "y_b"
    mount_xy: tuple = (0.0, 0.0)  # [m] lidar centre in the body frame (x_b, y_b)
    #: injected faults, e.g. [{t_s: 10.0, kind: pose_offset, offset: [0.3, 0.0, 0.0]}]: the
    #: first scan at or after t_s is ray-cast from the true pose + offset [m, m, rad]
    faults: tuple = ()
    #: "instantaneous": every beam from the pose at the scan's stamp; "rotating": beam i of N
    #: from the pose at ``t_ns - (N - 1 - i) / N / rate_hz`` (a spinning lidar's motion
    #: distortion; the stamp is the time of the **last** beam, as the RPLIDAR ROS driver
    #: stamps it), the pose interpolated linearly between the poses of the calls of the last
    #: scan period
    scan_time: str = "instantaneous"

    def validate(self, where: str) -> list[str]:
        e: list[str] = []
        _check(self.beams >= 3, f"{where}.beams: must be >= 3", e)
        _check(math.isfinite(self.rate_hz) and self.rate_hz > 0, f"{where}.rate_hz: must be > 0",
               e)
        _check(self.angle_max > self.angle_min, f"{where}.angle_max: must be > angle_min", e)
        _check(self.angle_max - self.angle_min < 2 * math.pi,
               f"{where}.angle_max - angle_min: must be < 2 pi (the first and last beam would "
               "coincide)", e)
        _check(0 <= self.range_min < self.range_max,
               f"{where}.range_min/range_max: need 0 <= range_min < range_max", e)
        for k in ("range_sigma", "range_sigma_rel", "range_quantum"):
            _check(getattr(self, k) >= 0, f"{where}.{k}: must be >= 0", e)
        _check(0.0 <= self.dropout_prob < 1.0, f"{where}.dropout_prob: must be in [0, 1)", e)
        _check(self.zero_axis in ("x_b", "y_b"),
               f"{where}.zero_axis: {self.zero_axis!r}: choose 'y_b' (forward) or 'x_b' (right)",
               e)
        _check(len(self.mount_xy) == 2, f"{where}.mount_xy: expected [x_b, y_b] [m]", e)
        _check(self.scan_time in SCAN_TIMES,
               f"{where}.scan_time: {self.scan_time!r}: choose 'instantaneous' (every beam "
               "at the stamp) or 'rotating' (beam i at stamp - (N-1-i)/N / rate_hz)", e)
        return e

    @property
    def scan_period_s(self) -> float:
        """[s] time of one revolution over which the beams are taken: ``1 / rate_hz`` for a
        rotating scan, 0 for an instantaneous one (what the estimator de-skews over)."""
        return 1.0 / self.rate_hz if self.scan_time == "rotating" else 0.0

    @property
    def mount_yaw(self) -> float:
        """[rad] lidar zero axis relative to x_b."""
        return math.pi / 2.0 if self.zero_axis == "y_b" else 0.0

    @property
    def angle_increment(self) -> float:
        return (self.angle_max - self.angle_min) / (self.beams - 1)


def _check_windows(w: Any, key: str) -> list[str]:
    errs = []
    for i, win in enumerate(w):
        if not (isinstance(win, tuple) and len(win) == 2 and win[1] > win[0]):
            errs.append(f"{key}[{i}]: expected [t_start_s, t_end_s] with t_end_s > t_start_s, "
                        f"got {win!r}")
    return errs


#: ``LidarConfig.scan_time``
SCAN_TIMES = ("instantaneous", "rotating")

_FAULT_KINDS = ("pose_offset",)


def _parse_faults(raw: Any, where: str, errs: list[str]) -> tuple:
    if raw is None:
        return ()
    if not isinstance(raw, (list, tuple)):
        errs.append(f"{where}: expected a list of faults, got {raw!r}")
        return ()
    out = []
    for i, f in enumerate(raw):
        key = f"{where}[{i}]"
        if not isinstance(f, Mapping):
            errs.append(f"{key}: expected a mapping {{t_s, kind, offset}}, got {f!r}")
            continue
        errs.extend(_unknown_keys(f, ["t_s", "kind", "offset"], key))
        kind = f.get("kind", "pose_offset")
        if kind not in _FAULT_KINDS:
            errs.append(f"{key}.kind: {kind!r} is not one of {', '.join(_FAULT_KINDS)}")
            continue
        try:
            t_s = _num(f.get("t_s"), f"{key}.t_s")
            off = f.get("offset")
            if not isinstance(off, (list, tuple)) or len(off) != 3:
                raise ValueError(f"{key}.offset: expected [dx m, dy m, dtheta rad], got {off!r}")
            offset = tuple(_num(v, f"{key}.offset") for v in off)
        except ValueError as exc:
            errs.append(str(exc))
            continue
        out.append({"t_s": t_s, "kind": kind, "offset": offset})
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------------

class _Periodic:
    """Sample scheduling: due at ``t0 + k * period``; a call at or after the due time samples
    (stamped with the call's time) and schedules the next slot after it."""

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = max(1, int(round(1e9 / rate_hz)))
        self.next_ns: int | None = None
        self.missed = 0  # due slots skipped because calls were further apart than a period

    def reset(self, t0_ns: int) -> None:
        self.next_ns = int(t0_ns)
        self.missed = 0

    def due(self, t_ns: int) -> bool:
        if self.next_ns is None:
            self.next_ns = int(t_ns)
        if t_ns < self.next_ns:
            return False
        k = (t_ns - self.next_ns) // self.period_ns
        self.missed += int(k)
        self.next_ns += (k + 1) * self.period_ns
        return True


class WheelEncoders:
    """Quadrature encoders on the four wheels.

    The true wheel angle is integrated from the wheel speeds given at every :meth:`step`
    (trapezoidal rule; under a zero-order-hold voltage the speed is almost linear over a
    control period, so the error is O(dt^3 omega''), about 1e-5 rad per 10 ms step, far below
    one count), unless the caller passes the true angle itself.
    """

    def __init__(self, cfg: EncoderConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.scale = 1.0 + cfg.scale_error_sigma * rng.standard_normal(4)  # per wheel [-]
        self._scale = self.scale.tolist()
        self._sched = _Periodic(cfg.rate_hz)
        self._k = cfg.counts_per_rev / (2.0 * math.pi)  # [counts/rad]
        self.reset(0)

    def reset(self, t0_ns: int, wheel_angle: Sequence[float] | None = None) -> None:
        self._angle = [0.0] * 4 if wheel_angle is None else [float(v) for v in wheel_angle]
        self._t_ns: int | None = None
        self._omega_prev: tuple[float, ...] | None = None
        self._last_counts: list[int] | None = None
        self._last_t: int | None = None
        self._sched.reset(t0_ns)
        self.n_sent = 0
        self.n_dropped = 0

    @property
    def true_angle(self) -> np.ndarray:
        """Integrated true wheel angles [rad]."""
        return np.array(self._angle)

    def step(self, t_ns: int, omega: Sequence[float],
             wheel_angle: Sequence[float] | None = None) -> EncoderSample | None:
        """Advance the true wheel angles to ``t_ns`` and return a sample if one is due.
        (Plain floats: this runs at every control step.)"""
        w0, w1, w2, w3 = float(omega[0]), float(omega[1]), float(omega[2]), float(omega[3])
        if wheel_angle is not None:
            self._angle = [float(v) for v in wheel_angle]
        elif self._t_ns is not None and self._omega_prev is not None:
            hdt = 0.5 * (t_ns - self._t_ns) * 1e-9
            p0, p1, p2, p3 = self._omega_prev
            a0, a1, a2, a3 = self._angle
            self._angle = [a0 + hdt * (w0 + p0), a1 + hdt * (w1 + p1), a2 + hdt * (w2 + p2),
                           a3 + hdt * (w3 + p3)]
        self._t_ns, self._omega_prev = t_ns, (w0, w1, w2, w3)
        if not self._sched.due(t_ns):
            return None
        k = self._k
        s0, s1, s2, s3 = self._scale
        a0, a1, a2, a3 = self._angle
        floor = math.floor
        counts = [floor(a0 * s0 * k), floor(a1 * s1 * k), floor(a2 * s2 * k), floor(a3 * s3 * k)]
        lc, lt = self._last_counts, self._last_t
        if lc is None or lt is None or t_ns <= lt:
            speed = [0.0] * 4
        else:
            f = 1.0 / (k * (t_ns - lt) * 1e-9)
            speed = [(counts[0] - lc[0]) * f, (counts[1] - lc[1]) * f, (counts[2] - lc[2]) * f,
                     (counts[3] - lc[3]) * f]
        # the MCU keeps counting and updating its speed whether or not the frame gets through
        self._last_counts, self._last_t = counts, t_ns
        t_s = t_ns * 1e-9
        if (self.cfg.outages and any(a <= t_s < b for a, b in self.cfg.outages)) or (
                self.cfg.dropout_prob > 0 and self.rng.random() < self.cfg.dropout_prob):
            self.n_dropped += 1
            return None
        self.n_sent += 1
        return EncoderSample(t_ns, np.array(counts, dtype=np.int64), np.array(speed),
                             self.cfg.counts_per_rev)


def _accel_xy(theta: float, omega: Sequence[float], omega_dot: Sequence[float],
              robot: RobotParams) -> tuple[float, float]:
    """x, y rows of Eq. (8), ``Pddot = (R/4)(thetadot h'(phi) w + h(phi) wdot)``, in floats
    (``phi = theta + pi/4``; h of Eq. 5, h' = dh/dphi of Eq. 9)."""
    w1, w2, w3, w4 = float(omega[0]), float(omega[1]), float(omega[2]), float(omega[3])
    d1, d2, d3, d4 = (float(omega_dot[0]), float(omega_dot[1]), float(omega_dot[2]),
                      float(omega_dot[3]))
    phi = theta + math.pi / 4.0
    s, c = math.sin(phi), math.cos(phi)
    k = robot.R * math.sqrt(2.0) / 4.0
    thd = robot.R / (4.0 * robot.LW) * (w1 - w2 - w3 + w4)  # Eq. (1)/(7), theta row
    p, q = w1 + w3, w2 + w4
    dp, dq = d1 + d3, d2 + d4
    # h rows: x = sqrt2 (-s p + c q), y = sqrt2 (c p + s q); h' rows: x = sqrt2 (-c p - s q),
    # y = sqrt2 (-s p + c q)
    ax = k * (thd * (-c * p - s * q) + (-s * dp + c * dq))
    ay = k * (thd * (-s * p + c * q) + (c * dp + s * dq))
    return ax, ay


#: standard normal draws an IMU takes from its generator at a time (6 per sample)
_NORMAL_BLOCK = 600


class Imu:
    """MPU6050-like gyro z and accelerometer x, y (body frame, at the body centre).

    gyro_z = mean theta_dot + b_g + n_g;  accel = Theta(theta)^T Pddot_xy + b_a + n_a, with
    ``Pddot`` from Eq. (8) (so the centripetal term ``omega x v_b`` is included), the biases
    random walks, then clipped to the full-scale range and quantised to one LSB.

    The gyro reads the *mean* rate over the sample period, ``(theta_k - theta_{k-1}) / T``
    (the first sample: the instantaneous rate): the MPU6050 low-pass filters its samples,
    and a one-period box filter is what DLPF_CFG = 3 gives at 100 Hz (-3 dB at 0.443 / T =
    44 Hz, delay T / 2 = 5 ms; the register map rev. 4.2, sec. 4.6, lists 42 Hz and 4.8 ms).
    Its reading is thus the rate at the middle of the period, as the encoders' count
    difference is the wheel speed at the middle of theirs.
    """

    def __init__(self, cfg: ImuConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self._sched = _Periodic(cfg.rate_hz)
        self.sigma_g = cfg.gyro_noise_density * math.sqrt(cfg.bandwidth)  # [rad/s]
        self.sigma_a = cfg.accel_noise_density * math.sqrt(cfg.bandwidth)  # [m/s^2]
        self.bias_g = cfg.gyro_bias_sigma * float(rng.standard_normal())
        self._bias_a = (cfg.accel_bias_sigma * rng.standard_normal(2)).tolist()
        # the white noise and the walks are drawn ahead, _NORMAL_BLOCK at a time: the same
        # stream as a draw per sample (a Generator's standard_normal(n) is n single draws);
        # not with dropouts, whose uniform draw comes between a sample's normals and the next
        self._buf: list[float] | None = [] if cfg.dropout_prob == 0 else None
        self._buf_i = 0
        self._t_ns: int | None = None
        self._theta: float = 0.0  # [rad] at the last sample
        self.n_sent = 0
        self.n_dropped = 0

    def reset(self, t0_ns: int) -> None:
        self._sched.reset(t0_ns)
        self._t_ns = None

    @property
    def bias_a(self) -> np.ndarray:
        """Current accelerometer bias [m/s^2] (x_b, y_b)."""
        return np.array(self._bias_a)

    def _normals(self, n: int) -> list[float]:
        """The next n standard normal draws of this sensor's generator."""
        buf = self._buf
        if buf is None:
            return self.rng.standard_normal(n).tolist()  # type: ignore[no-any-return]
        i = self._buf_i
        if i + n > len(buf):
            buf = self._buf = buf[i:] + self.rng.standard_normal(_NORMAL_BLOCK).tolist()
            i = 0
        self._buf_i = i + n
        return buf[i:i + n]

    def step(self, t_ns: int, pose: np.ndarray, velocity: np.ndarray, omega: np.ndarray,
             omega_dot: np.ndarray, robot: RobotParams = PAPER,
             accel_global: np.ndarray | None = None) -> ImuSample | None:
        if not self._sched.due(t_ns):
            return None
        c = self.cfg
        th = float(pose[2])
        last = self._t_ns
        if last is not None and t_ns > last:
            # bias random walks over the time since the last sample; one draw for the walks
            # and the white noise
            dts = (t_ns - last) * 1e-9
            sq = math.sqrt(dts)
            w0, w1, w2, n0, n1, n2 = self._normals(6)
            self.bias_g += c.gyro_bias_walk * sq * w0
            self._bias_a = [self._bias_a[0] + c.accel_bias_walk * sq * w1,
                            self._bias_a[1] + c.accel_bias_walk * sq * w2]
            rate = (th - self._theta) / dts  # mean over the period (see the class docstring)
        else:
            n0, n1, n2 = self._normals(3)
            rate = float(velocity[2])
        self._t_ns = t_ns
        self._theta = th
        ct, st = math.cos(th), math.sin(th)
        if accel_global is None:
            ax, ay = _accel_xy(th, omega, omega_dot, robot)  # Eq. (8)
        else:
            ax, ay = float(accel_global[0]), float(accel_global[1])
        # Theta(theta)^T, Eqs. (2)-(3): global -> body
        axb, ayb = ct * ax + st * ay, -st * ax + ct * ay
        g = rate + self.bias_g + self.sigma_g * n0
        a0 = axb + self._bias_a[0] + self.sigma_a * n1
        a1 = ayb + self._bias_a[1] + self.sigma_a * n2
        g = min(max(g, -c.gyro_range), c.gyro_range)
        a0 = min(max(a0, -c.accel_range), c.accel_range)
        a1 = min(max(a1, -c.accel_range), c.accel_range)
        if c.gyro_lsb > 0:
            g = round(g / c.gyro_lsb) * c.gyro_lsb
        if c.accel_lsb > 0:
            a0 = round(a0 / c.accel_lsb) * c.accel_lsb
            a1 = round(a1 / c.accel_lsb) * c.accel_lsb
        a = np.array([a0, a1])
        if c.dropout_prob > 0 and self.rng.random() < c.dropout_prob:
            self.n_dropped += 1
            return None
        self.n_sent += 1
        return ImuSample(t_ns, g, a)


class Lidar:
    """2D scanning lidar ray-cast against a :class:`RoomMap`.

    Beam i leaves the lidar centre ``p + Theta(theta) mount_xy`` at the global bearing
    ``theta + mount_yaw + angle_min + i * angle_increment``; the range is the ray-cast
    distance plus white noise (sigma = range_sigma + range_sigma_rel * r), quantised; a beam
    with no return within ``range_max``, below ``range_min``, or dropped (probability
    ``dropout_prob``) reads ``invalid_range``.

    ``scan_time: rotating``: beam i of N is taken at ``t_i = t_ns - (N - 1 - i) / N * T``
    (``T = 1 / rate_hz``, one revolution; the stamp ``t_ns`` is the last beam's time) from
    the pose at ``t_i``. :meth:`step` keeps the poses it is called with over the last
    revolution (once per twin step: the control period in lockstep) and interpolates them
    linearly per beam (x, y and the continuous theta); before the first call the robot is
    taken at its first pose. With steps of 10 ms the interpolation's error is of order
    ``|a| dt^2 / 8``, about a micrometre on the lemniscate.
    """

    def __init__(self, cfg: LidarConfig, room: RoomMap, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.room = room
        self.rng = rng
        self._sched = _Periodic(cfg.rate_hz)
        self.angles = cfg.angle_min + cfg.angle_increment * np.arange(cfg.beams)  # lidar frame
        # the mount yaw as a message carries it (through the yaw quaternion, spec section 1),
        # so that the in-process and the distributed estimator see the same float
        y = cfg.mount_yaw
        for _ in range(5):  # a fixed point of the round trip (one pass for 0 and pi/2)
            y2 = quaternion_to_yaw(yaw_to_quaternion(y))
            if y2 == y:
                break
            y = y2
        self.mount_yaw = y
        self._faults = sorted(cfg.faults, key=lambda f: f["t_s"])
        self._fault_i = 0
        self.n_sent = 0
        self.n_faults = 0
        self.rotating = cfg.scan_time == "rotating"
        #: (t_ns, x, y, theta) of the calls over the last revolution (rotating scans only)
        self._hist: deque[tuple[int, float, float, float]] = deque()
        self._period_ns = self._sched.period_ns
        n = cfg.beams
        # [ns] beam i's time relative to the stamp, -(N - 1 - i) / N * T
        self._beam_dt = (np.arange(n) - (n - 1)) * (self._period_ns / n)
        if self.rotating:  # an instance attribute: the instantaneous step pays nothing
            self.step = self._step_rotating  # type: ignore[method-assign]

    def reset(self, t0_ns: int) -> None:
        self._sched.reset(t0_ns)
        self._fault_i = 0
        self._hist.clear()

    def record(self, t_ns: int, pose: Sequence[float]) -> None:
        """Keep the pose of time ``t_ns`` for the beams of a rotating scan (``step`` does it;
        the entries older than one revolution, but the last one before it, are dropped)."""
        h = self._hist
        t_ns = int(t_ns)
        if h and t_ns <= h[-1][0]:
            if t_ns < h[-1][0]:
                h.clear()  # time went back (a reset without reset()): start over
            else:
                h.pop()
        h.append((t_ns, float(pose[0]), float(pose[1]), float(pose[2])))
        start = t_ns - self._period_ns
        while len(h) > 2 and h[1][0] <= start:
            h.popleft()

    def beam_poses(self, t_ns: int, pose: Sequence[float]) -> np.ndarray:
        """(N, 3) pose [m, m, rad] of each beam of a rotating scan stamped ``t_ns``: the
        recorded poses interpolated at the beams' times (``pose`` is the pose at ``t_ns``)."""
        self.record(t_ns, pose)
        h = self._hist
        tb = self._beam_dt + float(t_ns)
        ht = np.array([e[0] for e in h], dtype=float)
        out = np.empty((tb.shape[0], 3))
        for k in range(3):
            out[:, k] = np.interp(tb, ht, np.array([e[k + 1] for e in h]))
        return out

    def true_ranges(self, pose: Sequence[float]) -> np.ndarray:
        """Noise-free ranges [m] from ``pose`` (inf where no return)."""
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        mx, my = self.cfg.mount_xy
        ct, st = math.cos(th), math.sin(th)
        origin = (x + ct * mx - st * my, y + st * mx + ct * my)
        return self.room.raycast(origin, th + self.mount_yaw + self.angles,
                                 self.cfg.range_max)

    def _true_ranges_rotating(self, poses: np.ndarray) -> np.ndarray:
        """Noise-free ranges [m] of a rotating scan, beam i from ``poses[i]`` (N, 3)."""
        mx, my = self.cfg.mount_xy
        th = poses[:, 2]
        ct, st = np.cos(th), np.sin(th)
        origin = np.empty((th.shape[0], 2))
        origin[:, 0] = poses[:, 0] + ct * mx - st * my
        origin[:, 1] = poses[:, 1] + st * mx + ct * my
        return self.room.raycast(origin, th + self.mount_yaw + self.angles, self.cfg.range_max)

    def scan(self, t_ns: int, pose: Sequence[float]) -> LidarScan:
        """A noisy scan from ``pose`` [m, m, rad] now (no scheduling). A rotating scan takes
        its earlier beams from the poses recorded by :meth:`record` (:meth:`step`)."""
        c = self.cfg
        pose = np.asarray(pose, dtype=float)
        poses = self.beam_poses(t_ns, pose) if self.rotating else None
        while self._fault_i < len(self._faults) and \
                self._faults[self._fault_i]["t_s"] * 1e9 <= t_ns:
            off = np.asarray(self._faults[self._fault_i]["offset"])
            pose = pose + off
            if poses is not None:
                poses += off
            self._fault_i += 1
            self.n_faults += 1
        r = self.true_ranges(pose) if poses is None else self._true_ranges_rotating(poses)
        n = r.shape[0]
        valid = np.isfinite(r)
        valid &= r >= c.range_min
        # noise sigma_i = range_sigma + range_sigma_rel r_i on the valid beams, then the
        # quantum; every beam that is invalid, dropped, or out of range after the noise reads
        # invalid_range (in place: the same operations on the same floats as out of place)
        sig = np.where(valid, r, 0.0)
        sig *= c.range_sigma_rel
        sig += c.range_sigma
        sig *= self.rng.standard_normal(n)
        r += sig
        if c.range_quantum > 0:
            r /= c.range_quantum
            np.rint(r, out=r)  # = np.round (half to even), without its decimals wrapper
            r *= c.range_quantum
        bad = ~valid
        if c.dropout_prob > 0:
            bad |= self.rng.random(n) < c.dropout_prob
        inside = r >= c.range_min
        inside &= r <= c.range_max
        bad |= ~inside
        r[bad] = c.invalid_range
        self.n_sent += 1
        return LidarScan(t_ns, c.angle_min, c.angle_max, r, c.range_min, c.range_max,
                         self.mount_yaw, (float(c.mount_xy[0]), float(c.mount_xy[1])))

    def step(self, t_ns: int, pose: Sequence[float]) -> LidarScan | None:
        if not self._sched.due(t_ns):
            return None
        return self.scan(t_ns, pose)

    def _step_rotating(self, t_ns: int, pose: Sequence[float]) -> LidarScan | None:
        """:meth:`step` of a rotating scan: every call's pose is kept for the beams."""
        if not self._sched.due(t_ns):
            self.record(t_ns, pose)
            return None
        return self.scan(t_ns, pose)


# --------------------------------------------------------------------------------------------
# The suite
# --------------------------------------------------------------------------------------------

@dataclass
class SensorOutput:
    """What one :meth:`SensorSuite.step` produced (None: nothing due / dropped)."""

    encoders: EncoderSample | None = None
    imu: ImuSample | None = None
    lidar: LidarScan | None = None

    def __iter__(self):  # noqa: D105
        return iter([s for s in (self.encoders, self.imu, self.lidar) if s is not None])


class SensorSuite:
    """Encoders + IMU + lidar + the room map, configured from ``plant.sensors``.

    YAML (every key optional; SI units)::

        sensors:
          encoders: {counts_per_rev: 1320, rate_hz: 100, dropout_prob: 0.0,
                     outages: [[5.0, 6.0]], scale_error_sigma: 0.01}
          imu: {rate_hz: 100, gyro_noise_density: 8.7e-5, gyro_bias_sigma: 1.7e-3, ...}
          lidar: {beams: 360, rate_hz: 10, range_sigma: 0.005, range_max: 12.0,
                  dropout_prob: 0.01, zero_axis: y_b, faults: [...]}
          map: {walls: {type: rectangle, x_min: -2, x_max: 2, y_min: -1.5, y_max: 1.5},
                obstacles: []}

    Call :meth:`step` once per twin step (in lockstep: once per control period) with the
    twin's state; it returns the samples due at that time. Sensor rates above the call rate
    are limited to one sample per call (the skipped slots are counted in ``describe()``).
    """

    SECTIONS = ("encoders", "imu", "lidar", "map")

    def __init__(self, encoders: EncoderConfig | None = None, imu: ImuConfig | None = None,
                 lidar: LidarConfig | None = None, room: RoomMap | None = None,
                 seed: int = 0, robot: RobotParams = PAPER) -> None:
        self.robot = robot
        self.seed = int(seed)
        self.room = room if room is not None else RoomMap.from_config(None)
        self.encoder_cfg = encoders if encoders is not None else EncoderConfig()
        self.imu_cfg = imu if imu is not None else ImuConfig()
        self.lidar_cfg = lidar if lidar is not None else LidarConfig()
        ss = np.random.SeedSequence(self.seed).spawn(3)
        self.encoders = WheelEncoders(self.encoder_cfg, np.random.default_rng(ss[0])) \
            if self.encoder_cfg.enabled else None
        self.imu = Imu(self.imu_cfg, np.random.default_rng(ss[1])) \
            if self.imu_cfg.enabled else None
        self.lidar = Lidar(self.lidar_cfg, self.room, np.random.default_rng(ss[2])) \
            if self.lidar_cfg.enabled else None
        self._omega_prev: tuple[int, tuple[float, ...]] | None = None

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, seed: int = 0,
                    robot: RobotParams = PAPER, where: str = "plant.sensors") -> "SensorSuite":
        """Build from the ``plant.sensors`` mapping; raises :class:`SensorConfigError` listing
        every bad key or value (``plant.sensors.lidar.beams: must be >= 3``)."""
        errs: list[str] = []
        m = _as_mapping(cfg, where, errs)
        errs.extend(_unknown_keys(m, cls.SECTIONS, where))
        enc = _dataclass_from(EncoderConfig, m.get("encoders"), f"{where}.encoders", errs)
        imu = _dataclass_from(ImuConfig, m.get("imu"), f"{where}.imu", errs)
        lraw = dict(_as_mapping(m.get("lidar"), f"{where}.lidar", errs))
        faults = _parse_faults(lraw.pop("faults", None), f"{where}.lidar.faults", errs)
        lid = _dataclass_from(LidarConfig, lraw, f"{where}.lidar", errs, extra=())
        if faults:
            lid = LidarConfig(**{**{f.name: getattr(lid, f.name) for f in fields(lid)},
                                 "faults": faults})
        room = None
        try:
            room = RoomMap.from_config(m.get("map"), f"{where}.map")
        except SensorConfigError as exc:
            errs.extend(exc.errors)
        if errs:
            raise SensorConfigError(errs)
        return cls(enc, imu, lid, room, seed, robot)

    def reset(self, t0_ns: int = 0) -> None:
        self._omega_prev = None
        for s in (self.encoders, self.imu, self.lidar):
            if s is not None:
                s.reset(t0_ns)

    def step(self, t_ns: int, pose: Sequence[float], velocity: Sequence[float],
             omega: Sequence[float], omega_dot: Sequence[float] | None = None,
             wheel_angle: Sequence[float] | None = None,
             accel_global: Sequence[float] | None = None) -> SensorOutput:
        """Samples due at ``t_ns`` from the true state.

        Parameters
        ----------
        t_ns : time [ns]
        pose : [x, y, theta] [m, m, rad]
        velocity : global Pdot [m/s, m/s, rad/s] (Eq. 7)
        omega : wheel speeds [rad/s]
        omega_dot : wheel accelerations [rad/s^2] (Eq. 10), for the accelerometer (Eq. 8);
            None: the mean over the interval since the previous call, from ``omega``
        wheel_angle : true wheel angles [rad], if the twin integrates them
        accel_global : global Pddot [m/s^2] if already known (instead of Eq. 8 here)
        """
        out = SensorOutput()
        if self.encoders is not None:
            out.encoders = self.encoders.step(t_ns, omega, wheel_angle)
        if self.imu is not None:
            out.imu = self._imu_step(t_ns, pose, velocity, omega, omega_dot, accel_global)
        if self.lidar is not None:
            out.lidar = self.lidar.step(t_ns, pose)
        return out

    def _imu_step(self, t_ns: int, pose: Sequence[float], velocity: Sequence[float],
                  omega: Sequence[float], omega_dot: Sequence[float] | None,
                  accel_global: Sequence[float] | None) -> ImuSample | None:
        assert self.imu is not None
        w = (float(omega[0]), float(omega[1]), float(omega[2]), float(omega[3]))
        if omega_dot is None and accel_global is None:
            # mean wheel acceleration over the last call interval (the MPU6050's low-pass
            # filter averages over a few ms as well)
            prev = self._omega_prev
            if prev is not None and t_ns > prev[0]:
                f = 1e9 / (t_ns - prev[0])
                p = prev[1]
                omega_dot = ((w[0] - p[0]) * f, (w[1] - p[1]) * f, (w[2] - p[2]) * f,
                             (w[3] - p[3]) * f)
            else:
                omega_dot = (0.0, 0.0, 0.0, 0.0)
        self._omega_prev = (int(t_ns), w)
        return self.imu.step(t_ns, pose, velocity, omega,
                             (0.0, 0.0, 0.0, 0.0) if omega_dot is None else omega_dot,
                             self.robot, accel_global)

    def iter_observe(self, twin: Any) -> Iterator[EncoderSample | ImuSample | LidarScan]:
        """:meth:`observe`, one sample at a time as each sensor produces it (encoders, IMU,
        lidar; the twin node publishes each at once). Consume it fully once per step."""
        pose = twin.pose_tuple() if hasattr(twin, "pose_tuple") else twin.pose
        vel = twin.velocity_tuple() if hasattr(twin, "velocity_tuple") else twin.velocity
        om = twin.omega_tuple() if hasattr(twin, "omega_tuple") else twin.omega
        t_ns = twin.t_ns
        if self.encoders is not None:
            e = self.encoders.step(t_ns, om, getattr(twin, "wheel_angle", None))
            if e is not None:
                yield e
        if self.imu is not None:
            s = self._imu_step(t_ns, pose, vel, om, None, None)
            if s is not None:
                yield s
        if self.lidar is not None:
            scan = self.lidar.step(t_ns, pose)
            if scan is not None:
                yield scan

    def observe(self, twin: Any) -> SensorOutput:
        """:meth:`step` from a :class:`mwomr_hil.plant.twin.Twin` (duck-typed: ``t_ns``,
        ``pose_tuple()`` or ``pose``, ``velocity_tuple()`` or ``velocity``, ``omega``,
        optional ``wheel_angle``). The accelerometer's wheel accelerations are the mean over
        the last call interval (see :meth:`step`)."""
        pose = twin.pose_tuple() if hasattr(twin, "pose_tuple") else twin.pose
        vel = twin.velocity_tuple() if hasattr(twin, "velocity_tuple") else twin.velocity
        om = twin.omega_tuple() if hasattr(twin, "omega_tuple") else twin.omega
        return self.step(twin.t_ns, pose, vel, om, None, getattr(twin, "wheel_angle", None))

    def describe(self) -> dict[str, Any]:
        """Effective parameters (for the report)."""
        from dataclasses import asdict
        d: dict[str, Any] = {"seed": self.seed, "map": self.room.to_config()}
        for name, cfg, s in (("encoders", self.encoder_cfg, self.encoders),
                             ("imu", self.imu_cfg, self.imu), ("lidar", self.lidar_cfg,
                                                              self.lidar)):
            dd = asdict(cfg)
            if s is not None:
                dd["missed_slots"] = s._sched.missed
            d[name] = dd
        if self.lidar is not None:
            d["lidar"]["mount_yaw"] = self.lidar_cfg.mount_yaw
        return d
