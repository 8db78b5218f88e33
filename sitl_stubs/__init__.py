"""Stand-ins for real vehicles: a PX4-like MAVLink stub flying the planner's dynamics.

``python -m sitl_stubs.vehicle --model quadrotor --mavlink udpin:127.0.0.1:14560`` runs it
as a process; :class:`StubVehicle` runs it in a thread of the calling process.
"""

from sitl_stubs.autopilot import DEFAULT_HOME, StubVehicle
from sitl_stubs.control import Setpoint
from sitl_stubs.geo import LocalFrame
from sitl_stubs.models import MODEL_NAMES, StubModel, load_stub_model
from sitl_stubs.sim import FlightMode, LandedState, VehicleSim

__all__ = ["DEFAULT_HOME", "FlightMode", "LandedState", "LocalFrame", "MODEL_NAMES",
           "Setpoint", "StubModel", "StubVehicle", "VehicleSim", "load_stub_model"]
