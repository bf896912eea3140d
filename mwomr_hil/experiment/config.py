"""Experiment YAML -> :class:`~mwomr_hil.experiment.spec.ExperimentSpec`, with strict validation.

The file is parsed to PyYAML's *node* tree (``yaml.compose``), whose marks carry line and
column, and walked against the declarative schema at the bottom of this module. Every problem
is collected (not just the first) and raised together as one :class:`ConfigError`, each line
reading like::

    experiments/x.yaml:12:5: trajectory.perod_s: unknown key (did you mean 'period_s'?)

The tables :data:`CONTROLLER_PARAMS`, :data:`CONTROLLER_OPTIONS`, :data:`PARAM_SCHEMA`,
:data:`OPTION_SCHEMA`, :data:`TRAJECTORY_FIELDS` and :data:`DISTURBANCE_FIELDS` are the
extension points: a new controller parameter, option, trajectory or disturbance is one entry.

The free mappings ``plant.sensors``, ``estimator`` and ``plant.bridge`` are checked by their
consumers' own validators (:func:`_check_subsections`), which return ``key.path: what``
lines; the load puts each at the line of the key it names.

After the structural checks, the controllers' own checker
``mwomr_hil.control.check_params(name, params)`` (when present) validates parameter values
and returns warnings (e.g. the paper's p/q < a/b violation, spec section 6.1); those are kept
in ``ExperimentSpec.warnings`` and ``TrialSpec.warnings``.

YAML shape (all keys but ``name``, ``trajectory`` and ``controllers`` optional)::

    name: paper-lemniscate
    description: free text
    paper_table: 2                    # compare with the paper's Table 2 (or 3) in the report
    robot: {params: paper, Km: 0.8}   # a preset plus explicit R, L, W, J0, b0, Km, u_max
    trajectory: {type: lemniscate, size_m: 1.0, period_s: 40, phase: 0, center: [0, 0],
                 heading: {offset: 0, amplitude: 0.3}, start_offset: [0.05, -0.05, 0.0]}
                                      # or circle, line, hold, or {type: waypoints, points:
                                      # [[0, 0, 0], [1, 0, 1.57]], duration_s: 20}
                                      # (docs/trajectories.md)
    controllers: [csmc, {name: bfanftsmc, params: {eps: 0.02}, options: {linear_zone: true},
                         label: BF+fixes}]
    control_rate_hz: 100              # [Hz]
    physics_rate_hz: 1000             # [Hz], an integer multiple of control_rate_hz
    duration_s: 60                    # [s]
    mode: lockstep                    # or realtime
    nodes: managed                    # or external
    feedback: estimate                # or truth
    plant: {type: twin, via: direct, mismatch: {J_scale: 1.1, b_scale: [1, 1.1, 0.9, 1],
            Km_scale: 0.95}, disturbances: [{type: sinusoid, amplitude: 0.02,
            frequency_hz: 0.5}], u_max: 7, seed: 1, initial_omega: 0, sensors: {}, bridge: {},
            faults: [{type: motor_gain, wheels: [2], factor: 0.3, start_s: 20, end_s: 25}]}
                                      # faults: docs/faults.md
    estimator: {}                     # type: a name in the estimator registry (default ekf),
                                      # other keys checked by that estimator
    windows: [{name: steady, start_s: 20, end_s: null}]
    pass: {after_s: 20, maxe: {x: 0.03, y: 0.03, theta: 0.14}, rmse: {x: 0.01}}
    timeouts: {lockstep_s: 2.0, deadman_s: 0.1, startup_s: 20, stall_s: 10}
    seeds: [1, 2, 3]                  # repeat every controller once per plant seed: trials
                                      # csmc-s1, ...; the report adds mean +- std and
                                      # paired differences (mwomr_hil.experiment.repeats)
    robot_id: mwomr0
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from ..control import CONTROLLER_OPTIONS as _CONTROL_OPTIONS
from ..control import CONTROLLER_PARAMS as _CONTROL_PARAMS
from ..control import ParamError, check_params
from ..hints import did_you_mean
from ..model.params import PAPER, RobotParams
from ..trajectory.base import TRAJECTORIES, TrajectoryError, make_trajectory
from ..yaml12 import Loader
from .spec import ControllerSpec, ExperimentSpec, Gates, MetricWindow, PlantSpec, TrialSpec

__all__ = ["ConfigError", "load_experiment", "parse_experiment", "CONTROLLER_PARAMS",
           "CONTROLLER_OPTIONS", "PARAM_SCHEMA", "OPTION_SCHEMA", "TRAJECTORY_FIELDS",
           "DISTURBANCE_FIELDS", "ROBOT_PRESETS", "slug"]


class ConfigError(ValueError):
    """An experiment file is invalid. ``errors`` holds one ``file:line:col: key: what`` per
    problem; ``str()`` joins them, one per line."""

    def __init__(self, errors: list[str]) -> None:
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


# --------------------------------------------------------------------------------------------
# Walking context
# --------------------------------------------------------------------------------------------

_T = "tag:yaml.org,2002:"
_TAG_NAMES = {_T + "str": "a string", _T + "int": "an integer", _T + "float": "a number",
              _T + "bool": "a boolean", _T + "null": "null (empty)", _T + "seq": "a list",
              _T + "map": "a mapping", _T + "timestamp": "a date"}


def _what(node: Node) -> str:
    if isinstance(node, ScalarNode):
        name = _TAG_NAMES.get(node.tag, node.tag)
        return name if node.tag == _T + "null" else f"{name} ({node.value!r})"
    return _TAG_NAMES.get(node.tag, "a list" if isinstance(node, SequenceNode) else "a mapping")


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


class _Ctx:
    def __init__(self, source: str) -> None:
        self.source = source
        self.errors: list[tuple[int, int, str]] = []
        self.nodes: dict[str, Node] = {}  # dotted path -> value node (for later checks)
        self.keys: dict[str, Node] = {}  # dotted path -> key node, inside free mappings
        self.constructor = yaml.constructor.SafeConstructor()
        #: [s] ``run --duration``: what starts at or after this new end is left out, with a
        #: note (``notes``), instead of being an error of the file
        self.duration_override: float | None = None
        self.notes: list[str] = []
        self.skip_windows: set[int] = set()

    def past_end(self, what: str, start: float) -> bool:
        """Under ``--duration``: note that ``what`` (starting at ``start`` s) is left out;
        True if so (the caller skips it), False without an override (the caller errs)."""
        d = self.duration_override
        if d is None:
            return False
        self.notes.append(f"--duration {_fmt(d)}: {what} starts at {_fmt(start)} s, at or "
                          f"after the new end: left out of this run")
        return True

    def err(self, node: Node | None, path: str, msg: str) -> None:
        line, col = (node.start_mark.line + 1, node.start_mark.column + 1) if node else (1, 1)
        self.errors.append((line, col, f"{path or '<top>'}: {msg}"))

    def err_at(self, path: str, msg: str) -> None:
        self.err(self.nodes.get(path), path, msg)

    def report(self, errors: list[str]) -> None:
        """A consumer's errors (``key.path: what``, e.g. the sensor models' or the bridge's
        validator) at the line of the key they name (its key for an unknown key, else its
        value), or of its nearest ancestor in the file; repeats are dropped."""
        for e in dict.fromkeys(errors):
            path, _, what = e.partition(": ")
            node = self.keys.get(path) if what.startswith("unknown key") else None
            near = path
            while node is None and near:
                node = self.nodes.get(near)
                near = near[:near.rindex("[")] if near.endswith("]") else near.rpartition(".")[0]
            self.err(node, path, what)

    def messages(self) -> list[str]:
        return [f"{self.source}:{ln}:{col}: {m}" for ln, col, m in sorted(self.errors,
                                                                         key=lambda e: e[:2])]

    def value(self, node: Node) -> Any:
        return self.constructor.construct_object(node, deep=True)


class _Invalid:
    def __repr__(self) -> str:
        return "<invalid>"


INVALID = _Invalid()


# --------------------------------------------------------------------------------------------
# Schema primitives
# --------------------------------------------------------------------------------------------

class Schema:
    """A node validator: ``check(ctx, node, path)`` returns the Python value (or INVALID)
    and records problems in ``ctx``."""

    nullable: bool = False
    doc: str = ""

    def check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        ctx.nodes[path] = node
        if self.nullable and isinstance(node, ScalarNode) and node.tag == _T + "null":
            return None
        return self._check(ctx, node, path)

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:  # pragma: no cover
        raise NotImplementedError


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass
class Num(Schema):
    """A finite number (an int is accepted where a float is expected; ``1e-3``, which YAML 1.1
    reads as a string, is accepted too). Bounds: ``gt``, ``ge``, ``lt``, ``le``."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    integer: bool = False
    nonzero: bool = False
    nullable: bool = False
    unit: str = ""
    hint: str = ""  # e.g. "(one value for all axes)"

    def expected(self) -> str:
        return ("an integer" if self.integer else "a number") + (
            f" {self.hint}" if self.hint else "")

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        if not isinstance(node, ScalarNode):
            ctx.err(node, path, f"expected {self.expected()}, got {_what(node)}")
            return INVALID
        v: Any
        if node.tag in (_T + "int", _T + "float"):
            v = ctx.value(node)
        elif node.tag == _T + "str" and not node.style:
            try:
                v = float(node.value)
            except ValueError:
                ctx.err(node, path, f"expected {self.expected()}, got {_what(node)}")
                return INVALID
        else:
            ctx.err(node, path, f"expected {self.expected()}, got {_what(node)}")
            return INVALID
        if isinstance(v, float) and not math.isfinite(v):
            ctx.err(node, path, f"must be finite, got {node.value}")
            return INVALID
        if self.integer:
            if isinstance(v, float) and not v.is_integer():
                ctx.err(node, path, f"expected an integer, got {node.value}")
                return INVALID
            v = int(v)
        else:
            v = float(v)
        u = f" [{self.unit}]" if self.unit else ""
        for bound, ok, op in ((self.gt, lambda b: v > b, ">"), (self.ge, lambda b: v >= b, ">="),
                              (self.lt, lambda b: v < b, "<"), (self.le, lambda b: v <= b, "<=")):
            if bound is not None and not ok(bound):
                ctx.err(node, path, f"must be {op} {_fmt(bound)}{u}, got {_fmt(v)}")
                return INVALID
        if self.nonzero and v == 0:
            ctx.err(node, path, "must not be 0")
            return INVALID
        return v


