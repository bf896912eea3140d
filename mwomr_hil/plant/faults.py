"""Injected faults of a trial (``plant.faults``): the motors, the command link, the sensors.

A fault is a dict with ``type``, ``start_s`` and, optionally, ``end_s`` (default: to the end of
the trial); it is active on ``[start_s, end_s)`` of trial time. Per type:

===============  ================================  ==============================================
type             keys                              effect while active
===============  ================================  ==============================================
motor_gain       ``factor``, ``wheels`` = all      the torque of those motors is ``factor`` times
                                                   the healthy one: ``Km_k -> factor Km_k`` in
                                                   Eq. (10) (0: a dead motor or an open winding,
                                                   0.5: a demagnetised or slipping one)
supply_sag       ``u_max`` [V]                     the actuator limit drops to ``u_max`` (battery
                                                   sag, a driver's current limit)
command_drop     ``deadman_s`` = 0.1               commands are lost on the link: the motor board
                                                   holds the last command it received for
                                                   ``deadman_s``, then applies 0 V (its watchdog)
command_delay    ``delay_s``                       each command reaches the motors ``delay_s``
                                                   late (a congested link); the previous one is
                                                   held meanwhile
encoder_stuck    ``wheels`` = all                  those encoders stop counting (counts frozen,
                                                   speed 0); the lost counts stay lost
sensor_blackout  ``sensor``: encoders|imu|lidar    that sensor delivers nothing
gyro_bias_step   ``bias`` [rad/s]                  a constant added to the gyro z reading
===============  ================================  ==============================================

Wheels are numbered 1..4 as in spec section 1. The motor and link faults act in the twin
(:class:`ActuatorFaults`, evaluated at the start of each :meth:`Twin.step
<mwomr_hil.plant.twin.Twin.step>`: once per control period for the direct twin, once per
physics step behind the emulated motor board); the sensor faults act on the sensor models'
samples at their stamps (:class:`SensorFaults`). Both are pure functions of trial time and of
the commands and samples that pass through them, so the in-process and the distributed runs
of a faulted trial give the same floats. The controller is not told: a fault is what it has
to cope with.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

#: type -> (required keys, optional keys with defaults); every type also takes start_s, end_s
SCHEMA: dict[str, tuple[tuple[str, ...], dict[str, Any]]] = {
    "motor_gain": (("factor",), {"wheels": (1, 2, 3, 4)}),
    "supply_sag": (("u_max",), {}),
    "command_drop": ((), {"deadman_s": 0.1}),
    "command_delay": (("delay_s",), {}),
    "encoder_stuck": ((), {"wheels": (1, 2, 3, 4)}),
    "sensor_blackout": (("sensor",), {}),
    "gyro_bias_step": (("bias",), {}),
}
#: the types that act in the twin, and those that act on the sensor models
ACTUATOR_TYPES = ("motor_gain", "supply_sag", "command_drop", "command_delay")
SENSOR_TYPES = ("encoder_stuck", "sensor_blackout", "gyro_bias_step")
SENSORS = ("encoders", "imu", "lidar")
#: latest start_s / end_s accepted [s] (a year: far beyond any trial, and exact in int ns)
MAX_TIME_S = 3.2e7
_ZERO4 = (0.0, 0.0, 0.0, 0.0)


class FaultError(ValueError):
    """An invalid fault description: ``key`` is its path (``plant.faults[i].end_s``), the
    message says what is wrong with it."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"{key}: {problem}")
        self.key, self.problem = key, problem


@dataclass(frozen=True)
class Fault:
    """One validated fault; times in integer ns of trial time."""

    index: int  # position in plant.faults
    type: str
    start_ns: int
    end_ns: int | None  # None: to the end of the trial
    wheels: tuple[int, ...] = ()  # 0-based
    value: float = 0.0  # factor | u_max | deadman_s | delay_s | bias, by type
    sensor: str = ""

    def active(self, t_ns: int) -> bool:
        return t_ns >= self.start_ns and (self.end_ns is None or t_ns < self.end_ns)

    def label(self) -> str:
        """``fault1-motor_gain``: the name of the fault's metric window in reports."""
        return f"fault{self.index + 1}-{self.type}"


