"""Per-wheel disturbance torques delta(t) [N m] of Eq. (10), ``J w' + b w + delta = Km u``.

A disturbance is a sum of components, each a dict (``PlantSpec.disturbances``):

===========  ==============================================  =====================================
type         keys (per-wheel keys: scalar or 4-vector)        value
===========  ==============================================  =====================================
constant     ``value``                                        ``value``
sinusoid     ``amplitude``, ``frequency_hz``, ``phase`` = 0   ``a sin(2 pi f t + phase)``
square       ``amplitude``, ``frequency_hz``, ``duty`` = 0.5, ``+a`` for the first ``duty`` of each
             ``phase`` = 0                                    period, ``-a`` for the rest
bump         ``amplitude``, ``start_s``, ``duration_s``,      ``a`` on ``[start, start+duration)``
             ``shape`` = "rect" | "half_sine"                 (``half_sine``: ``a sin(pi tau/dur)``)
random       ``bound``, ``hold_s``, ``seed`` (optional)       uniform in ``[-bound, bound]``, held
                                                              constant over ``[n hold, (n+1) hold)``
===========  ==============================================  =====================================

Every component also takes ``wheels: [1, 2]`` (1-based, spec section 1 numbering) to act on
some wheels only. Positive delta opposes positive wheel speed (it sits beside ``b w`` in (10)).

The disturbance is a pure function of time (the random component hashes the hold-interval
index with its seed, no generator state), so the twin can evaluate it in advance on its whole
integration grid, vectorised, and two runs of the same trial give identical floats.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.params import PAPER, RobotParams

#: component type -> (required keys, optional keys with defaults)
_SCHEMA: dict[str, tuple[tuple[str, ...], dict[str, Any]]] = {
    "constant": (("value",), {}),
    "sinusoid": (("amplitude", "frequency_hz"), {"phase": 0.0}),
    "square": (("amplitude", "frequency_hz"), {"duty": 0.5, "phase": 0.0}),
    "bump": (("amplitude", "start_s", "duration_s"), {"shape": "rect"}),
    "random": (("bound", "hold_s"), {"seed": None}),
}
_COMMON_OPTIONAL = ("type", "wheels")
_NON_NUMERIC = ("type", "wheels", "shape", "seed")
_BUMP_SHAPES = ("rect", "half_sine")



def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on uint64 arrays (wrap-around arithmetic), a counter-based hash."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


_M64 = 0xFFFFFFFFFFFFFFFF


def _splitmix64_int(z: int) -> int:
    """:func:`_splitmix64` of one value on Python ints (the same uint64 arithmetic, bit for
    bit): a few integer operations where the array version pays numpy's per-call overhead."""
    z = (z + 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def _u64(v: int) -> np.ndarray:
    return np.array([v & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64)


@dataclass(frozen=True)
class _Component:
    index: int
    type: str
    mask: np.ndarray  # (4,) float 0/1: wheels it acts on
    p: dict[str, np.ndarray]  # per-wheel numeric parameters, each (4,)
    shape: str = "rect"
    seed: int = 0

    def __post_init__(self) -> None:
        # the same parameters on every wheel (the usual case): evaluate one column and
        # broadcast it, the same floats for a quarter of the work (the random component's
        # key differs per wheel: it reduces its hashing to one row per hold interval instead)
        if all(bool(np.all(v == v[0])) for v in self.p.values()):
            object.__setattr__(self, "_p1", {k: v[:1] for k, v in self.p.items()})
        if self.type == "random":  # the per-wheel hash keys: constant, computed once
            key = _splitmix64(_splitmix64(_u64(self.seed)) ^ np.arange(4, dtype=np.uint64))
            object.__setattr__(self, "_key", key)
            object.__setattr__(self, "_key_int", [int(k) for k in key])

    def torque(self, t: np.ndarray) -> np.ndarray:
        """Component value at times t [s], shape (len(t), 4) [N m]."""
        p1 = self.__dict__.get("_p1")
        if p1 is not None and self.type != "random":
            return self._torque(t, p1) * self.mask  # (N, 1) * (4,)
        return self._torque(t, self.p) * self.mask

    def _torque(self, t: np.ndarray, p: dict[str, np.ndarray]) -> np.ndarray:
        """The value before the wheel mask, (N, 4), or (N, 1) for parameters of shape (1,)."""
        tt = t[:, None]
        if self.type == "constant":
            out = np.broadcast_to(p["value"], (t.shape[0], p["value"].shape[0])).copy()
        elif self.type == "sinusoid":
            out = p["amplitude"] * np.sin(2.0 * math.pi * p["frequency_hz"] * tt + p["phase"])
        elif self.type == "square":
            cyc = p["frequency_hz"] * tt + p["phase"] / (2.0 * math.pi)
            frac = cyc - np.floor(cyc)
            out = np.where(frac < p["duty"], p["amplitude"], -p["amplitude"])
        elif self.type == "bump":
            tau = tt - p["start_s"]
            on = (tau >= 0.0) & (tau < p["duration_s"])
            if self.shape == "rect":
                out = np.where(on, p["amplitude"], 0.0)
            else:  # half_sine: smooth bump, zero at both ends
                dur = np.where(p["duration_s"] > 0.0, p["duration_s"], 1.0)
                out = np.where(on, p["amplitude"] * np.sin(math.pi * tau / dur), 0.0)
        else:  # random: uniform in [-bound, bound], constant per hold interval
            p1 = self.__dict__.get("_p1")
            if p1 is not None:  # one hold_s: hash each interval of t once
                n1 = np.floor(tt / p1["hold_s"]).astype(np.int64)
                if n1.shape[0] == 1:  # one time (the twin's accel, Eq. 8): nothing to share
                    return self._random(n1.view(np.uint64), p)
                n1, inv = np.unique(n1, return_inverse=True)
                return self._random(n1[:, None].view(np.uint64), p)[inv.reshape(-1)]
            n = np.floor(tt / p["hold_s"]).astype(np.int64).view(np.uint64)  # (N, 4)
            out = self._random(n, p)
        return out

    def _random(self, n: np.ndarray, p: dict[str, np.ndarray]) -> np.ndarray:
        """The random component's value in the hold intervals n (uint64, (M, 4) or (M, 1))."""
        if n.shape[0] == 1:  # one time (the twin's accel, Eq. 8): on ints, the same bits
            row = n[0].tolist()
            ns = row * 4 if len(row) == 1 else row
            sm = _splitmix64_int
            bound = p["bound"].tolist()
            bound = bound * 4 if len(bound) == 1 else bound
            vals = [b * (2.0 * (float(sm(sm(k ^ m) ^ m) >> 11) * (1.0 / 9007199254740992.0))
                         - 1.0) for k, m, b in zip(self.__dict__["_key_int"], ns, bound)]
            return np.array([vals])
        key = self.__dict__["_key"]
        hsh = _splitmix64(_splitmix64(key[None, :] ^ n) ^ n)
        unit = (hsh >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)  # [0,1)
        return p["bound"] * (2.0 * unit - 1.0)  # type: ignore[no-any-return]

    def bound(self) -> np.ndarray:
        """max_t |component| per wheel [N m]."""
        key = {"constant": "value", "random": "bound"}.get(self.type, "amplitude")
        return np.abs(self.p[key]) * self.mask


def _per_wheel(idx: int, key: str, v: Any) -> np.ndarray:
    where = f"plant.disturbances[{idx}].{key}"
    if isinstance(v, bool):
        raise ValueError(f"{where} = {v!r}: expected a number or a list of 4 numbers")
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"{where} = {v!r}: expected a number or a list of 4 numbers (one per wheel)") from None
    if arr.ndim == 0:
        arr = np.full(4, float(arr))
    if arr.shape != (4,):
        raise ValueError(f"{where} = {v!r}: expected a number or a list of exactly 4 numbers "
                         f"(wheels 1..4), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where} = {v!r}: values must be finite")
    return arr


def _parse(idx: int, comp: Mapping[str, Any], default_seed: int) -> _Component:
    if not isinstance(comp, Mapping):
        raise ValueError(f"plant.disturbances[{idx}] = {comp!r}: expected a mapping such as "
                         f"{{type: sinusoid, amplitude: 0.05, frequency_hz: 0.5}}")
    kind = comp.get("type")
    if kind not in _SCHEMA:
        raise ValueError(f"plant.disturbances[{idx}].type = {kind!r}: choose one of "
                         f"{sorted(_SCHEMA)}")
    required, optional = _SCHEMA[kind]
    allowed = set(required) | set(optional) | set(_COMMON_OPTIONAL)
    for k in comp:
        if k not in allowed:
            raise ValueError(f"plant.disturbances[{idx}]: unknown key {k!r} for type {kind!r}; "
                             f"allowed keys: {sorted(allowed)}")
    for k in required:
        if k not in comp:
            raise ValueError(f"plant.disturbances[{idx}]: type {kind!r} needs key {k!r} "
                             f"(required: {list(required)})")
    vals = {**optional, **{k: v for k, v in comp.items() if k not in ("type",)}}

    mask = np.ones(4)
    if "wheels" in comp:
        w = comp["wheels"]
        if (not isinstance(w, Iterable) or isinstance(w, (str, bytes))
                or not all(isinstance(i, int) and not isinstance(i, bool) for i in w)):
            raise ValueError(f"plant.disturbances[{idx}].wheels = {w!r}: expected a list of "
                             f"wheel numbers 1..4, e.g. [1, 2]")
        w = list(w)
        if not w or any(i < 1 or i > 4 for i in w) or len(set(w)) != len(w):
            raise ValueError(f"plant.disturbances[{idx}].wheels = {w!r}: expected distinct "
                             f"wheel numbers in 1..4 (1 front-right, 2 front-left, 3 rear-left, "
                             f"4 rear-right)")
        mask = np.zeros(4)
        mask[[i - 1 for i in w]] = 1.0

    p = {k: _per_wheel(idx, k, v) for k, v in vals.items() if k not in _NON_NUMERIC}

    def check(key: str, ok: np.ndarray, what: str) -> None:
        if not np.all(ok):
            raise ValueError(f"plant.disturbances[{idx}].{key} = {comp[key]!r}: must be {what}")

    if "frequency_hz" in p:
        check("frequency_hz", p["frequency_hz"] >= 0.0, ">= 0 [Hz]")
    if "duty" in p and "duty" in comp:
        check("duty", (p["duty"] >= 0.0) & (p["duty"] <= 1.0), "in [0, 1]")
    if "duration_s" in p:
        check("duration_s", p["duration_s"] >= 0.0, ">= 0 [s]")
    if "hold_s" in p:
        check("hold_s", p["hold_s"] > 0.0, "> 0 [s]")
    if "bound" in p:
        check("bound", p["bound"] >= 0.0, ">= 0 [N m]")
    shape = vals.get("shape", "rect")
    if kind == "bump" and shape not in _BUMP_SHAPES:
        raise ValueError(f"plant.disturbances[{idx}].shape = {shape!r}: choose one of "
                         f"{list(_BUMP_SHAPES)}")
    seed = vals.get("seed")
    if seed is None:
        # derived from the plant seed and the component index: reproducible, distinct per component
        seed = int(_splitmix64(_u64(default_seed) ^ _splitmix64(_u64(idx)))[0])
    elif not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"plant.disturbances[{idx}].seed = {seed!r}: expected an integer")
    return _Component(index=idx, type=kind, mask=mask, p=p, shape=shape, seed=int(seed))


