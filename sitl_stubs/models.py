"""The stub's dynamics: the planner's own vehicle models and nonlinear plants.

:func:`load_stub_model` reads the ``vehicle`` block of a scenario file (by default the
embedded ``mission_server/scenarios/ws1-<model>-phi1.yaml``), builds the planner's
:class:`vehicles.VehicleModel` from it (so the bounds are the planner's bounds) and pairs it
with the nonlinear plant of :mod:`vehicles.plants`. The quadrotor is simulated with all 12
rigid-body states (yaw and yaw rate included, yaw torque as a fourth input) through
``QuadrotorPlant.step_full``; the car and the double integrator use their plants as they are.

The simulation state is the plant's state vector in the planner's ENU frame
(x east, y north, z up). Planar models fly at a fixed height ``planar_height`` (0 m: on the
ground) that is reported to MAVLink but not simulated.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import yaml

from vehicles import build_model
from vehicles.base import G, VehicleModel
from vehicles.plants import DoubleIntegratorPlant, QuadrotorPlant, UnicyclePlant

#: models the stub can fly (``unicycle``: the ``car``'s exact unicycle, with the bounds of the
#: unicycle's scenario)
MODEL_NAMES = ("quadrotor", "car", "unicycle", "double_integrator")


class Plant(Protocol):
    """``step(x, u, dt)``: the state after holding ``u`` for ``dt`` seconds."""

    state_names: tuple[str, ...]
    input_names: tuple[str, ...]

    def step(self, x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray: ...


class QuadrotorYawPlant:
    """:class:`vehicles.plants.QuadrotorPlant` with yaw: 12 states, yaw torque as input 4."""

    state_names = QuadrotorPlant.full_state_names
    input_names = ("thrust", "torque_x", "torque_y", "torque_z")

    def __init__(self, base: QuadrotorPlant) -> None:
        self.base = base

    def step(self, x: Sequence[float], u: Sequence[float], dt: float) -> np.ndarray:
        return self.base.step_full(x, u[:3], dt, u3=u[3])


@dataclass(frozen=True)
class StubModel:
    """A vehicle model as the stub flies it.

    ``bounds`` maps a state or input name to its (lo, hi) from the planner's model
    (-inf/inf where the scenario sets none); the position controller saturates at them.
    """

    name: str
    model: VehicleModel
    plant: Plant
    bounds: Mapping[str, tuple[float, float]]
    aerial: bool
    mass: float = 1.0
    inertia: tuple[float, float, float] = (0.01, 0.01, 0.02)
    g: float = G
    extras: Mapping[str, Any] = field(default_factory=dict)

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.plant.state_names

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.plant.input_names

    def index(self, name: str) -> int:
        """Index of a state of the simulation vector."""
        return self.plant.state_names.index(name)

    def bound(self, name: str, default: float) -> float:
        """Symmetric magnitude bound of ``name``: min(|lo|, |hi|), or ``default`` if unbounded."""
        lo, hi = self.bounds.get(name, (-math.inf, math.inf))
        mag = min(abs(lo), abs(hi))
        return default if not math.isfinite(mag) else mag

    def initial_state(self, heading: float = 0.0) -> np.ndarray:
        """At rest at the local origin, level, yaw ``heading`` (rad from east, CCW)."""
        x = np.zeros(len(self.state_names))
        yaw_name = {"quadrotor": "psi", "car": "theta"}.get(self.name)
        if yaw_name is not None:
            x[self.index(yaw_name)] = heading
        return x


def default_scenario(model: str) -> Path:
    """Path of the embedded scenario whose vehicle block is the default for ``model``."""
    if model not in MODEL_NAMES:
        raise ValueError(f"unknown model {model!r}; the stub flies {', '.join(MODEL_NAMES)}")
    shipped = resources.files("mission_server") / "scenarios"
    ref = shipped / "unicycle" / "ws1-unicycle-phi1.yaml" if model == "unicycle" else shipped / f"ws1-{model}-phi1.yaml"
    return Path(str(ref))


def vehicle_config(path: str | Path) -> tuple[Mapping[str, Any], float]:
    """The ``vehicle`` mapping and ``dt`` of a scenario file."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read scenario {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"scenario {path} is not valid YAML: {exc}") from None
    if not isinstance(doc, Mapping) or not isinstance(doc.get("vehicle"), Mapping):
        raise ValueError(f"scenario {path} has no 'vehicle' mapping")
    dt = doc.get("dt", 0.5)
    return doc["vehicle"], float(dt)


def load_stub_model(model: str, scenario: str | Path | None = None) -> StubModel:
    """The stub model ``model`` with the vehicle parameters of ``scenario`` (a YAML path;
    default: the embedded ``ws1-<model>-phi1.yaml``). The scenario's vehicle must be
    ``model``. Raises ValueError with a message naming the problem."""
    if model not in MODEL_NAMES:
        raise ValueError(f"unknown model {model!r}; the stub flies {', '.join(MODEL_NAMES)}")
    path = Path(scenario) if scenario is not None else default_scenario(model)
    cfg, dt = vehicle_config(path)
    if cfg.get("model", model) != model:
        raise ValueError(f"scenario {path} is for a {cfg.get('model')!r}, not a {model!r}")
    vm = build_model(model, cfg, dt)
    bounds: dict[str, tuple[float, float]] = {}
    for names, lo, hi in ((vm.state_names, vm.state_lower, vm.state_upper),
                          (vm.input_names, vm.input_lower, vm.input_upper)):
        for n, a, b in zip(names, lo, hi):
            bounds[n] = (float(a), float(b))
    if model == "quadrotor":
        mass = float(vm.extras["mass"])
        inertia = tuple(float(j) for j in vm.extras["inertia"])
        g = float(vm.extras.get("g", G))
        # 2 RK4 substeps per 10 ms physics step: the vehicles default (20 substeps per
        # call) is meant for one call per planning step, and too slow at 100 Hz.
        base = QuadrotorPlant(mass, inertia, g=g, max_substep=0.005, min_substeps=1)
        # yaw torque: no planner bound, so the roll torque bound scaled by Jz / Jx
        tx = bounds.get("torque_x", (-math.inf, math.inf))[1]
        bounds["torque_z"] = (-tx * inertia[2] / inertia[0], tx * inertia[2] / inertia[0])
        return StubModel("quadrotor", vm, QuadrotorYawPlant(base), bounds, aerial=True,
                         mass=mass, inertia=inertia, g=g)  # type: ignore[arg-type]
    if model in ("car", "unicycle"):  # the car is flown as what it is: the exact unicycle
        return StubModel("car", vm, UnicyclePlant(), bounds, aerial=False)
    return StubModel("double_integrator", vm, DoubleIntegratorPlant(), bounds, aerial=False)