def _num(d: Mapping[str, Any], key: str, where: str, *, gt: float | None = None,
         ge: float | None = None, le: float | None = None) -> float:
    v = d[key]
    at = f"{where}.{key}"
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise FaultError(at, f"expected a number, got {v!r}")
    try:
        v = float(v)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise FaultError(at, f"must be finite, got {d[key]!r}")
    for bound, ok, op in ((gt, v > (gt or 0.0), ">"), (ge, v >= (ge or 0.0), ">="),
                          (le, v <= (le or 0.0), "<=")):
        if bound is not None and not ok:
            raise FaultError(at, f"must be {op} {bound:g}, got {v:g}")
    return v


def parse_fault(index: int, raw: Mapping[str, Any], where: str = "plant.faults") -> Fault:
    """One ``plant.faults`` entry -> :class:`Fault` (raises :class:`FaultError`)."""
    at = f"{where}[{index}]"
    if not isinstance(raw, Mapping):
        raise FaultError(at, f"expected a mapping with 'type' and 'start_s', got {raw!r}")
    kind = raw.get("type")
    if kind not in SCHEMA:
        raise FaultError(f"{at}.type", f"unknown fault type {kind!r}; choose one of "
                                       f"{', '.join(SCHEMA)}")
    required, optional = SCHEMA[kind]
    known = {"type", "start_s", "end_s", *required, *optional}
    extra = sorted(set(raw) - known)
    if extra:
        raise FaultError(at, f"unknown key(s) {extra} for a {kind} fault; it takes "
                             f"{sorted(known - {'type'})}")
    missing = [k for k in ("start_s", *required) if k not in raw]
    if missing:
        raise FaultError(at, f"a {kind} fault needs {missing}")
    d = {**optional, **raw}
    start = _num(d, "start_s", at, ge=0.0, le=MAX_TIME_S)
    end = None if d.get("end_s") is None else _num(d, "end_s", at, le=MAX_TIME_S)
    if end is not None and end <= start:
        raise FaultError(f"{at}.end_s", f"must be > start_s ({start:g} s), got {end:g}")
    wheels: tuple[int, ...] = ()
    if "wheels" in d:
        w = d["wheels"]
        w = [w] if isinstance(w, int) and not isinstance(w, bool) else list(w)
        if not w or any(isinstance(v, bool) or not isinstance(v, (int, np.integer))
                        or not 1 <= v <= 4 for v in w) or len(set(w)) != len(w):
            raise FaultError(f"{at}.wheels", f"expected distinct wheel numbers 1..4 (spec "
                                             f"section 1), got {d['wheels']!r}")
        wheels = tuple(sorted(int(v) - 1 for v in w))
    value, sensor = 0.0, ""
    if kind == "motor_gain":
        value = _num(d, "factor", at, ge=0.0, le=10.0)  # > 10: no plausible motor
    elif kind == "supply_sag":
        value = _num(d, "u_max", at, gt=0.0)
    elif kind == "command_drop":
        value = _num(d, "deadman_s", at, ge=0.0)
    elif kind == "command_delay":
        value = _num(d, "delay_s", at, gt=0.0)
    elif kind == "gyro_bias_step":
        value = _num(d, "bias", at)
    elif kind == "sensor_blackout":
        sensor = d["sensor"]
        if sensor not in SENSORS:
            raise FaultError(f"{at}.sensor", f"unknown sensor {sensor!r}; choose one of "
                                             f"{', '.join(SENSORS)}")
    return Fault(index, kind, int(round(start * 1e9)),
                 None if end is None else int(round(end * 1e9)), wheels, value, sensor)


def parse_faults(raw: Sequence[Mapping[str, Any]] | None, where: str = "plant.faults"
                 ) -> tuple[Fault, ...]:
    """Every entry of ``plant.faults`` (raises :class:`FaultError` on the first bad one)."""
    if raw is None:
        return ()
    if isinstance(raw, (str, bytes, Mapping)) or not isinstance(raw, Sequence):
        raise FaultError(where, f"expected a list of faults, got {raw!r}")
    return tuple(parse_fault(i, f, where) for i, f in enumerate(raw))