@dataclass
class Str(Schema):
    choices: tuple[str, ...] | None = None
    pattern: str | None = None  # full match
    pattern_doc: str = ""
    nullable: bool = False

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        if not (isinstance(node, ScalarNode) and node.tag == _T + "str"):
            hint = f"; choose one of {', '.join(self.choices)}" if self.choices else ""
            if isinstance(node, ScalarNode) and node.tag in (_T + "int", _T + "float"):
                hint += f" (to use it as a name, quote it: '{node.value}')"
            ctx.err(node, path, f"expected a string, got {_what(node)}{hint}")
            return INVALID
        v = node.value
        if self.choices is not None and v not in self.choices:
            ctx.err(node, path, f"unknown value {v!r}{did_you_mean(v, self.choices)}; "
                                f"choose one of {', '.join(self.choices)}")
            return INVALID
        if self.pattern is not None and not re.fullmatch(self.pattern, v):
            ctx.err(node, path, f"invalid value {v!r}: {self.pattern_doc or self.pattern}")
            return INVALID
        return v


@dataclass
class Bool(Schema):
    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        if not (isinstance(node, ScalarNode) and node.tag == _T + "bool"):
            ctx.err(node, path, f"expected true or false, got {_what(node)}")
            return INVALID
        return bool(ctx.value(node))


@dataclass
class Vec(Schema):
    """A list of exactly ``n`` items; with ``broadcast`` a single scalar is also accepted
    (kept as a scalar, or repeated ``n`` times when ``expand``)."""

    n: int
    item: Schema = field(default_factory=Num)
    broadcast: bool = False
    expand: bool = False
    what: str = ""  # e.g. "per axis (x, y, theta)"

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        what = f" {self.what}" if self.what else ""
        if isinstance(node, SequenceNode):
            if len(node.value) != self.n:
                alt = " (or one number for all)" if self.broadcast else ""
                ctx.err(node, path, f"expected a list of {self.n} values{what}{alt}, "
                                    f"got {len(node.value)}")
                return INVALID
            out = [self.item.check(ctx, n, _join(path, i)) for i, n in enumerate(node.value)]
            return INVALID if INVALID in out else tuple(out)
        if self.broadcast and isinstance(node, ScalarNode):
            v = self.item.check(ctx, node, path)
            if v is INVALID:
                return INVALID
            return (v,) * self.n if self.expand else v
        alt = "a scalar or " if self.broadcast else ""
        ctx.err(node, path, f"expected {alt}a list of {self.n} values{what}, got {_what(node)}")
        return INVALID


@dataclass
class Seq(Schema):
    item: Schema
    min_len: int = 0

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        if not isinstance(node, SequenceNode):
            ctx.err(node, path, f"expected a list, got {_what(node)}")
            return INVALID
        if len(node.value) < self.min_len:
            ctx.err(node, path, f"expected at least {self.min_len} entr"
                                f"{'y' if self.min_len == 1 else 'ies'}, got {len(node.value)}")
            return INVALID
        return [self.item.check(ctx, n, _join(path, i)) for i, n in enumerate(node.value)]


def _register(ctx: _Ctx, node: Node, path: str, seen: set[int]) -> None:
    """Record the key and value nodes inside a free mapping (so that its consumer's errors
    get their lines) and report its duplicate keys; a node reached again through an alias
    is not walked again."""
    if id(node) in seen:
        return
    seen.add(id(node))
    if isinstance(node, MappingNode):
        for key, (knode, vnode) in _mapping_pairs(ctx, node, path).items():
            sub = _join(path, key)
            ctx.keys[sub], ctx.nodes[sub] = knode, vnode
            _register(ctx, vnode, sub, seen)
    elif isinstance(node, SequenceNode):
        for i, item in enumerate(node.value):
            ctx.nodes[_join(path, i)] = item
            _register(ctx, item, _join(path, i), seen)


