"""Vehicle models for the MILP planner and nonlinear plants for closed-loop simulation.

``build_model(name, cfg, dt)`` turns a scenario's ``vehicle`` mapping into a
:class:`VehicleModel` (discrete-time, piecewise affine, with box bounds); ``vehicles.plants.plant_for(model)``
gives the matching nonlinear plant. Models, state and input names (in order):

- ``quadrotor``: states x y z vx vy vz phi theta p q; inputs thrust (= F - m g),
  torque_x (the paper's u1), torque_y (u2)
- ``car``: states x y theta; inputs speed (u1), turn_rate (u2)
- ``unicycle``: the exact unicycle (arcs, no linearization); states and inputs as the car's
- ``double_integrator``: states x y vx vy; inputs ax ay
- ``linear``: states s0 .. s{n-1}; inputs u0 .. u{m-1}
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from vehicles import car, double_integrator, linear, quadrotor, unicycle
from vehicles.base import AffineMode, ModelConfigError, VehicleModel, check_dt, describe, zoh
from vehicles.plants import Plant

#: model name -> ``from_config(cfg, dt)``
BUILDERS: Mapping[str, Callable[[Mapping, float], VehicleModel]] = {
    "quadrotor": quadrotor.from_config,
    "car": car.from_config,
    "unicycle": unicycle.from_config,
    "double_integrator": double_integrator.from_config,
    "linear": linear.from_config,
}
MODEL_NAMES = tuple(BUILDERS)


def build_model(model_name: str, cfg: Mapping, dt: float) -> VehicleModel:
    """The vehicle model ``model_name`` from the scenario's ``vehicle`` mapping ``cfg``.

    ``cfg`` may still hold ``model`` (must then equal ``model_name``) and ``initial_state``
    (ignored here; the scenario loader reads it through ``model.state_names``). Raises
    :class:`ModelConfigError` naming the offending key (relative to ``vehicle``; the
    mapping itself is key ``""``), and ValueError for a bad ``dt``.
    """
    dt = check_dt(dt)
    if not isinstance(cfg, Mapping):
        raise ModelConfigError("", f"the vehicle block must be a mapping, got {describe(cfg)}")
    if model_name not in BUILDERS:
        raise ModelConfigError("model", f"unknown model {model_name!r}; known models: "
                                        f"{', '.join(MODEL_NAMES)}")
    if "model" in cfg and cfg["model"] != model_name:
        raise ModelConfigError("model", f"{cfg['model']!r} differs from the requested "
                                        f"model {model_name!r}")
    return BUILDERS[model_name](cfg, dt)


__all__ = ["AffineMode", "BUILDERS", "MODEL_NAMES", "ModelConfigError", "Plant",
           "VehicleModel", "build_model", "zoh"]
