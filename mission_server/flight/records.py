"""The mission manager's records: :class:`PlannedMission` (the outcome of planning),
:class:`FlightRecord` (what happened in a flight) and ``Leg`` (what the flight loop flies
in a cycle: its scenarios and the current plan)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mission_server.missions.items import MissionItem

__all__ = ["PlannedMission", "FlightRecord", "Leg"]


@dataclass
class PlannedMission:
    """The outcome of planning the current plans.

    ``status``: ``ok`` (a verified plan), ``refused`` (the mission cannot be translated),
    ``infeasible`` (proven, or found by the static analysis), ``failed`` (no plan within the
    time limit, or an internal error). ``result`` MAV_RESULT for COMMAND_ACK; ``message`` the
    STATUSTEXT; ``scenario`` the true scenario (monitor), ``planning`` the one with the margins
    (planner); ``plan`` the :class:`~mission_server.planning.planner.PlanResult`. ``check``: the
    planning scenario with the workspace 1 mm less shrunk (verification); ``base_planning`` /
    ``base_check``: the same without the traffic; ``t0``: the vehicle time the plan's time 0
    stands for (None: the start of the flight); ``traffic_version`` / ``traffic_names``: the
    traffic picture planned around; ``done``: the tasks done before (a resumed cycle: the
    specification asks only for the rest).
    """

    key: tuple
    status: str
    result: int
    message: str
    start: np.ndarray
    scenario: Any = None
    planning: Any = None
    plan: Any = None
    altitude: float = 0.0
    items: tuple[tuple[MissionItem, ...], ...] = ((), (), ())
    wall_time: float = 0.0
    check: Any = None
    base_planning: Any = None
    base_check: Any = None
    t0: float | None = None
    traffic_version: int = 0
    traffic_names: tuple[str, ...] = ()
    done: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass
class FlightRecord:
    """What happened in a flight (the demo prints it). Times are plan seconds (0 = the switch
    to OFFBOARD); ``positions`` the flown samples (ENU x, y at k dt); ``telemetry`` every
    LOCAL_POSITION_NED of the flight as (plan time, n, e, d); ``tasks_done`` task -> (item
    seq, plan time the dwell was done); ``replans`` the planner's records; ``late`` the late
    replans; ``satisfied`` / ``robustness`` the monitor on the flown samples (true regions).
    ``cycle``: the cycle of the resurvey loop (1 for a single mission); ``truth``: the
    scenario the flown samples are judged on (horizon and moving regions of the cycle);
    ``traffic_replans`` / ``holds``: plans spliced in around traffic, stops for traffic;
    ``traffic_clearance`` (m, to the protection volumes, from every LOCAL_POSITION_NED and
    between them) and the ICAO of the closest aircraft; ``traffic_seen``: ICAOs;
    ``utc_start``: wall clock (time.time()) at the start; ``resumed_tasks``: tasks done
    before a restart of the server; ``link_losses`` / ``outage`` / ``outage_tasks``: vehicle
    link outages that cut the cycle (its rest was planned again), the wall seconds from the
    cut to that plan, the tasks done before the last one."""

    dt: float
    times: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    telemetry: list[tuple[float, float, float, float]] = field(default_factory=list)
    tasks_done: dict[str, tuple[int, float]] = field(default_factory=dict)
    replans: list[Any] = field(default_factory=list)
    late: int = 0
    satisfied: bool | None = None
    robustness: float | None = None
    outcome: str = "flying"
    message: str = ""
    wall_start: float = 0.0
    wall_end: float = 0.0
    stream_max_gap: float = 0.0  # longest wall interval between two setpoints
    plan_positions: np.ndarray | None = None
    cycle: int = 1
    truth: Any = None
    traffic_replans: int = 0
    holds: int = 0
    traffic_clearance: float = math.inf
    traffic_closest: Any = None
    traffic_seen: set = field(default_factory=set)
    utc_start: float = 0.0
    resumed_tasks: tuple[str, ...] = ()
    resumed: bool = False
    plan_key: tuple[int, ...] = ()
    recorded: bool = False
    link_losses: int = 0                 # vehicle link outages that cut this cycle
    outage: float = 0.0                  # wall seconds from the cut to the plan of the rest
    outage_tasks: tuple[str, ...] = ()   # tasks done before the (last) outage

    @property
    def flown(self) -> np.ndarray:
        return np.array(self.positions, dtype=float).reshape(-1, 2)


@dataclass
class Leg:
    """What the flight loop flies in a cycle: the cycle's scenarios (time 0 = the cycle's
    start; ``truth`` without margins or traffic, ``base_plan`` / ``base_check`` with the
    margins, without traffic, ``planning`` with the traffic the planner avoids), the current
    plan (states / inputs of the whole cycle, history included) and its replanner."""

    truth: Any
    base_plan: Any
    base_check: Any
    planning: Any
    states: np.ndarray
    inputs: np.ndarray
    planner: Any = None
    version: int = -1
    traffic: tuple[str, ...] = ()

    @property
    def N(self) -> int:
        return int(self.states.shape[0]) - 1