@dataclass
class AnyMap(Schema):
    """A free-form mapping, validated by whoever consumes it (sensors, estimator, bridge: see
    :func:`_check_subsections`); the lines of its keys are recorded for their errors."""

    nullable: bool = True

    def check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        v = super().check(ctx, node, path)
        return {} if v is None else v

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        if not isinstance(node, MappingNode):
            ctx.err(node, path, f"expected a mapping, got {_what(node)}")
            return INVALID
        _register(ctx, node, path, set())
        try:
            return dict(ctx.value(node))
        except yaml.YAMLError as exc:
            ctx.err(node, path, f"cannot read mapping: {exc}")
            return INVALID


def _mapping_pairs(ctx: _Ctx, node: MappingNode, path: str) -> dict[str, tuple[Node, Node]]:
    """Key -> (key node, value node), with '<<' merges applied and duplicates reported."""
    seen: dict[str, Node] = {}
    for k, _v in node.value:
        if k.tag == _T + "merge":
            continue
        if not (isinstance(k, ScalarNode) and k.tag == _T + "str"):
            ctx.err(k, path, f"keys must be strings, got {_what(k)}")
            continue
        if k.value in seen:
            ctx.err(k, _join(path, k.value),
                    f"duplicate key (first given at line {seen[k.value].start_mark.line + 1})")
        seen[k.value] = k
    try:
        ctx.constructor.flatten_mapping(node)
    except yaml.YAMLError as exc:
        ctx.err(node, path, f"bad '<<' merge: {exc}")
    out: dict[str, tuple[Node, Node]] = {}
    for k, v in node.value:
        if isinstance(k, ScalarNode) and k.tag == _T + "str":
            out[k.value] = (k, v)  # later wins (own keys come after merged ones)
    return out


@dataclass
class Map(Schema):
    fields: dict[str, Schema]
    required: tuple[str, ...] = ()
    nullable: bool = False
    context: str = ""  # e.g. "for csmc", used in the unknown-key message
    also: dict[str, str] = field(default_factory=dict)  # unknown key -> extra hint

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        if not isinstance(node, MappingNode):
            ctx.err(node, path, f"expected a mapping, got {_what(node)}")
            return INVALID
        pairs = _mapping_pairs(ctx, node, path)
        out: dict[str, Any] = {}
        for key, (knode, vnode) in pairs.items():
            sub = _join(path, key)
            schema = self.fields.get(key)
            if schema is None:
                ctx.nodes[sub] = knode
                where = f" {self.context}" if self.context else ""
                allowed = f"; allowed: {', '.join(sorted(self.fields))}" if self.fields else \
                    "; this section takes no keys"
                extra = f" ({self.also[key]})" if key in self.also else ""
                ctx.err(knode, sub, f"unknown key{where}{extra}{did_you_mean(key, self.fields)}"
                                    f"{allowed}")
                continue
            out[key] = schema.check(ctx, vnode, sub)
        for key in self.required:
            if key not in pairs:
                ctx.err(node, _join(path, key), "missing required key")
        return out


@dataclass
class Tagged(Schema):
    """A mapping whose ``type`` key selects the allowed set of other keys."""

    variants: dict[str, dict[str, Schema]]
    common: dict[str, Schema] = field(default_factory=dict)
    required: dict[str, tuple[str, ...]] = field(default_factory=dict)
    tag: str = "type"
    kind: str = ""  # "trajectory", "disturbance" (for messages)

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        if not isinstance(node, MappingNode):
            ctx.err(node, path, f"expected a mapping with a {self.tag!r} key, got {_what(node)}")
            return INVALID
        pairs = _mapping_pairs(ctx, node, path)
        if self.tag not in pairs:
            ctx.err(node, _join(path, self.tag), f"missing required key; choose one of "
                                                 f"{', '.join(self.variants)}")
            return INVALID
        kind = Str(choices=tuple(self.variants)).check(ctx, pairs[self.tag][1],
                                                       _join(path, self.tag))
        if kind is INVALID:
            return INVALID
        fields = {self.tag: Str(), **self.common, **self.variants[kind]}
        return Map(fields, required=self.required.get(kind, ()),
                   context=f"for {self.kind} type {kind!r}").check(ctx, node, path)


# --------------------------------------------------------------------------------------------
# The schema (the extension tables)
# --------------------------------------------------------------------------------------------

CONTROLLERS = ("csmc", "ntsmc", "nftsmc", "bfanftsmc", "mbfanftsmc")

#: parameters each controller takes (spec sections 5.1-5.4), and the spec section 8 fixes it
#: can enable: one table, owned by the controllers (mwomr_hil.control.params); add a
#: parameter there and it is accepted here (as a scalar or per-axis number unless
#: PARAM_SCHEMA says otherwise).
CONTROLLER_PARAMS: dict[str, frozenset[str]] = {k: frozenset(v)
                                                for k, v in _CONTROL_PARAMS.items()}
CONTROLLER_OPTIONS: dict[str, frozenset[str]] = {k: frozenset(v)
                                                 for k, v in _CONTROL_OPTIONS.items()}

_PER_AXIS = "per axis (x, y, theta)"


def _axis(**bounds: float) -> Vec:
    return Vec(3, Num(**bounds), broadcast=True, what=_PER_AXIS)


_ONE = "(one value for all axes)"

#: value schema of every controller parameter: a scalar or a list of 3 (x, y, theta).
PARAM_SCHEMA: dict[str, Schema] = {
    "alpha": _axis(gt=0), "beta": _axis(gt=0),  # (23)
    # exponents of (23): scalars (the same on every axis); odd integers, checked by
    # mwomr_hil.control.check_params
    "a": Num(gt=0, integer=True, hint=_ONE), "b": Num(gt=0, integer=True, hint=_ONE),
    "p": Num(gt=0, integer=True, hint=_ONE), "q": Num(gt=0, integer=True, hint=_ONE),
    "rho": _axis(ge=0), "sigma": _axis(ge=0),  # (31)
    "eps": _axis(gt=0),  # (32) [m, m, rad]
    "k_bar": _axis(gt=0),  # (70)-(72)
    "lam": _axis(gt=0),  # CSMC surface s = edot + lam e [1/s]
    "K": _axis(ge=0),  # fixed switching gain of the baselines
}

#: value schema of every option (spec section 8).
OPTION_SCHEMA: dict[str, Schema] = {
    "linear_zone": Bool(),  # 8.2
    "barrier_fallback": Bool(),  # 8.3
    "barrier_kappa": Num(gt=0, lt=0.5),  # 8.3, e.g. 0.02
    "freeze_on_saturation": Bool(),  # 8.5
}

_XY = lambda: Vec(2, what="(x, y) [m]")  # noqa: E731

