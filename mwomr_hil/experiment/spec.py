"""Parsed, validated experiment description (what the YAML loader produces).

Pure data: no I/O. ``mwomr_hil.experiment.config`` turns a YAML file into these objects;
the runners (in-process and distributed) consume them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..model.params import PAPER, RobotParams
from ..trajectory.base import Trajectory


@dataclass(frozen=True)
class ControllerSpec:
    name: str  # registry name: csmc, ntsmc, nftsmc, bfanftsmc, mbfanftsmc
    params: dict[str, Any] = field(default_factory=dict)  # overrides of the paper's values
    options: dict[str, Any] = field(default_factory=dict)  # spec section 8 fixes, all off by default
    label: str | None = None  # display name in reports (defaults to name)

    @property
    def display(self) -> str:
        return self.label or self.name


@dataclass(frozen=True)
class PlantSpec:
    type: str = "twin"  # the virtual plant (the real robot runs behind the bridge node)
    via: str = "direct"  # twin only: "direct", "can" or "serial" (twin behind the bridge)
    #: true per-wheel parameters as multiples of the nominal ones (parameter mismatch)
    J_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    b_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    Km_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    #: per-wheel disturbance torque components [N m] (see mwomr_hil.plant.disturbance)
    disturbances: tuple[dict[str, Any], ...] = ()
    #: actuator limit [V]; None: the robot's u_max
    u_max: float | None = None
    initial_omega: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # [rad/s]
    seed: int = 0
    sensors: dict[str, Any] = field(default_factory=dict)  # sensor models (estimation issue)
    bridge: dict[str, Any] = field(default_factory=dict)  # bridge / driver settings
    #: injected faults: motors, command link, sensors (see mwomr_hil.plant.faults)
    faults: tuple[dict[str, Any], ...] = ()


@dataclass(frozen=True)
class MetricWindow:
    name: str
    start_s: float = 0.0
    end_s: float | None = None  # None: end of trial


@dataclass(frozen=True)
class Gates:
    """Optional pass criteria; a trial passes when every given bound holds (SI units)."""

    after_s: float = 0.0
    maxe: dict[str, float] = field(default_factory=dict)  # axis -> bound [m or rad]
    rmse: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class TrialSpec:
    name: str
    controller: ControllerSpec
    trajectory: Trajectory
    robot: RobotParams = PAPER
    plant: PlantSpec = field(default_factory=PlantSpec)
    control_rate_hz: float = 100.0
    physics_rate_hz: float = 1000.0
    duration_s: float = 60.0
    mode: str = "lockstep"  # or "realtime"
    feedback: str = "estimate"  # controller input: "estimate" or "truth"
    estimator: dict[str, Any] = field(default_factory=dict)
    windows: tuple[MetricWindow, ...] = (MetricWindow("whole"),)
    gates: Gates | None = None
    robot_id: str = "mwomr0"
    timeouts: dict[str, float] = field(default_factory=dict)  # lockstep_s, deadman_s,
    # startup_s, stall_s (docs/experiments.md)
    warnings: tuple[str, ...] = ()  # parameter-checker warnings for this trial's controller
    #: with ``seeds:`` in the YAML, the controller's trial name this repeat belongs to (its
    #: ``plant.seed`` is the repeat's seed); None for a trial that is not repeated
    repeat_group: str | None = None

    @property
    def control_period_ns(self) -> int:
        return int(round(1e9 / self.control_rate_hz))

    @property
    def controller_robot(self) -> RobotParams:
        """The robot parameters the controller is built with: the nominal ones, with the
        actuator limit the plant actually applies (``plant.u_max`` when given), so that the
        controller's saturation flags and the freeze-on-saturation option (spec 8.5) use it."""
        if self.plant.u_max is None or self.plant.u_max == self.robot.u_max:
            return self.robot
        return self.robot.with_(u_max=float(self.plant.u_max))

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s * self.control_rate_hz))


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    trials: tuple[TrialSpec, ...]
    source: str = ""  # path of the YAML
    description: str = ""
    nodes: str = "managed"  # "managed" (the manager starts the nodes) or "external"
    raw: dict[str, Any] = field(default_factory=dict)  # the YAML as loaded, for the report
    warnings: tuple[str, ...] = ()  # e.g. the paper's p/q < a/b violation
