"""Driver profiles: how one robot's motor channels relate to the spec's logical wheels.

The controller and the estimator only ever see the spec's logical wheels (spec section 1:
1 front-right, 2 front-left, 3 rear-left, 4 rear-right; ``omega_k > 0`` rolls wheel k
forward) and voltages in volts. The real robot has motor *channels* 1..4 wired in some order,
motors mounted mirrored (positive voltage rolls the wheel backward), a gearbox, an encoder,
a PWM stage and possibly rollers mounted the other way round. A profile
(``drivers/profiles/*.yaml``) states all that, and the bridge alone maps logical <-> physical
with it.

Roller layouts
--------------
``rollers: X`` is the spec's layout (its Eq. (1)): ``omega = [-1, 1, -1, 1]`` strafes toward
+x_b. ``rollers: O`` is the same robot with every roller flipped. For a wheel at (x_k, y_k)
with roller sign t_k (X: t = [-1, 1, -1, 1]; O: t = -t_X) the no-slip condition is
``R omega_k = ydot_b + t_k xdot_b + thetadot (x_k - t_k y_k)``, i.e.
``omega = (1/R) M_t [xdot_b, ydot_b, thetadot]`` with rows ``[t_k, 1, x_k - t_k y_k]``:
the strafe sign flips and the yaw lever changes from (L + W) to (W - L). Because the wheel
model (10) is linear and the same for every wheel, voltages mapped by
``T_cmd = M_O M_X^+`` drive the O robot exactly as ``u`` drives the X robot, and measured
speeds mapped by ``T_meas = M_X M_O^+`` are what the X robot would report (the null-space
component, which moves nothing, is lost). The yaw sensitivity grows by (L + W)/|W - L|
(19x for the paper's robot), so encoder noise in yaw grows as much: remounting the wheels is
the better fix; the profile makes such a robot usable meanwhile. ``W == L`` is rejected
(yaw is then uncontrollable by the wheels).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..yaml12 import safe_load
from .errors import ProfileError
from .protocol import DRIVERS_DIR

PROFILES_DIR = DRIVERS_DIR / "profiles"
PROFILE_FORMAT = 1
WHEEL_NAMES = {1: "front-right", 2: "front-left", 3: "rear-left", 4: "rear-right"}
#: roller sign t_k of the spec's layout (X): omega = [-1, 1, -1, 1] strafes toward +x_b
T_X = np.array([-1.0, 1.0, -1.0, 1.0])
_AXES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0)}

_TOP_KEYS = {"profile", "name", "description", "command", "wheels", "rollers", "gear_ratio",
             "encoder_cpr", "pwm", "limits", "geometry", "imu"}


def _inverse_kinematics_rows(t: np.ndarray, L: float, W: float) -> np.ndarray:
    """M_t: rows [t_k, 1, x_k - t_k y_k] (wheel k at x = +-W, y = +-L, spec section 1)."""
    x = np.array([W, -W, -W, W])
    y = np.array([L, L, -L, -L])
    return np.column_stack([t, np.ones(4), x - t * y])


@dataclass(frozen=True)
class WheelMap:
    channel: int  # physical motor channel 1..4 of the MCU
    sign: int  # +1: positive channel voltage / count rolls the logical wheel forward


@dataclass(frozen=True)
class DriverProfile:
    """A validated driver profile (see ``drivers/profiles/paper_robot.yaml`` for the fields)."""

    name: str
    wheels: tuple[WheelMap, WheelMap, WheelMap, WheelMap]  # index k-1: logical wheel k
    gear_ratio: float  # motor revolutions per wheel revolution
    encoder_cpr: float  # encoder counts per motor revolution (quadrature edges)
    u_max: float  # [V] limit of the voltage applied to any motor
    volts_full_scale: float  # [V] voltage at PWM duty 1.0 (the motor supply)
    command: str = "voltage"  # "voltage" (Mode 0) or "duty" (Mode 1) on the bus
    rollers: str = "X"  # "X" (the spec's) or "O" (every roller flipped)
    L: float = 0.09  # [m] half wheelbase, used for rollers: O only
    W: float = 0.10  # [m] half track, used for rollers: O only
    imu_axes: tuple[str, str] = ("+x", "+y")  # body x, body y <- these sensor axes
    imu_z_sign: float = 1.0  # body z = sign * sensor z (gyro)
    description: str = ""
    source: str = ""  # file it was loaded from
    _t_cmd: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]
    _t_meas: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.rollers == "O":
            m_x = _inverse_kinematics_rows(T_X, self.L, self.W)
            m_o = _inverse_kinematics_rows(-T_X, self.L, self.W)
            object.__setattr__(self, "_t_cmd", m_o @ np.linalg.pinv(m_x))
            object.__setattr__(self, "_t_meas", m_x @ np.linalg.pinv(m_o))

    # -- derived -------------------------------------------------------------------------
    @property
    def counts_per_wheel_rev(self) -> float:
        """Encoder counts per revolution of the wheel: ``encoder_cpr * gear_ratio``."""
        return self.encoder_cpr * self.gear_ratio

    @property
    def rad_per_count(self) -> float:
        """Wheel angle per encoder count [rad]."""
        return 2.0 * math.pi / self.counts_per_wheel_rev

    @property
    def channels(self) -> tuple[int, int, int, int]:
        return tuple(w.channel for w in self.wheels)  # type: ignore[return-value]

    @property
    def signs(self) -> np.ndarray:
        return np.array([w.sign for w in self.wheels], dtype=float)

    # -- host side: logical -> physical --------------------------------------------------
    def to_channels(self, u_logical: np.ndarray) -> np.ndarray:
        """Logical wheel voltages [V] -> channel voltages [V], index c-1 = channel c.

        Applies the roller transform (O only), the signs and the wheel order; then limits
        every channel to +-u_max (the motors' limit, whatever the transform did).
        """
        u = np.asarray(u_logical, dtype=float)
        if self._t_cmd is not None:
            u = self._t_cmd @ u
        out = np.zeros(4)
        for k, w in enumerate(self.wheels):
            out[w.channel - 1] = w.sign * u[k]
        return np.clip(out, -self.u_max, self.u_max)

    def from_channels(self, v_channels: np.ndarray) -> np.ndarray:
        """Channel quantities (speeds, angles, counts, voltages) -> logical wheels."""
        v = np.asarray(v_channels, dtype=float)
        out = np.array([w.sign * v[w.channel - 1] for w in self.wheels])
        if self._t_meas is not None:
            out = self._t_meas @ out
        return out

    def volts_to_duty(self, v: np.ndarray) -> np.ndarray:
        """PWM duty for a voltage: ``duty = V / volts_full_scale``, limited to [-1, 1]."""
        return np.clip(np.asarray(v, dtype=float) / self.volts_full_scale, -1.0, 1.0)

    def duty_to_volts(self, d: np.ndarray) -> np.ndarray:
        return np.asarray(d, dtype=float) * self.volts_full_scale

    def imu_to_body(self, gz: float, ax: float, ay: float) -> tuple[float, float, float]:
        """Sensor-axis IMU values -> body frame (gyro z [rad/s], accel x, y [m/s^2])."""
        s = (ax, ay)
        (ix, sx), (iy, sy) = _AXES[self.imu_axes[0]], _AXES[self.imu_axes[1]]
        return self.imu_z_sign * gz, sx * s[ix], sy * s[iy]

    # -- device side (the MCU emulator): physical <- logical -----------------------------
    def channels_to_logical_voltage(self, v_channels: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_channels` (without its limit): what the twin's wheels get.

        For ``rollers: O`` this is ``T_cmd^+`` (the pseudo-inverse on T_cmd's range): the
        emulator then plays an O robot by the linear equivalence described in the module
        docstring.
        """
        v = np.asarray(v_channels, dtype=float)
        u = np.array([w.sign * v[w.channel - 1] for w in self.wheels])
        if self._t_cmd is not None:
            u = np.linalg.pinv(self._t_cmd) @ u
        return u

    def logical_to_channels(self, q_logical: np.ndarray) -> np.ndarray:
        """Logical wheel quantities -> channel quantities (the emulator's encoders)."""
        q = np.asarray(q_logical, dtype=float)
        if self._t_meas is not None:
            q = np.linalg.pinv(self._t_meas) @ q
        out = np.zeros(4)
        for k, w in enumerate(self.wheels):
            out[w.channel - 1] = w.sign * q[k]
        return out

    def body_to_imu(self, gz: float, ax: float, ay: float) -> tuple[float, float, float]:
        """Inverse of :meth:`imu_to_body`."""
        s = [0.0, 0.0]
        for body_val, axis in ((ax, self.imu_axes[0]), (ay, self.imu_axes[1])):
            i, sg = _AXES[axis]
            s[i] = sg * body_val
        return self.imu_z_sign * gz, s[0], s[1]


# -- loading -------------------------------------------------------------------------------
def _fail(src: str, key: str, msg: str) -> ProfileError:
    return ProfileError(f"{src}: {key}: {msg}")


def _number(src: str, key: str, v: Any, *, positive: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _fail(src, key, f"expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise _fail(src, key, f"must be > 0, got {v!r}")
    return float(v)


def _mapping(src: str, key: str, v: Any, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise _fail(src, key, f"expected a mapping, got {type(v).__name__}")
    unknown = set(map(str, v)) - allowed
    if unknown:
        raise _fail(src, key, f"unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return {str(k): val for k, val in v.items()}


def profile_from_dict(data: Any, source: str = "<dict>") -> DriverProfile:
    """Validate a parsed profile; every error names the file, the key and the fix."""
    src = source
    d = _mapping(src, "(top level)", data, _TOP_KEYS)
    for req in ("profile", "name", "wheels", "gear_ratio", "encoder_cpr", "limits"):
        if req not in d:
            raise _fail(src, req, "missing (required)")
    if d["profile"] != PROFILE_FORMAT:
        raise _fail(src, "profile", f"format {d['profile']!r} not supported; this build reads "
                                    f"format {PROFILE_FORMAT}")
    if not isinstance(d["name"], str) or not d["name"]:
        raise _fail(src, "name", "expected a non-empty string")

    wheels_raw = d["wheels"]
    if not isinstance(wheels_raw, dict) or sorted(map(str, wheels_raw)) != ["1", "2", "3", "4"]:
        got = list(wheels_raw) if isinstance(wheels_raw, dict) else wheels_raw
        raise _fail(src, "wheels", "expected exactly the logical wheels 1, 2, 3, 4 (spec "
                                   "section 1: 1 front-right, 2 front-left, 3 rear-left, "
                                   f"4 rear-right), got {got!r}")
    wheels = []
    for k in (1, 2, 3, 4):
        key = f"wheels.{k}"
        w = _mapping(src, key, wheels_raw.get(k, wheels_raw.get(str(k))), {"channel", "sign"})
        if "channel" not in w or "sign" not in w:
            raise _fail(src, key, "needs both 'channel' (1..4) and 'sign' (+1 or -1)")
        ch, sg = w["channel"], w["sign"]
        if isinstance(ch, bool) or ch not in (1, 2, 3, 4):
            raise _fail(src, f"{key}.channel", f"must be a motor channel 1..4, got {ch!r}")
        if isinstance(sg, bool) or sg not in (1, -1):
            raise _fail(src, f"{key}.sign", f"must be +1 or -1, got {sg!r}")
        wheels.append(WheelMap(int(ch), int(sg)))
    chans = [w.channel for w in wheels]
    if len(set(chans)) != 4:
        dup = sorted({c for c in chans if chans.count(c) > 1})
        raise _fail(src, "wheels", f"channel(s) {dup} used by more than one wheel; each "
                                   f"motor channel drives exactly one wheel")

    command = d.get("command", "voltage")
    if command not in ("voltage", "duty"):
        raise _fail(src, "command", f"must be 'voltage' or 'duty', got {command!r}")
    rollers = d.get("rollers", "X")
    if rollers not in ("X", "O"):
        raise _fail(src, "rollers", f"must be 'X' (the spec's layout) or 'O' (every roller "
                                    f"flipped), got {rollers!r}")
    gear = _number(src, "gear_ratio", d["gear_ratio"])
    cpr = _number(src, "encoder_cpr", d["encoder_cpr"])

    pwm = _mapping(src, "pwm", d.get("pwm", {}), {"volts_full_scale"})
    limits = _mapping(src, "limits", d["limits"], {"u_max"})
    if "u_max" not in limits:
        raise _fail(src, "limits.u_max", "missing (required): the voltage limit [V]")
    u_max = _number(src, "limits.u_max", limits["u_max"])
    vfs = _number(src, "pwm.volts_full_scale", pwm.get("volts_full_scale", 12.0))
    if u_max > vfs:
        raise _fail(src, "limits.u_max", f"{u_max} V exceeds pwm.volts_full_scale = {vfs} V "
                                         f"(the most the PWM stage can apply)")
    if u_max > 32.767:
        raise _fail(src, "limits.u_max", f"{u_max} V exceeds the protocol's int16 * 1 mV "
                                         f"range (32.767 V)")

    geom = _mapping(src, "geometry", d.get("geometry", {}), {"L", "W"})
    L = _number(src, "geometry.L", geom.get("L", 0.09))
    W = _number(src, "geometry.W", geom.get("W", 0.10))
    if rollers == "O":
        if "geometry" not in d:
            raise _fail(src, "geometry", "rollers: O needs the robot's geometry {L, W} [m]")
        if abs(W - L) < 1e-3 * (W + L):
            raise _fail(src, "geometry", f"with rollers: O and W == L ({W} m) the wheels "
                                         f"cannot turn the robot; remount the wheels (X)")

    imu = _mapping(src, "imu", d.get("imu", {}), {"x", "y", "z"})
    ix, iy, iz = (str(imu.get("x", "+x")), str(imu.get("y", "+y")), str(imu.get("z", "+z")))
    for key, v in (("imu.x", ix), ("imu.y", iy)):
        if v not in _AXES:
            raise _fail(src, key, f"must be one of {sorted(_AXES)}, got {v!r}")
    if _AXES[ix][0] == _AXES[iy][0]:
        raise _fail(src, "imu", f"x ({ix}) and y ({iy}) must be different sensor axes")
    if iz not in ("+z", "-z"):
        raise _fail(src, "imu.z", f"must be '+z' or '-z', got {iz!r}")
    # a right-handed mount keeps z; a left-handed pairing of x/y with z is a wiring mistake
    det = (_AXES[ix][1] * _AXES[iy][1]) * (1 if _AXES[ix][0] == 0 else -1)
    if det * (1 if iz == "+z" else -1) < 0:
        raise _fail(src, "imu", f"axes x={ix}, y={iy}, z={iz} form a left-handed frame; "
                                f"flip z or one of x, y")

    return DriverProfile(
        name=d["name"], wheels=(wheels[0], wheels[1], wheels[2], wheels[3]), gear_ratio=gear,
        encoder_cpr=cpr,
        u_max=u_max, volts_full_scale=vfs, command=command, rollers=rollers, L=L, W=W,
        imu_axes=(ix, iy), imu_z_sign=1.0 if iz == "+z" else -1.0,
        description=str(d.get("description", "")), source=src)


def resolve_profile_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A path to a YAML file, or the name of a profile in ``drivers/profiles/``."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    return PROFILES_DIR / f"{name_or_path}.yaml"


def load_profile(name_or_path: str | os.PathLike[str]) -> DriverProfile:
    """Load and validate a driver profile (a file path, or a name in drivers/profiles/)."""
    path = resolve_profile_path(name_or_path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        avail = sorted(q.stem for q in PROFILES_DIR.glob("*.yaml"))
        raise ProfileError(f"driver profile {str(name_or_path)!r} not found (looked for {path}); "
                           f"available: {avail}") from None
    try:
        data = safe_load(text)
    except yaml.YAMLError as exc:
        raise ProfileError(f"{path}: not valid YAML: {exc}") from exc
    return profile_from_dict(data, str(path))