#: keys of each trajectory type beyond the common ``heading`` and ``start_offset``
#: (types in mwomr_hil.trajectory.TRAJECTORIES but not listed get keys from their dataclass).
TRAJECTORY_FIELDS: dict[str, dict[str, Schema]] = {
    "lemniscate": {"size_m": Num(gt=0, unit="m"), "period_s": Num(gt=0, unit="s"),
                   "phase": Num(), "center": _XY()},
    "circle": {"radius_m": Num(gt=0, unit="m"), "period_s": Num(nonzero=True, unit="s"),
               "phase": Num(), "center": _XY()},
    "line": {"start": _XY(), "velocity": Vec(2, what="(vx, vy) [m/s]")},
    "hold": {"point": _XY()},
    # a C2 spline through [x, y] or [x, y, theta] points; the number of points, their shape,
    # repeats, the timing (one of times_s, duration_s, speed_m_s) and increasing times are
    # checked by mwomr_hil.trajectory.Waypoints, reported here at the offending entry
    "waypoints": {"points": Seq(Seq(Num())), "times_s": Seq(Num(unit="s")),
                  "duration_s": Num(gt=0, unit="s"), "speed_m_s": Num(gt=0, unit="m/s"),
                  "closed": Bool(), "unwrap_heading": Bool()},
}
#: keys a trajectory type cannot do without
TRAJECTORY_REQUIRED: dict[str, tuple[str, ...]] = {"waypoints": ("points",)}

_HEADING = Map({"offset": Num(), "amplitude": Num(), "omega": Num(nullable=True),
                "phase": Num()})
_TRAJ_COMMON: dict[str, Schema] = {
    "heading": _HEADING,
    "start_offset": Vec(3, what="(dx [m], dy [m], dtheta [rad])"),
}


def _trajectory_variants() -> dict[str, dict[str, Schema]]:
    out: dict[str, dict[str, Schema]] = {}
    for kind, cls in TRAJECTORIES.items():
        if kind in TRAJECTORY_FIELDS:
            out[kind] = TRAJECTORY_FIELDS[kind]
            continue
        fields: dict[str, Schema] = {}
        for f in dataclasses.fields(cls):
            if f.name in ("heading", "start_offset"):
                continue
            d = f.default
            if isinstance(d, (int, float)) and not isinstance(d, bool):
                fields[f.name] = Num()
            elif isinstance(d, tuple):
                fields[f.name] = Vec(len(d))
        out[kind] = fields
    return out


_PER_WHEEL = "per wheel (1..4)"


#: the most physics steps a trial may have (a trial keeps per-step arrays: 1e9 steps is
#: already tens of GB; 11.6 days at 1 kHz)
MAX_PHYSICS_STEPS = 1e9

#: [N m] the largest disturbance torque accepted: ~200 times the paper's motors' stall torque
#: (Km u_max = 5.6 N m); beyond it the twin's state overflows to NaN mid-trial
MAX_TORQUE = 1000.0


def _wheel(**bounds: float) -> Vec:
    b = {"ge": -MAX_TORQUE, "le": MAX_TORQUE, **bounds}
    return Vec(4, Num(unit="N m", **b), broadcast=True, what=_PER_WHEEL)


#: keys of each disturbance component type (torque on the wheels, [N m], spec (10)).
DISTURBANCE_FIELDS: dict[str, dict[str, Schema]] = {
    "constant": {"value": _wheel()},
    "sinusoid": {"amplitude": _wheel(), "frequency_hz": Num(gt=0, unit="Hz"), "phase": Num()},
    "square": {"amplitude": _wheel(), "frequency_hz": Num(gt=0, unit="Hz"),
               "duty": Num(gt=0, lt=1), "phase": Num()},
    "bump": {"amplitude": _wheel(), "start_s": Num(ge=0, unit="s"),
             "duration_s": Num(gt=0, unit="s"), "shape": Str(choices=("rect", "half_sine"))},
    "random": {"bound": _wheel(ge=0), "hold_s": Num(gt=0, unit="s"),
               "seed": Num(ge=0, integer=True, nullable=True)},
}
DISTURBANCE_REQUIRED: dict[str, tuple[str, ...]] = {
    "constant": ("value",), "sinusoid": ("amplitude", "frequency_hz"),
    "square": ("amplitude", "frequency_hz"), "bump": ("amplitude", "start_s", "duration_s"),
    "random": ("bound", "hold_s"),
}


@dataclass
class _Wheels(Schema):
    """Which wheels a disturbance acts on: a non-empty list of distinct wheel numbers 1..4
    (spec section 1 numbering: 1 front-right, 2 front-left, 3 rear-left, 4 rear-right)."""

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        v = Seq(Num(ge=1, le=4, integer=True), min_len=1).check(ctx, node, path)
        if v is INVALID or INVALID in v:
            return INVALID
        if len(set(v)) != len(v):
            ctx.err(node, path, f"wheel numbers must be distinct, got {v}")
            return INVALID
        return tuple(v)


#: keys of each injected fault type (mwomr_hil.plant.faults; start_s / end_s are common)
FAULT_FIELDS: dict[str, dict[str, Schema]] = {
    "motor_gain": {"factor": Num(ge=0), "wheels": _Wheels()},
    "supply_sag": {"u_max": Num(gt=0, unit="V")},
    "command_drop": {"deadman_s": Num(ge=0, unit="s")},
    "command_delay": {"delay_s": Num(gt=0, unit="s")},
    "encoder_stuck": {"wheels": _Wheels()},
    "sensor_blackout": {"sensor": Str(choices=("encoders", "imu", "lidar"))},
    "gyro_bias_step": {"bias": Num(unit="rad/s")},
}
FAULT_REQUIRED: dict[str, tuple[str, ...]] = {
    "motor_gain": ("start_s", "factor"), "supply_sag": ("start_s", "u_max"),
    "command_drop": ("start_s",), "command_delay": ("start_s", "delay_s"),
    "encoder_stuck": ("start_s",), "sensor_blackout": ("start_s", "sensor"),
    "gyro_bias_step": ("start_s", "bias"),
}

ROBOT_PRESETS: dict[str, RobotParams] = {"paper": PAPER}

_POS = lambda unit="": Num(gt=0, unit=unit)  # noqa: E731
_ROBOT = Map({"params": Str(choices=tuple(ROBOT_PRESETS)), "R": _POS("m"), "L": _POS("m"),
              "W": _POS("m"), "J0": _POS("kg m^2"), "b0": _POS("N m s/rad"),
              "Km": _POS("N m/V"), "u_max": _POS("V")})

_SCALE = lambda: Vec(4, Num(gt=0), broadcast=True, expand=True, what=_PER_WHEEL)  # noqa: E731
_PLANT = Map({
    "type": Str(choices=("twin",)),  # the real robot: behind the bridge (docs/bridge.md 4)
    "via": Str(choices=("direct", "can", "serial")),
    "mismatch": Map({"J_scale": _SCALE(), "b_scale": _SCALE(), "Km_scale": _SCALE()}),
    "disturbances": Seq(Tagged(DISTURBANCE_FIELDS, common={"wheels": _Wheels()},
                               required=DISTURBANCE_REQUIRED, kind="disturbance")),
    "u_max": Num(gt=0, nullable=True, unit="V"),
    "initial_omega": Vec(4, Num(unit="rad/s"), broadcast=True, expand=True, what=_PER_WHEEL),
    "seed": Num(ge=0, integer=True),
    "faults": Seq(Tagged(FAULT_FIELDS, common={"start_s": Num(ge=0, unit="s"),
                                               "end_s": Num(gt=0, nullable=True, unit="s")},
                         required=FAULT_REQUIRED, kind="fault")),
    "sensors": AnyMap(), "bridge": AnyMap(),
})