class Disturbance:
    """Sum of disturbance components; ``torque(t)`` gives delta(t) of Eq. (10) [N m].

    Parameters
    ----------
    components
        Component dicts (see the module docstring), e.g. ``PlantSpec.disturbances``.
    seed
        Default seed for ``random`` components without their own (``PlantSpec.seed``).

    Raises
    ------
    ValueError
        Naming the component index and key, on any malformed component.
    """

    def __init__(self, components: Iterable[Mapping[str, Any]] = (), seed: int = 0) -> None:
        if isinstance(components, Mapping):
            raise ValueError("plant.disturbances: expected a list of components, got a single "
                             "mapping; wrap it in a list")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ValueError(f"plant.seed = {seed!r}: expected an integer")
        self.specs: tuple[dict[str, Any], ...] = tuple(dict(c) if isinstance(c, Mapping) else c
                                                        for c in components)
        self.seed = seed
        self._components = [_parse(i, c, seed) for i, c in enumerate(self.specs)]

    @classmethod
    def from_spec(cls, plant_spec: Any) -> "Disturbance":
        """From a :class:`mwomr_hil.experiment.spec.PlantSpec` (its ``disturbances``, ``seed``)."""
        return cls(plant_spec.disturbances, seed=plant_spec.seed)

    @property
    def is_zero(self) -> bool:
        """True when delta(t) = 0 for all t (no components, or all with zero size)."""
        return not np.any(self.bound() > 0.0)

    def torque(self, t: np.ndarray | float) -> np.ndarray:
        """delta(t) of Eq. (10) at times ``t`` [s]: array of shape (len(t), 4) [N m].

        A scalar ``t`` gives shape (4,).
        """
        ta = np.asarray(t, dtype=float)
        scalar = ta.ndim == 0
        ta = ta.reshape(-1)
        out = np.zeros((ta.shape[0], 4))
        for c in self._components:
            out += c.torque(ta)
        return out[0] if scalar else out

    def bound(self) -> np.ndarray:
        """An upper bound of ``max_t |delta_k(t)|`` per wheel [N m] (shape (4,)).

        Sum of the components' peak magnitudes (triangle inequality): exact for a single
        component, possibly conservative for several. For reports on assumption (21).
        """
        out = np.zeros(4)
        for c in self._components:
            out += c.bound()
        return out

    def D_bound(self, robot: RobotParams = PAPER) -> np.ndarray:
        """Upper bound of ``|D_i|`` for ``D = h(phi) delta`` (Eq. 20), over all phi [shape (3,)].

        ``|D1|, |D2| <= sqrt(2) sqrt((B1+B3)^2 + (B2+B4)^2)`` (max over phi of
        ``-s A + c B`` is ``sqrt(A^2 + B^2)``), ``|D3| <= (B1+B2+B3+B4)/(L+W)``, with B = bound().
        Only the external torques: the lumped d of (13) adds ``dJ w' + db w``.
        """
        b = self.bound()
        xy = math.sqrt(2.0) * math.hypot(b[0] + b[2], b[1] + b[3])
        return np.array([xy, xy, float(b.sum()) / robot.LW])

    def describe(self) -> dict[str, Any]:
        return {"components": [dict(c) for c in self.specs], "seed": self.seed,
                "bound": self.bound().tolist()}

    def __repr__(self) -> str:
        return f"Disturbance({list(self.specs)!r}, seed={self.seed})"