def describe(faults: Sequence[Fault]) -> list[str]:
    """One line per fault, for reports: ``fault1-motor_gain: wheels 2 x 0.5, 20-30 s``."""
    out = []
    for f in faults:
        span = (f"{f.start_ns / 1e9:g}-{f.end_ns / 1e9:g} s" if f.end_ns is not None
                else f"from {f.start_ns / 1e9:g} s")
        what = {"motor_gain": lambda: f"wheels {_wl(f)} torque x {f.value:g}",
                "supply_sag": lambda: f"u_max {f.value:g} V",
                "command_drop": lambda: f"commands lost (hold {f.value:g} s, then 0 V)",
                "command_delay": lambda: f"commands {f.value * 1e3:g} ms late",
                "encoder_stuck": lambda: f"encoders of wheels {_wl(f)} stuck",
                "sensor_blackout": lambda: f"no {f.sensor}",
                "gyro_bias_step": lambda: f"gyro bias {f.value:+g} rad/s"}[f.type]()
        out.append(f"{f.label()}: {what}, {span}")
    return out


def _wl(f: Fault) -> str:
    return ",".join(str(w + 1) for w in f.wheels)


# --------------------------------------------------------------------------- in the twin
class ActuatorFaults:
    """The motor and command-link faults, applied by the twin at the start of each step.

    :meth:`link` is the command link: it takes the command the controller sent at ``t_ns``
    and returns the one the motor board applies (the same object while no link fault is
    active, so a trial without link faults is unchanged bit for bit). :meth:`limit_and_gain`
    gives the actuator limit and the per-wheel torque factors at ``t_ns``.
    """

    def __init__(self, faults: Sequence[Fault]) -> None:
        self.faults = tuple(f for f in faults if f.type in ACTUATOR_TYPES)
        self._drops = [f for f in self.faults if f.type == "command_drop"]
        self._delays = [f for f in self.faults if f.type == "command_delay"]
        self._gains = [f for f in self.faults if f.type == "motor_gain"]
        self._sags = [f for f in self.faults if f.type == "supply_sag"]
        self.reset()

    def __bool__(self) -> bool:
        return bool(self.faults)

    def reset(self) -> None:
        self._rx: Sequence[float] = _ZERO4  # what the motor board last received
        self._rx_t: int | None = None  # [ns] when
        self._queue: deque[tuple[int, Sequence[float]]] = deque()  # delayed commands
        self.n_lost = 0  # commands lost (command_drop)
        self.n_delayed = 0  # commands delivered late (command_delay)
        self.n_zeroed = 0  # steps at 0 V by the board's watchdog during a drop
        self.n_gain = 0  # steps with a motor_gain fault active
        self.n_sag = 0  # steps with a supply_sag fault active

    def link(self, t_ns: int, u_cmd: Sequence[float]) -> Sequence[float]:
        drop = next((f for f in self._drops if f.active(t_ns)), None)
        if drop is not None:
            self._queue.clear()  # in flight: lost too
            self.n_lost += 1
            if self._rx_t is None or t_ns - self._rx_t > drop.value * 1e9:
                self.n_zeroed += 1
                self._rx = _ZERO4  # the watchdog fired: the board holds 0 V from now on
                return _ZERO4
            return self._rx
        delay = max((f.value for f in self._delays if f.active(t_ns)), default=0.0)
        if delay > 0.0:
            self._queue.append((t_ns, u_cmd))
            due = t_ns - int(round(delay * 1e9))
            q = self._queue
            while q and q[0][0] <= due:
                self._rx = q.popleft()[1]
                self._rx_t = t_ns
                self.n_delayed += 1
            return self._rx
        if self._queue:  # the delay ended: what was still in flight arrives now, in order
            self._queue.clear()
        self._rx, self._rx_t = u_cmd, t_ns
        return u_cmd

    def limit_and_gain(self, t_ns: int, u_max: float
                       ) -> tuple[float, tuple[float, float, float, float] | None]:
        """(actuator limit [V], per-wheel torque factors or None when all are 1)."""
        um = u_max
        sag = False
        for f in self._sags:
            if f.active(t_ns):
                sag = True
                um = min(um, f.value)
        self.n_sag += sag
        g = None
        for f in self._gains:
            if f.active(t_ns):
                if g is None:
                    g = [1.0, 1.0, 1.0, 1.0]
                for w in f.wheels:
                    g[w] *= f.value
        self.n_gain += g is not None
        return um, (None if g is None else (g[0], g[1], g[2], g[3]))

    def counters(self) -> dict[str, int]:
        """Per configured fault type: what it did (steps of the twin, commands)."""
        types = {f.type for f in self.faults}
        out: dict[str, int] = {}
        if "command_drop" in types:
            out.update(commands_lost=self.n_lost, watchdog_zero_steps=self.n_zeroed)
        if "command_delay" in types:
            out["commands_delayed"] = self.n_delayed
        if "motor_gain" in types:
            out["motor_gain_steps"] = self.n_gain
        if "supply_sag" in types:
            out["supply_sag_steps"] = self.n_sag
        return out