_AXES = ("x", "y", "theta")
_AXIS_BOUNDS = Map({a: Num(gt=0) for a in _AXES})
_GATES = Map({"after_s": Num(ge=0, unit="s"), "maxe": _AXIS_BOUNDS, "rmse": _AXIS_BOUNDS})
_WINDOW = Map({"name": Str(pattern=r"[A-Za-z0-9_.-]+", pattern_doc="use letters, digits, _ . -"),
               "start_s": Num(ge=0, unit="s"), "end_s": Num(gt=0, nullable=True, unit="s")},
              required=("name",))
_TIMEOUTS = Map({"lockstep_s": _POS("s"), "deadman_s": _POS("s"), "startup_s": _POS("s"),
                 "stall_s": _POS("s")})
_NAME = dict(pattern=r"[A-Za-z0-9][A-Za-z0-9_.+-]*",
             pattern_doc="start with a letter or digit; use letters, digits, _ . + -")


def _no_options(kind: str) -> Any:
    def check(cfg: dict[str, Any], default_map: Any) -> list[str]:
        return [f"estimator.{k}: unknown key; the {kind} estimator takes no options (only "
                f"'type')" for k in cfg if k != "type"]
    return check


def _ekf_errors(cfg: dict[str, Any], default_map: Any) -> list[str]:
    from ..estimation.estimator import EstimatorConfig
    return _config_errors(lambda: EstimatorConfig.from_config(cfg, default_map=default_map))


def _odometry_errors(cfg: dict[str, Any], default_map: Any) -> list[str]:
    from ..estimation.odometry import OdometryConfig
    return _config_errors(lambda: OdometryConfig.from_config(cfg))


def _config_errors(build: Any) -> list[str]:
    """The ``key.path: what`` lines of the SensorConfigError ``build()`` raises, if any."""
    from ..plant.sensors import SensorConfigError
    try:
        build()
    except SensorConfigError as exc:
        return exc.errors
    return []


#: load-time check of the options of each estimator in the registry
#: (``mwomr_hil.nodes.placeholder.ESTIMATORS``): ``check(estimator_mapping, plant.sensors.map)
#: -> ["estimator.key: what", ...]``. A registered estimator not listed here is built once
#: with the mapping and its constructor's ValueError reported at ``estimator``.
ESTIMATOR_CHECKS: dict[str, Any] = {"ekf": _ekf_errors, "odometry": _odometry_errors,
                                     "passthrough": _no_options("passthrough")}


def _estimator_errors(ctx: _Ctx, cfg: dict[str, Any], default_map: Any) -> list[str]:
    """``estimator.type`` against the registry (at its line), then the chosen estimator's
    options."""
    try:
        from ..estimation.pluggable import DEFAULT_ESTIMATOR
        from ..nodes.placeholder import ESTIMATORS
    except ImportError:  # pragma: no cover - a build without the estimators
        return []
    kind = cfg.get("type", DEFAULT_ESTIMATOR)
    if "type" in cfg:
        kind = Str(choices=tuple(sorted(ESTIMATORS))).check(ctx, ctx.nodes["estimator.type"],
                                                            "estimator.type")
    if kind is INVALID:
        return []
    if kind in ESTIMATOR_CHECKS:
        return list(ESTIMATOR_CHECKS[kind](cfg, default_map))
    try:
        ESTIMATORS[kind](PAPER, cfg)
    except (TypeError, ValueError) as exc:
        return [f"estimator: {exc}"]
    return []


def _bridge_errors(via: Any, bridge: dict[str, Any]) -> list[str]:
    """``plant.bridge`` by the bridge's own validator (``mwomr_hil.bridge.settings``): every
    problem, then anything else :func:`from_plant` (what the run calls) rejects."""
    try:
        from ..bridge.settings import SettingsError, from_plant, plant_bridge_errors
    except ImportError:  # pragma: no cover - a build without the bridge
        return []
    errs = plant_bridge_errors(bridge)
    if not errs and via in ("can", "serial"):
        try:
            from_plant(via, bridge)
        except SettingsError as exc:
            errs.append(f"plant.bridge: {exc}")
    return errs


def _check_subsections(ctx: _Ctx, doc: Any) -> None:
    """The free mappings, by their consumers' own validators: ``plant.sensors`` (the sensor
    models, issue 4), ``estimator`` (the registry and the chosen estimator's options),
    ``plant.bridge`` (the bridge settings, issue 5); every bad key or value at its line.
    Mappings that already failed (not a mapping) are skipped."""
    if not isinstance(doc, dict):
        return
    pl = doc.get("plant") if isinstance(doc.get("plant"), dict) else {}
    sensors, bridge = pl.get("sensors", {}), pl.get("bridge", {})
    est = doc.get("estimator", {})
    seed = pl.get("seed", 0)
    errs: list[str] = []
    if isinstance(sensors, dict):
        try:
            from ..plant.sensors import SensorConfigError, SensorSuite
            SensorSuite.from_config(sensors, seed=seed if isinstance(seed, int) else 0)
        except ImportError:  # pragma: no cover - a build without the sensor models
            pass
        except SensorConfigError as exc:
            errs += exc.errors
    if isinstance(est, dict):
        errs += _estimator_errors(ctx, est, dict(sensors).get("map")
                                  if isinstance(sensors, dict) else None)
    if isinstance(bridge, dict):
        errs += _bridge_errors(pl.get("via", "direct"), bridge)
    ctx.report(errs)


def _owners(table: dict[str, frozenset[str]], what: str) -> dict[str, str]:
    keys = sorted(set().union(*table.values()))
    return {k: f"{what} of {', '.join(c for c in table if k in table[c])}" for k in keys}


@dataclass
class _ControllerEntry(Schema):
    """``csmc`` or ``{name: csmc, params: {...}, options: {...}, label: ...}``."""

    def _check(self, ctx: _Ctx, node: Node, path: str) -> Any:
        name_schema = Str(choices=CONTROLLERS)
        if isinstance(node, ScalarNode):
            name = name_schema.check(ctx, node, path)
            return INVALID if name is INVALID else {"name": name}
        if not isinstance(node, MappingNode):
            ctx.err(node, path, f"expected a controller name or a mapping with 'name', "
                                f"got {_what(node)}")
            return INVALID
        pairs = _mapping_pairs(ctx, node, path)
        if "name" not in pairs:
            ctx.err(node, _join(path, "name"), f"missing required key; choose one of "
                                               f"{', '.join(CONTROLLERS)}")
            return INVALID
        name = name_schema.check(ctx, pairs["name"][1], _join(path, "name"))
        if name is INVALID:
            return INVALID
        params = {k: PARAM_SCHEMA.get(k, _axis()) for k in sorted(CONTROLLER_PARAMS[name])}
        options = {k: OPTION_SCHEMA.get(k, Bool()) for k in sorted(CONTROLLER_OPTIONS[name])}
        schema = Map({"name": Str(),
                      "params": Map(params, nullable=True, context=f"for {name}",
                                    also=_owners(CONTROLLER_PARAMS, "a parameter")),
                      "options": Map(options, nullable=True, context=f"for {name}",
                                     also=_owners(CONTROLLER_OPTIONS, "an option")),
                      "label": Str(**_NAME)})
        return schema.check(ctx, node, path)


TOP = Map({
    "name": Str(**_NAME),
    "description": Str(),
    "paper_table": Num(integer=True, ge=2, le=3),
    "robot": _ROBOT,
    "trajectory": None,  # filled in by _top() (trajectory types are looked up at load time)
    "controllers": Seq(_ControllerEntry(), min_len=1),
    "control_rate_hz": Num(ge=1, le=1e5, unit="Hz"),
    "physics_rate_hz": Num(ge=1, le=1e6, unit="Hz"),
    "duration_s": Num(gt=0, unit="s"),
    "mode": Str(choices=("lockstep", "realtime")),
    "nodes": Str(choices=("managed", "external")),
    "feedback": Str(choices=("estimate", "truth")),
    "plant": _PLANT,
    "estimator": AnyMap(),
    "windows": Seq(_WINDOW),
    "pass": _GATES,
    "timeouts": _TIMEOUTS,
    "seeds": Seq(Num(ge=0, integer=True), min_len=1),
    "robot_id": Str(pattern=r"[A-Za-z0-9_-]+",
                    pattern_doc="a Zenoh key segment: letters, digits, _ and - only"),
}, required=("name", "trajectory", "controllers"))  # type: ignore[dict-item]


def _top() -> Map:
    traj = Tagged(_trajectory_variants(), common=_TRAJ_COMMON, required=TRAJECTORY_REQUIRED,
                  kind="trajectory")
    return Map({**TOP.fields, "trajectory": traj}, required=TOP.required)


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------

def slug(text: str) -> str:
    """A file-name-safe trial name: runs of other characters become '-'."""
    return re.sub(r"[^A-Za-z0-9_.+-]+", "-", text).strip("-") or "trial"