# -------------------------------------------------------------------------- on the sensors
class SensorFaults:
    """The sensor faults, applied to each sample of the sensor models at its stamp.

    :meth:`apply` returns the sample as the faulty sensor delivers it, or None when the sensor
    delivers nothing. Samples are duck-typed (``t_ns`` plus ``counts``/``omega`` for the
    encoders, ``gyro_z`` for the IMU, ``ranges`` for the lidar): the
    :mod:`mwomr_hil.plant.sensors` dataclasses.
    """

    def __init__(self, faults: Sequence[Fault]) -> None:
        self.faults = tuple(f for f in faults if f.type in SENSOR_TYPES)
        self.reset()

    def __bool__(self) -> bool:
        return bool(self.faults)

    def reset(self) -> None:
        self._last_true: np.ndarray | None = None  # the encoders' true counts, last sample
        self._lost = np.zeros(4, dtype=np.int64)  # counts lost by stuck encoders, per wheel
        self.n_dropped: dict[str, int] = {s: 0 for s in SENSORS}
        self.n_altered: dict[str, int] = {s: 0 for s in SENSORS}

    def apply(self, sensor: str, sample: Any) -> Any:
        t = int(sample.t_ns)
        if sensor == "encoders":  # first: a stuck counter stays stuck behind a dead link
            sample = self._encoders(t, sample)
        for f in self.faults:
            if f.type == "sensor_blackout" and f.sensor == sensor and f.active(t):
                self.n_dropped[sensor] += 1
                return None
        if sensor == "imu":
            bias = sum(f.value for f in self.faults
                       if f.type == "gyro_bias_step" and f.active(t))
            if bias:
                self.n_altered["imu"] += 1
                return replace(sample, gyro_z=float(sample.gyro_z) + bias)
        return sample

    def _encoders(self, t: int, sample: Any) -> Any:
        true = np.asarray(sample.counts, dtype=np.int64)
        prev = self._last_true
        self._last_true = true.copy()
        stuck = [w for f in self.faults if f.type == "encoder_stuck" and f.active(t)
                 for w in f.wheels]
        if stuck and prev is not None:
            for w in set(stuck):
                self._lost[w] += int(true[w] - prev[w])
        if not stuck and not self._lost.any():
            return sample
        self.n_altered["encoders"] += 1
        omega = np.array(sample.omega, dtype=float)
        for w in set(stuck):
            omega[w] = 0.0
        return replace(sample, counts=true - self._lost, omega=omega)

    def counters(self) -> dict[str, int]:
        """Per configured fault: samples dropped or altered, by sensor."""
        out: dict[str, int] = {}
        for f in self.faults:
            if f.type == "sensor_blackout":
                out[f"{f.sensor}_dropped"] = self.n_dropped[f.sensor]
            elif f.type == "encoder_stuck":
                out["encoders_altered"] = self.n_altered["encoders"]
            else:  # gyro_bias_step
                out["imu_altered"] = self.n_altered["imu"]
        return out


def fault_counters(twin: Any, sensors: Any = None) -> dict[str, int]:
    """What the injected faults did in a trial, ``fault.<counter>``: the twin's
    (:meth:`ActuatorFaults.counters`) and the sensor models' (:meth:`SensorFaults.counters`,
    when ``sensors`` has them); {} without faults. The in-process runner puts it in the
    result's meta, the twin node in its status (``counters``), so both runs report the same."""
    out: dict[str, int] = {}
    af = getattr(twin, "faults", None)
    if af:
        out.update(af.counters())
    sf = getattr(sensors, "faults", None)
    if sf:
        out.update(sf.counters())
    return {f"fault.{k}": int(v) for k, v in out.items()}