def _compose(text: str, source: str) -> Node:
    try:
        node = yaml.compose(text, Loader=Loader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark else source
        problem = exc.problem or exc.context or "invalid YAML"
        raise ConfigError([f"{where}: not valid YAML: {problem}"]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([f"{source}: not valid YAML: {exc}"]) from None
    if node is None:
        raise ConfigError([f"{source}: the file is empty; an experiment needs at least "
                           "'name', 'trajectory' and 'controllers'"])
    if not isinstance(node, MappingNode):
        raise ConfigError([f"{source}:{node.start_mark.line + 1}:{node.start_mark.column + 1}: "
                           f"an experiment file must be a mapping (key: value lines), "
                           f"got {_what(node)}"])
    return node


def load_experiment(path: str | os.PathLike[str],
                    duration_s: float | None = None) -> ExperimentSpec:
    """Read, validate and build an experiment YAML (``duration_s``: see
    :func:`parse_experiment`).

    Raises
    ------
    ConfigError
        listing every problem as ``file:line:col: dotted.key: what is wrong``.
    """
    source = os.fspath(path)
    try:
        with open(source, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise ConfigError([f"{source}: cannot read: {exc.strerror or exc}"]) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{source}: not a text (UTF-8) file: byte {exc.start} is "
                           f"{data[exc.start]:#04x}"]) from None
    return parse_experiment(text, source, duration_s)


def parse_experiment(text: str, source: str = "<string>",
                     duration_s: float | None = None) -> ExperimentSpec:
    """Validate and build an experiment from YAML text (``source`` names it in messages).
    ``duration_s`` replaces the file's ``duration_s`` *before* the checks that depend on it
    (windows, pass gates, faults that start after the end), as ``run --duration`` does."""
    try:
        return _parse(text, source, duration_s)
    except RecursionError:  # PyYAML's composer and the checks recurse per level
        raise ConfigError([f"{source}: nested too deeply to read (lists or mappings inside "
                           "each other thousands of levels deep); an experiment needs a few "
                           "levels at most"]) from None


def _parse(text: str, source: str, duration_s: float | None) -> ExperimentSpec:
    node = _compose(text, source)
    ctx = _Ctx(source)
    doc = _top().check(ctx, node, "")
    if duration_s is not None and isinstance(doc, dict):
        doc["duration_s"] = ctx.duration_override = float(duration_s)
    _cross_checks(ctx, doc)
    _check_subsections(ctx, doc)
    if ctx.errors:
        raise ConfigError(ctx.messages())
    raw = ctx.value(node)
    exp = _build(ctx, doc, raw)
    if ctx.errors:
        raise ConfigError(ctx.messages())
    if ctx.notes:
        exp = dataclasses.replace(exp, warnings=(*ctx.notes, *exp.warnings))
    return exp


def _ok(v: Any) -> bool:
    return v is not INVALID and v is not None


def _cross_checks(ctx: _Ctx, doc: Any) -> None:
    """Checks that involve more than one key; values that already failed are skipped, so
    these run alongside the per-key errors."""
    if not isinstance(doc, dict):
        return
    ctrl = doc.get("control_rate_hz", TrialSpec.control_rate_hz)
    phys = doc.get("physics_rate_hz", TrialSpec.physics_rate_hz)
    duration = doc.get("duration_s", TrialSpec.duration_s)
    if _ok(ctrl) and _ok(phys):
        ratio = phys / ctrl
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            ctx.err_at("physics_rate_hz" if "physics_rate_hz" in doc else "control_rate_hz",
                       f"physics_rate_hz ({_fmt(phys)} Hz) must be an integer multiple of "
                       f"control_rate_hz ({_fmt(ctrl)} Hz), e.g. "
                       f"{_fmt(ctrl * max(1, round(ratio)))}")
    pl = doc.get("plant") if isinstance(doc.get("plant"), dict) else {}
    if _ok(ctrl) and pl.get("via") in ("can", "serial") and int(round(1e9 / ctrl)) % 1000:
        ctx.err_at("control_rate_hz" if "control_rate_hz" in doc else "plant.via",
                   f"control_rate_hz ({_fmt(ctrl)} Hz) with plant.via: {pl['via']}: the "
                   f"period {int(round(1e9 / ctrl))} ns is not a whole number of microseconds "
                   "(the MCU clock counts us); choose a rate such as 100, 200, 250, 500 or "
                   "1000 Hz")
    if _ok(phys) and _ok(duration) and duration * phys > MAX_PHYSICS_STEPS:
        ctx.err_at("duration_s" if "duration_s" in doc else "physics_rate_hz",
                   f"duration_s ({_fmt(duration)} s) at physics_rate_hz ({_fmt(phys)} Hz) is "
                   f"{duration * phys:.3g} physics steps, more than {MAX_PHYSICS_STEPS:.0e} "
                   f"(~{MAX_PHYSICS_STEPS / 1000 / 86400:.0f} days at 1 kHz): shorten the "
                   f"trial")
    if _ok(ctrl) and _ok(duration) and duration * ctrl < 1:
        ctx.err_at("duration_s", f"duration_s ({_fmt(duration)} s) is shorter than one control "
                                 f"period ({_fmt(1 / ctrl)} s)")
    if not _ok(duration):
        duration = math.inf
    names: dict[str, int] = {}
    windows = doc.get("windows", [])
    for i, w in enumerate(windows if isinstance(windows, list) else []):
        if not isinstance(w, dict):
            continue
        p = f"windows[{i}]"
        start, end = w.get("start_s", 0.0), w.get("end_s")
        if _ok(start) and _ok(end) and end <= start:
            ctx.err_at(p + ".end_s", f"end_s ({_fmt(end)}) must be > start_s ({_fmt(start)})")
        past = _ok(start) and start >= duration
        if past and ctx.past_end(f"window {w.get('name')!r}" if _ok(w.get("name")) else p,
                                 start):
            ctx.skip_windows.add(i)
        elif past:
            ctx.err_at(p + ".start_s" if "start_s" in w else p,
                       f"window starts at {_fmt(start)} s, at or after the end of the trial "
                       f"(duration_s = {_fmt(duration)})")
        name = w.get("name")
        if _ok(name) and name in names:
            ctx.err_at(p + ".name", f"duplicate window name {name!r} (also windows[{names[name]}])")
        if _ok(name):
            names[name] = i
    gates = doc.get("pass")
    if isinstance(gates, dict):
        after = gates.get("after_s", 0.0)
        if _ok(after) and after >= duration:
            ctx.err_at("pass.after_s", f"after_s ({_fmt(after)} s) must be before the end of "
                                       f"the trial (duration_s = {_fmt(duration)})")
        if not gates.get("maxe") and not gates.get("rmse"):
            ctx.err_at("pass", "give at least one bound under 'maxe' or 'rmse'")
    seeds = doc.get("seeds")
    if isinstance(seeds, list):
        first: dict[int, int] = {}
        for i, v in enumerate(seeds):
            if _ok(v) and v in first:
                ctx.err_at(f"seeds[{i}]", f"duplicate seed {v} (also seeds[{first[v]}])")
            elif _ok(v):
                first[v] = i
    seen: dict[str, int] = {}
    controllers = doc.get("controllers")
    for i, c in enumerate(controllers if isinstance(controllers, list) else []):
        if not isinstance(c, dict) or not _ok(c.get("name")) or c.get("label") is INVALID:
            continue
        tname = slug(c.get("label") or c["name"])
        if tname in seen:
            ctx.err_at(f"controllers[{i}]", f"duplicate trial name {tname!r} (also "
                                            f"controllers[{seen[tname]}]): give one a 'label'")
        seen[tname] = i


def _reference_samples(trajectory: Any, doc: dict[str, Any]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """``(t, P_d, Pdot_d, Pddot_d)`` over the trial for the load-time checks, sampled at the
    control rate up to 100 Hz (the references are smooth; at most 20000 samples, so a long
    or 1 kHz trial costs the loader no more); None without a valid duration and rate."""
    duration = doc.get("duration_s", TrialSpec.duration_s)
    rate = doc.get("control_rate_hz", TrialSpec.control_rate_hz)
    if not (_ok(duration) and _ok(rate)):
        return None
    t = np.linspace(0.0, duration, int(min(duration * min(rate, 100.0), 20000)) + 1)
    return (t, *trajectory.sample_many(t))


def _map_warnings(trajectory: Any, plant: PlantSpec, doc: dict[str, Any],
                  samples: tuple[np.ndarray, ...] | None) -> list[str]:
    """Where the reference (``samples``: :func:`_reference_samples`) leaves the room of the
    lidar model (``plant.sensors.map``) or runs into one of its obstacles. Only where the
    sensor models run (the EKF and odometry estimators): a simulated scan from outside the
    walls sees none of what the scan fit expects, and a path through an obstacle is one the
    robot cannot drive."""
    from ..estimation.pluggable import estimator_type
    from ..nodes.placeholder import IDEAL_SENSOR_ESTIMATORS
    from ..plant.sensors import RoomMap, SensorConfigError
    if samples is None or \
            estimator_type(dict(doc.get("estimator") or {})) in IDEAL_SENSOR_ESTIMATORS:
        return []
    try:
        room = RoomMap.from_config(dict(plant.sensors).get("map"), "plant.sensors.map")
    except SensorConfigError:  # reported by the section's own check
        return []
    t, p = samples[0], samples[1]
    n = len(t)
    inside, clear = room.free(p[:, 0:2])
    out = []
    x0, y0 = (float(v) for v in np.asarray(trajectory.start_pose(), dtype=float)[0:2])
    if not all(a[0] for a in room.free(np.array([[x0, y0]]))):
        out.append(f"trajectory: the robot starts at (x, y) = ({x0:.2f}, {y0:.2f}) m (the "
                   f"reference's start + start_offset), outside the room's walls or inside an "
                   f"obstacle of plant.sensors.map: move the map or the start")
    for ok, what in ((inside, "outside the room's walls (plant.sensors.map.walls)"),
                     (clear, "inside an obstacle (plant.sensors.map.obstacles)")):
        if not ok.all():
            k = int(np.argmin(ok))
            out.append(f"trajectory: the reference is {what} for {np.count_nonzero(~ok) / n:.0%}"
                       f" of the trial, first at t = {float(t[k]):.2f} s, (x, y) = "
                       f"({float(p[k, 0]):.2f}, {float(p[k, 1]):.2f}) m: move or resize the map "
                       f"or the trajectory (its center, size, start_offset)")
    return out


def _reference_warnings(robot: RobotParams, u_max: float,
                        samples: tuple[np.ndarray, ...] | None) -> list[str]:
    """What the reference (``samples``: :func:`_reference_samples`) asks of the actuators:
    the nominal feedforward voltage (Eq. 19 inverted, no disturbance: ``u = g+(phi)(Pddot_d -
    A Pdot_d)``) over the trial. Above ``u_max`` the reference cannot be followed even
    without disturbances; above 80 % little is left for the feedback (the start transient is
    not counted)."""
    from ..model.dynamics import feedforward_u
    if samples is None:
        return []
    t, p, v, a = samples
    u = np.abs(feedforward_u(p[:, 2], v, a, robot))
    if not np.all(np.isfinite(u)):
        return ["trajectory: the reference's feedforward voltage is not finite somewhere: "
                "check its derivatives"]
    k = int(np.argmax(u.max(axis=1)))
    w = int(np.argmax(u[k]))
    peak = float(u[k, w])
    where = f"{peak:.2f} V on wheel {w + 1} at t = {float(t[k]):.2f} s"
    if peak > u_max:
        return [f"trajectory: following it needs {where} with the nominal model and no "
                f"disturbance (Eq. 19 inverted), beyond u_max = {_fmt(u_max)} V: it cannot be "
                f"tracked; slow it down (period_s, duration_s, speed_m_s) or make it smaller"]
    if peak > 0.8 * u_max:
        return [f"trajectory: following it needs up to {where} ({peak / u_max:.0%} of "
                f"u_max = {_fmt(u_max)} V) before any disturbance: little is left for the "
                f"controller"]
    return []


def _fault_windows(ctx: _Ctx, plant: PlantSpec, doc: dict[str, Any], taken: set[str],
                   u_max: float = math.inf) -> tuple[MetricWindow, ...]:
    """Check ``plant.faults`` against the plant (mwomr_hil.plant.faults) and the trial, and
    give each fault a metric window over its active time (``fault1-motor_gain`` ...), unless
    ``windows`` already has one of that name."""
    if not plant.faults:
        return ()
    from ..estimation.pluggable import estimator_type
    from ..nodes.placeholder import IDEAL_SENSOR_ESTIMATORS
    from ..plant.faults import SENSOR_TYPES, FaultError, parse_faults
    try:
        faults = parse_faults(plant.faults)
    except FaultError as exc:  # what the schema cannot see: end_s <= start_s, huge times
        ctx.err_at(exc.key, exc.problem)
        return ()
    duration = doc.get("duration_s", TrialSpec.duration_s)
    out = []
    for f in faults:
        p = f"plant.faults[{f.index}]"
        past = _ok(duration) and f.start_ns >= duration * 1e9
        if past and ctx.past_end(f"{p} ({f.type}; never acts, no window)", f.start_ns / 1e9):
            continue
        if past:
            ctx.err_at(p + ".start_s", f"the fault starts at {_fmt(f.start_ns / 1e9)} s, at or "
                                       f"after the end of the trial (duration_s = "
                                       f"{_fmt(duration)})")
        if f.type == "supply_sag" and f.value >= u_max:
            ctx.err_at(p + ".u_max", f"{_fmt(f.value)} V is not below the actuator limit "
                                     f"(u_max = {_fmt(u_max)} V): the sag would change "
                                     f"nothing; give a value < {_fmt(u_max)}")
        if f.type == "command_delay" and _ok(duration) and f.value >= duration:
            ctx.err_at(p + ".delay_s", f"{_fmt(f.value)} s is not shorter than the trial "
                                       f"(duration_s = {_fmt(duration)}): no command would "
                                       f"arrive; give a shorter delay")
        kind = estimator_type(dict(doc.get("estimator") or {}))
        if f.type in SENSOR_TYPES and kind in IDEAL_SENSOR_ESTIMATORS:
            ctx.err_at(p + ".type", f"a {f.type} fault acts on the sensor models, which run "
                                    f"with the EKF estimator and the odometry one, not with "
                                    f"{kind} (ideal sensors): set estimator: {{type: ekf}} or "
                                    f"{{type: odometry}}, or remove the fault")
        elif f.type in SENSOR_TYPES and doc.get("feedback", TrialSpec.feedback) == "truth":
            ctx.err_at(p + ".type", f"a {f.type} fault acts on the sensors, but with feedback: "
                                    f"truth the controller does not use them: set feedback: "
                                    f"estimate or remove the fault")
        if plant.type != "twin":
            ctx.err_at(p, "faults are injected by the virtual twin: plant.type must be twin")
        if f.label() not in taken:
            out.append(MetricWindow(f.label(), f.start_ns / 1e9,
                                    None if f.end_ns is None else f.end_ns / 1e9))
    return tuple(out)


def _build(ctx: _Ctx, doc: dict[str, Any], raw: dict[str, Any]) -> ExperimentSpec:
    # robot (spec section 2)
    rob = dict(doc.get("robot") or {})
    base = ROBOT_PRESETS[rob.pop("params", "paper")]
    try:
        robot = base.with_(**rob) if rob else base
    except ValueError as exc:
        ctx.err_at("robot", str(exc))
        robot = base

    # trajectory
    tr = dict(doc["trajectory"])
    kind = tr.pop("type")
    heading = tr.pop("heading", None)
    try:
        trajectory = make_trajectory(kind, heading=heading, **tr)
    except TrajectoryError as exc:  # names the key: report it at that entry's line
        ctx.report([f"{_join('trajectory', exc.key) if exc.key else 'trajectory'}: "
                    f"{exc.message}"])
        return ExperimentSpec(name=doc["name"], trials=())
    except (TypeError, ValueError) as exc:
        ctx.err_at("trajectory", f"cannot build the {kind} trajectory: {exc}")
        return ExperimentSpec(name=doc["name"], trials=())

    # plant
    pl = dict(doc.get("plant") or {})
    mismatch = pl.pop("mismatch", {}) or {}
    pl["disturbances"] = tuple(dict(d) for d in pl.get("disturbances", ()))
    pl["faults"] = tuple(dict(f) for f in pl.get("faults", ()))
    plant = PlantSpec(**pl, **mismatch)

    windows = tuple(MetricWindow(w["name"], w.get("start_s", 0.0), w.get("end_s"))
                    for i, w in enumerate(doc.get("windows", []))
                    if i not in ctx.skip_windows) or (MetricWindow("whole"),)
    u_max = float(robot.u_max if plant.u_max is None else plant.u_max)  # the actuator's
    windows += _fault_windows(ctx, plant, doc, {w.name for w in windows}, u_max)
    g = doc.get("pass")
    gates = None if g is None else Gates(after_s=g.get("after_s", 0.0),
                                         maxe=dict(g.get("maxe", {})),
                                         rmse=dict(g.get("rmse", {})))

    try:  # the plant's own check of the components (mwomr_hil.plant.disturbance)
        from ..plant.disturbance import Disturbance
        Disturbance.from_spec(plant)
    except ImportError:
        pass
    except ValueError as exc:
        ctx.err_at("plant.disturbances" if pl["disturbances"] else "plant", str(exc))
    samples = _reference_samples(trajectory, doc)  # for both checks: sampled once
    all_warnings: list[str] = _reference_warnings(robot, u_max, samples)
    all_warnings += _map_warnings(trajectory, plant, doc, samples)
    common = {k: doc[k] for k in ("control_rate_hz", "physics_rate_hz", "duration_s", "mode",
                                  "feedback", "estimator", "timeouts", "robot_id") if k in doc}
    trials = []
    for i, c in enumerate(doc["controllers"]):
        params = dict(c.get("params") or {})
        options = dict(c.get("options") or {})
        spec = ControllerSpec(name=c["name"], params=params, options=options,
                              label=c.get("label"))
        warnings: list[str] = []
        try:  # values beyond name and range: odd exponents, 1 < p/q < 2, ... (spec 5.1, 6.1)
            warnings = list(check_params(spec.name, params, options) or [])
        except ParamError as exc:
            ctx.err_at(f"controllers[{i}]", str(exc))
        tname = slug(spec.display)
        all_warnings.extend(w if w.startswith(f"{tname}:") else f"{tname}: {w}"
                            for w in warnings)
        seeds = doc.get("seeds")
        if not seeds:
            trials.append(TrialSpec(name=tname, controller=spec, trajectory=trajectory,
                                    robot=robot, plant=plant, windows=windows, gates=gates,
                                    warnings=tuple(warnings), **common))
            continue
        for seed in seeds:  # one repeat per seed: the plant's seed is the repeat's
            trials.append(TrialSpec(name=f"{tname}-s{seed}", controller=spec,
                                    trajectory=trajectory, robot=robot,
                                    plant=dataclasses.replace(plant, seed=int(seed)),
                                    windows=windows, gates=gates, warnings=tuple(warnings),
                                    repeat_group=tname, **common))
    if doc.get("seeds"):
        for j, d in enumerate(plant.disturbances):
            if d.get("type") == "random" and d.get("seed") is not None:
                all_warnings.append(
                    f"plant.disturbances[{j}]: this random disturbance has its own seed "
                    f"({d['seed']}), so it is the same in every repeat of 'seeds'; remove "
                    f"its 'seed' to derive it from each repeat's seed")
    return ExperimentSpec(name=doc["name"], trials=tuple(trials), source=ctx.source,
                          description=doc.get("description", ""),
                          nodes=doc.get("nodes", "managed"), raw=raw,
                          warnings=tuple(all_warnings))
