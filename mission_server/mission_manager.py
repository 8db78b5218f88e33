"""The mission manager: plan the uploaded mission, fly it with setpoints, report progress.

:class:`MissionManager` hooks into a :class:`~mission_server.server.MissionServer` (its hooks
``on_plan_changed``, ``on_mission_start``, ``on_mission_mode``, ``on_vehicle_message``,
``on_gcs_message``) and does everything slow in its own worker thread; the server's protocol
loop only ever takes a lock for a few microseconds.

Life cycle
----------
1. **Planning, before the start.** Once the mission, fence and rally plans have been quiet
   for ``preplan_delay`` seconds after an upload (and the home position is known: the
   manager asks the vehicle for HOME_POSITION and GPS_GLOBAL_ORIGIN), the worker builds the
   scenario (:func:`~mission_server.mission_spec.mission_to_scenario`: the local frame is
   centred on the vehicle's GPS_GLOBAL_ORIGIN, else its HOME_POSITION, else ``home`` of the
   settings; the start is the vehicle's measured position, the height the take-off
   altitude) and plans it with the flight margins (below) within ``time_limit`` seconds:
   first :func:`staged_plan` (the tasks one at a time, nearest first, each a small MILP, then
   a stop at rest in the end region; seconds where the whole MILP takes minutes to find any
   plan), then the whole MILP at that horizon with the staged plan as hint for at most
   ``improve_time`` s (kept when it is cheaper and verified); the whole MILP alone when the
   staged plan fails. Every plan flown has passed :func:`~mission_server.verification.
   check_plan`. STATUSTEXT says ``plan found: cost C, N steps of dt s`` or why there is none
   (``mission infeasible: ...``, ``mission refused: ...`` for a mission the translation
   rejects, ``no plan: ...`` when the time limit ran out). While a single mission flies,
   uploads of the mission and fence plans are refused (MISSION_ACK DENIED); a resurvey
   accepts them for its next cycle (below).
2. **The start** (MAV_CMD_MISSION_START, or DO_SET_MODE to PX4's AUTO.MISSION as MAVSDK's
   ``start_mission`` sends). The COMMAND_ACK comes from the planning result: ACCEPTED (a
   verified plan of the current plans from about here), DENIED (infeasible / refused, with the
   STATUSTEXT again), FAILED (no plan within the time limit, internal error), or
   IN_PROGRESS (planning still runs: the final COMMAND_ACK follows when it ends, and the
   mission starts then if it is ACCEPTED). A refused mission never arms the vehicle.
3. **Flight.** Arm (MAV_CMD_COMPONENT_ARM_DISARM), take off to the plan's altitude
   (quadrotor; MAV_CMD_NAV_TAKEOFF, altitude AMSL), stream the plan's first setpoint for
   ``offboard_warmup`` vehicle seconds, switch to PX4's OFFBOARD (DO_SET_MODE, custom main
   mode 6), then stream the plan (:mod:`mission_server.setpoints`: interpolated positions,
   velocities and accelerations, ENU -> NED) at ``setpoint_rate`` per *vehicle* second (so
   ``setpoint_rate * speedup`` per wall second, at least 10, at most 250), from a second
   thread that never waits for the planner.
4. **Every sample** t_k = t_start + k dt of vehicle time: the flown position at t_k
   (LOCAL_POSITION_NED interpolated to t_k) joins the history; the MTL monitor on the
   history decides whether each task's formula ``F G[0,d] T`` now holds (then
   MISSION_ITEM_REACHED of its item and a STATUSTEXT); MISSION_CURRENT names the task the plan
   does next (the server sends it at 1 Hz); and :class:`~mission_server.receding.
   RecedingHorizonPlanner` replans from the measured state (LOCAL_POSITION_NED and ATTITUDE
   back in the planner's ENU states; the other states come from the plan) for the *next*
   sample k+1: its start state is the plan's state at k+1 plus the tracking error measured
   at k, and it must be ready before t_k+1 (solver deadline 0.7 of the wall time left). A
   replan that is not ready by then is *late* (STATUSTEXT ``replan late``, at most one per
   ``late_report_period`` wall seconds) and is discarded, since the vehicle is past its
   first sample; samples passed meanwhile are recorded but not replanned from, and the plan
   in flight stays the last verified one. The last ``window`` steps are not replanned: a
   window there has no verified tail to rejoin, and the plan's end (at rest in the end
   region) is flown as planned.
5. **The end**: the horizon reached, or earlier when every task is done, the vehicle is in
   the end region and the rest of the plan holds still there (below 0.1 m/s). The monitor
   checks the whole specification on the flown samples (true regions, no margins),
   STATUSTEXT ``mission complete: ...``, MISSION_ITEM_REACHED of the last item,
   MISSION_CURRENT seq = total with MISSION_STATE_COMPLETE (MAVSDK: progress current == total
   is "finished"); once the vehicle has settled on the last setpoint, LAND (``end_action:
   land``, aerial vehicles) or AUTO.LOITER (``hold``).

The vehicle's time
------------------
Vehicle time is ``time_boot_ms`` of its LOCAL_POSITION_NED and ATTITUDE, extrapolated between
messages with the speedup: ``speedup`` of the settings, or, when None, measured as the
ratio of vehicle to wall time over the last seconds of telemetry (1 for a real vehicle; the
stub's ``--speedup``). The manager asks the vehicle for LOCAL_POSITION_NED and ATTITUDE at
``telemetry_rate`` wall Hz (MAV_CMD_SET_MESSAGE_INTERVAL) when that is set; between messages
the flown position at a sample time is interpolated.

Flight margins
--------------
A real vehicle does not fly the plan exactly. Plans are made with ``margin`` metres of
robustness: "inside a task region" is planned ``margin`` deep (``EncoderOptions.inset``),
"outside an obstacle" ``margin`` clear (``clearance``) and the workspace (inclusion fence)
is shrunk by ``margin``; and with the vehicle's velocity-type bounds (velocity, angle,
acceleration, speed, turn rate) scaled by ``derate``, so that its position controller keeps
authority to correct. The flown trajectory is judged on the true regions.

Resurvey (``serve --resurvey [CYCLES]``, ``mission_manager.resurvey``; docs/resurvey.md)
---------------------------------------------------------------------------------------
With ``resurvey`` (N cycles, or true: until stopped or cleared) a cycle ends where a mission
would (at rest in the end region, the specification's end condition) but the vehicle does
not land: it hovers on the last setpoint (OFFBOARD) while the manager plans the next cycle
from its measured position, with the plans current then (an upload during a cycle is
accepted, MISSION_ACK ACCEPTED, and flies from the next cycle on; without resurvey uploads of
the mission and fence plans stay refused while flying) and the obstacles where they will be
when it starts (moving obstacles translated to the cycle's start, traffic). STATUSTEXT
``cycle 2/3 start: ...`` and ``cycle 2/3 complete: spec satisfied (margin 0.31 m), min
clearance 1.20 m``; MISSION_CURRENT goes back to the first item (ACTIVE) and
MISSION_ITEM_REACHED is sent again for every task each cycle. A MISSION_CLEAR_ALL ends the
loop at the end of the cycle flying (``resurvey ends after cycle N: the mission was
cleared``), then the end action. Each cycle leaves a :class:`~mission_server.cycles.
CycleRecord` (``cycles``; a JSON ``cycle`` record in the state store): times, plan cost,
replans (accepted / late), the smallest clearance to any obstacle (static, moving, traffic;
on the flown samples, on every LOCAL_POSITION_NED and between them) and the verdict and
robustness of the specification on the flown cycle. A plan record is written after every
planning.

Traffic
-------
ADSB_VEHICLE from either link feeds a :class:`~mission_server.traffic.TrafficPicture` (config
section ``traffic:``, ``traffic: false`` to ignore it) in the mission's local frame, stamped
with vehicle time. Every plan avoids the protection volumes of the aircraft whose vertical
band contains the flight altitude (moving regions ``ADSBxxxxxx``, ``G !(ADSB...)``): the
first plan of each cycle, the plan of a resumed cycle and, in flight, the receding-horizon
replans: when the picture's version changes (a report that matters, an aircraft dropped as
stale) the flight loop rebuilds the replanner's scenario at the next sample with
``G[t_k+1, inf] !(ADSB...)`` (the history is not constrained by a backwards prediction) and
checks the plan in flight against the new picture (samples and segments, half the flight
margin). When it conflicts at sample k_c:

* *plan around it*: if the conflict leaves at least ``traffic_replan_time`` wall seconds (in
  samples, + 3), a plan for the rest of the cycle (the tasks not done yet, the end, every
  obstacle where it will be) is made in a thread from the state predicted at a sample k_s
  before the conflict, while the vehicle flies on; verified (check_plan), it is spliced in at
  k_s (STATUSTEXT ``traffic: new plan around ADSB... from T s``);
* *stop*: otherwise, or when that plan is not ready in time or fails its check, the vehicle
  brakes to a hold where it is (a straight deceleration at 1 m/s^2 as the reference, still in
  OFFBOARD; STATUSTEXT warning ``traffic: ... holding position``) and the rest of the cycle is
  planned from the hold, again and again until a plan is found (the aircraft moved on) or
  ``traffic_hold_timeout`` vehicle seconds passed (then the mission is aborted: AUTO.LOITER).
  Stopping is chosen only when the hold keeps clear longer than the plan would; else the
  manager keeps flying and replans at once. This is what a pilot does: give
  way, wait, go on.

Resume after a restart
----------------------
With a state store (``server.state_store``) the manager saves its progress (cycle, tasks done
with their times, the plans' CRCs, the resurvey count, the cycle's start) when a cycle starts,
when a task is done (before it is announced) and when a cycle ends, and removes it when the
loop ends or the mission is aborted (not when the server is stopped: a restart resumes). A
manager that starts with progress waits for the vehicle (heartbeat, position, home; at most
``resume_wait`` s, and up to 2 s for a ground station to reconnect); if the vehicle is armed
and in the air (held by its offboard failsafe), it plans the rest of the cycle (the tasks not
yet done) from where the vehicle is (STATUSTEXT ``resuming cycle N after restart: tasks done
...``), re-enters OFFBOARD, finishes the cycle (its record says ``resumed``) and the remaining
cycles. Plans replaced since the cycle started: the next cycle starts with them. A vehicle on
the ground: the progress is dropped.

Failures
--------
What a drone operator expects when something breaks while the vehicle flies:

* **The solver.** Every receding-horizon replan runs in a thread of its own; the flight loop
  (monitor, MISSION_CURRENT, the OFFBOARD check) never waits for it, and the setpoint stream
  (its own thread) always samples the last verified plan. A replan that raises is reported
  (STATUSTEXT ``manager error (replan): ...; flying the last verified plan``, at most one per
  ``late_report_period`` with a count) and its plan dropped; one still running at its sample
  is late (``replan late: ...``); one running five times its budget (and >= 2 s) is
  ``replanner stuck`` (no new replan until it returns, ``replanner back after ...``; a Python
  thread cannot be killed). A rest-of-cycle plan around traffic not ready when needed counts
  as late (a dodge becomes a stop). The plan of a cycle (or of the rest of one, below) runs
  with a wall deadline of ``time_limit + solver_grace``: a planner that raises, times out or
  hangs leaves the vehicle holding on the last setpoint where the last cycle ended (OFFBOARD,
  at home) and is tried again ``cycle_plan_tries`` times, ``cycle_retry_wait`` s apart
  (``cycle 3: no plan yet (the planner hung); holding, trying again in 2 s (2/3)``); then the
  loop ends with the reason (``resurvey ends after cycle 2: cycle 3 has no plan (...)``) and
  the end action. A planning given up as hung says nothing when it returns after all. No plan
  is flown that has not passed its check.
* **The vehicle link.** No HEARTBEAT for ``vehicle_link_timeout`` wall seconds: STATUSTEXT
  ``vehicle link lost: no HEARTBEAT for 3.0 s; setpoints and commands stopped``, nothing more
  is sent to the vehicle (no setpoints, no commands; the server's own 1 Hz companion HEARTBEAT
  goes on), MISSION_CURRENT says PAUSED, and the vehicle's own offboard failsafe holds it (as
  PX4 does after COM_OF_LOSS_T). Samples are never recorded from a silent link (at most half a
  wall second extrapolated). At the first HEARTBEAT after it: ``vehicle link back after 7.2
  s``; a flight in progress is picked up as after a restart: the vehicle must be armed, in the
  air and holding (OFFBOARD or AUTO.LOITER / READY) and no ground station may have commanded
  it meanwhile (else the mission is aborted and the vehicle left to it); the rest of the
  cycle (the tasks not done yet, the end) is planned from where it holds (``resuming cycle
  1/2 after the link outage: tasks done T1; planning the rest from here``), OFFBOARD is
  entered again, MISSION_CURRENT is ACTIVE on the next task (``cycle 1/2 goes on: 1 task
  left, 9 s plan``) and the loop goes on; the cycle's record counts ``link_losses`` and is
  judged on the rest. A link that stays away for ``vehicle_link_wait`` s aborts the mission.
  Between cycles, the next cycle is planned once the link is back and flown after OFFBOARD is
  entered again; at the end, the end action waits for the link. A silence too short to be a
  loss that still made the vehicle fail safe into a hold (no ground-station mode command
  meanwhile) is treated the same way.
* **The ground station.** Its loss changes nothing for the mission (``ground station lost:
  ...; the mission goes on``); a ground station that comes back (a HEARTBEAT after
  ``gcs_link_timeout`` s of silence) gets MISSION_CURRENT at once and a STATUSTEXT of where
  things stand (``ground station back: cycle 2/3 flying, 5 s in, tasks done T1``).

An exception while monitoring is reported (STATUSTEXT ``manager error: ...``) and the flight
goes on with the last verified plan. The vehicle leaving OFFBOARD (failsafe, a ground
station's mode change) for ``offboard_grace`` vehicle seconds aborts the mission (STATUSTEXT
``mission aborted: ...``, MISSION_STATE_PAUSED), except after a link outage as above. A failed
arm, take-off or mode switch aborts it too. In an endless resurvey the manager keeps the
newest ``EVENTS_KEPT`` STATUSTEXTs and ``CYCLES_KEPT`` cycle records in memory (every record
is in the state store).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from encoders.mtl import holds, parse, robustness
from encoders.regions import Region, labels, margins
from mission_server.cycles import (
    CycleRecord,
    ResurveyError,
    braking_states,
    check_progress,
    cycles_text,
    first_conflict,
    make_progress,
    parse_resurvey,
    region_clearance,
    rest_spec,
    shift_moving,
    traffic_clearance,
    with_avoided,
)
from mission_server.mavlink_links import mavlink
from mission_server.mission_items import MissionItem, MissionType, plan_crc32
from mission_server.mission_protocol import (
    MISSION_STATE_ACTIVE,
    MISSION_STATE_COMPLETE,
    MISSION_STATE_PAUSED,
    PlanRejected,
)
from mission_server.setpoints import (
    TYPE_MASK_POSITION_VELOCITY_ACCELERATION,
    TYPE_MASKS,
    PlanReference,
    SetpointStreamer,
    setpoint_message,
)

log = logging.getLogger(__name__)

__all__ = [
    "ManagerSettings",
    "ManagerSettingsError",
    "MissionManager",
    "PlannedMission",
    "FlightRecord",
    "CycleRecord",
    "VehicleTelemetry",
    "statustext_messages",
    "planner_state",
    "staged_plan",
    "add_serve_arguments",
    "run_serve",
]

# MAVLink numbers used here
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_AUTO_LOITER = 3
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MSG_ID_ATTITUDE = 30
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_GPS_GLOBAL_ORIGIN = 49
MSG_ID_HOME_POSITION = 242
MAV_CMD_REQUEST_MESSAGE = 512
SEVERITY_CRITICAL, SEVERITY_ERROR, SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 2, 3, 4, 5, 6

CMD_NAV_TAKEOFF = 22
#: commands of a ground station that change what the vehicle flies (loiter, RTL, land,
#: DO_SET_MODE, reposition, pause/continue, arm/disarm)
_MODE_COMMANDS = frozenset({17, 20, 21, 176, 192, 193, 400})
_RELATIVE_FRAMES = (3, 6)

#: STATUSTEXTs (``events``) and cycle records (``cycles``) kept in memory (the newest; an
#: endless resurvey must not grow without bound; the state store keeps every record)
EVENTS_KEPT, CYCLES_KEPT = 1000, 500

#: wall seconds a resume waits for a ground station's HEARTBEAT (it reconnects within ~1 s)
RESUME_GCS_WAIT = 2.0

#: bound keys of the vehicle blocks that ``derate`` scales (vehicles/*.py)
DERATED_BOUNDS = ("velocity", "angle", "acceleration", "speed", "turn_rate")


class ManagerSettingsError(ValueError):
    """A setting of the mission manager is out of range (the message names it)."""


# ----------------------------------------------------------------------------- settings


@dataclass
class ManagerSettings:
    """How the manager plans and flies (see the module docstring).

    ``spec``: :class:`~mission_server.mission_spec.MissionSpecSettings` (None: defaults);
    ``moving_obstacles``: :class:`~mission_server.mission_spec.MovingObstacle` list;
    ``home``: (lat, lon, alt) used when the vehicle tells none. ``backend``, ``time_limit``
    (s, everything included), ``gap``, ``threads``: the initial full-horizon plan;
    ``first_plan``: ``staged`` (:func:`staged_plan`, then the full MILP improves it with the
    staged plan as hint for at most ``improve_time`` s with ``replan_backend``; stages of at
    most ``stage_time`` s) or ``milp`` (the full MILP alone). ``margin`` (m) and ``derate``
    (factor in (0, 1]): the flight margins. ``replan`` with ``replan_backend`` and ``window``
    (steps). ``speedup``: vehicle seconds per wall second (None: measured). ``setpoint_rate``:
    setpoints per vehicle second. ``type_mask``: 3072 (position, velocity, acceleration; the
    default: without the acceleration feed-forward a position controller lags a / (kp kv)
    behind an accelerating reference), 3520 (position, velocity) or 3576 (position).
    ``offboard_warmup``: vehicle seconds of setpoints before OFFBOARD. ``takeoff_altitude``
    (m above home; None: the NAV_TAKEOFF item's relative altitude, else the first task's, else
    the vehicle block's). ``end_action``: ``land`` or ``hold``. ``preplan_delay``: wall seconds
    of quiet after an upload before planning. ``start_tolerance`` (m): a plan made from
    farther away than this is made again at the start. ``command_timeout`` (wall s per try,
    3 tries), ``takeoff_timeout`` (vehicle s), ``offboard_grace`` (vehicle s),
    ``late_report_period`` (wall s). ``telemetry_rate``: wall Hz to ask of the vehicle for
    LOCAL_POSITION_NED and ATTITUDE (MAV_CMD_SET_MESSAGE_INTERVAL; None: its own rates).
    ``replan_nice``: the flight loop (monitor and replans) runs in a thread this much nicer
    than the setpoint stream (Linux; 0: same priority), so that a solver hogging the CPU does
    not starve the stream into the vehicle's offboard failsafe. ``resurvey``: None / false / 0
    (a single mission), true (cycles until stopped or cleared) or the number of cycles
    (``cycles`` gives None, -1 or N). ``traffic``: a :class:`~mission_server.traffic.
    TrafficSettings` (the config's top-level ``traffic:`` section), False (ADSB_VEHICLE is
    ignored) or None (the defaults). ``traffic_replan_time``: wall seconds a plan around
    traffic may take in flight; ``traffic_hold_timeout``: vehicle seconds of holding for
    traffic before the mission is aborted. ``resume_wait``: wall seconds a restarted manager
    waits for the vehicle before it gives up resuming. Failures (module docstring):
    ``vehicle_link_timeout`` wall seconds without a HEARTBEAT from the vehicle mean its link
    is lost (MAVSDK's 3 s); ``vehicle_link_wait`` wall seconds a flight waits for it to come
    back before the mission is aborted (the vehicle's own failsafe has it);
    ``gcs_link_timeout`` wall seconds without a ground station HEARTBEAT mean the ground
    station is gone (the mission goes on); ``solver_grace`` wall seconds a planning may run
    past its time limit before it is given up as hung; ``cycle_plan_tries`` tries, each
    ``cycle_retry_wait`` wall seconds after the last, to plan a cycle (or the rest of one
    after a link loss) that fails (solver timeout or error; traffic) before giving up.
    """

    spec: Any = None
    moving_obstacles: tuple = ()
    home: tuple[float, float, float] | None = None
    backend: str = "highs"
    time_limit: float = 30.0
    first_plan: str = "staged"
    stage_time: float = 3.0
    improve_time: float = 5.0
    gap: float = 0.05
    threads: int = 1
    margin: float = 0.2
    derate: float = 0.75
    replan: bool = True
    replan_backend: str = "scip"
    window: int = 10
    measured_attitude: bool = False
    speedup: float | None = None
    setpoint_rate: float = 20.0
    type_mask: int = TYPE_MASK_POSITION_VELOCITY_ACCELERATION
    offboard_warmup: float = 1.0
    takeoff_altitude: float | None = None
    end_action: str = "land"
    preplan_delay: float = 1.5
    start_tolerance: float = 0.3
    command_timeout: float = 1.0
    takeoff_timeout: float = 30.0
    offboard_grace: float = 0.5
    late_report_period: float = 3.0
    telemetry_rate: float | None = None
    replan_nice: int = 5
    resurvey: Any = None
    traffic: Any = None
    traffic_replan_time: float = 2.0
    traffic_hold_timeout: float = 120.0
    resume_wait: float = 10.0
    vehicle_link_timeout: float = 3.0
    vehicle_link_wait: float = 60.0
    gcs_link_timeout: float = 5.0
    solver_grace: float = 5.0
    cycle_plan_tries: int = 3
    cycle_retry_wait: float = 2.0

    @property
    def cycles(self) -> int | None:
        """Cycles to fly: None = a single mission, -1 = until stopped or cleared, else N."""
        return parse_resurvey(self.resurvey)

    def __post_init__(self) -> None:
        from encoders.backends import BACKENDS
        from mission_server.mission_spec import MissionSpecSettings, MovingObstacle

        if self.spec is None:
            self.spec = MissionSpecSettings()
        elif isinstance(self.spec, Mapping):
            self.spec = MissionSpecSettings.from_mapping(self.spec)
        obstacles = []
        for i, o in enumerate(self.moving_obstacles or ()):
            obstacles.append(o if isinstance(o, MovingObstacle)
                             else MovingObstacle.from_mapping(o, f"moving_obstacles[{i}]"))
        self.moving_obstacles = tuple(obstacles)
        if self.home is not None:
            if not isinstance(self.home, (list, tuple)) or len(self.home) != 3 \
                    or not all(_finite(v) for v in self.home):
                raise ManagerSettingsError(f"home must be [lat, lon, alt] (three numbers), got {_show(self.home)}")
            self.home = tuple(float(v) for v in self.home)  # type: ignore[assignment]
        for name in ("backend", "replan_backend"):
            v = str(getattr(self, name)).lower()
            if v not in BACKENDS:
                raise ManagerSettingsError(f"{name}: unknown backend {_show(v)}; choose one of {', '.join(BACKENDS)}")
            setattr(self, name, v)
        if self.first_plan not in ("staged", "milp"):
            raise ManagerSettingsError(f"first_plan must be 'staged' or 'milp', got {_show(self.first_plan)}")
        for name in ("time_limit", "setpoint_rate", "command_timeout", "takeoff_timeout", "stage_time"):
            if not (_finite(getattr(self, name)) and getattr(self, name) > 0):
                raise ManagerSettingsError(f"{name} must be a positive number, got {_show(getattr(self, name))}")
        for name in ("margin", "improve_time", "offboard_warmup", "preplan_delay", "start_tolerance", "offboard_grace",
                     "late_report_period"):
            if not (_finite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ManagerSettingsError(f"{name} must be a number >= 0, got {_show(getattr(self, name))}")
        if not (_finite(self.gap) and 0 <= self.gap < 1):
            raise ManagerSettingsError(f"gap must be a relative gap in [0, 1), got {_show(self.gap)}")
        if not (_finite(self.derate) and 0 < self.derate <= 1):
            raise ManagerSettingsError(f"derate must be a factor in (0, 1], got {_show(self.derate)}")
        for name, lo in (("threads", 1), ("window", 1), ("replan_nice", 0), ("cycle_plan_tries", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ManagerSettingsError(f"{name} must be an integer >= {lo}, got {_show(v)}")
        if self.speedup is not None and not (_finite(self.speedup) and self.speedup > 0):
            raise ManagerSettingsError(f"speedup must be a positive number (or null: measured), "
                                       f"got {_show(self.speedup)}")
        if self.type_mask not in TYPE_MASKS:
            raise ManagerSettingsError(f"type_mask must be one of {', '.join(map(str, TYPE_MASKS))}, "
                                       f"got {_show(self.type_mask)}")
        if self.takeoff_altitude is not None and not (_finite(self.takeoff_altitude) and self.takeoff_altitude > 0):
            raise ManagerSettingsError(f"takeoff_altitude must be a positive number of metres, got "
                                       f"{_show(self.takeoff_altitude)}")
        if self.end_action not in ("land", "hold"):
            raise ManagerSettingsError(f"end_action must be 'land' or 'hold', got {_show(self.end_action)}")
        if not isinstance(self.replan, bool):
            raise ManagerSettingsError(f"replan must be true or false, got {_show(self.replan)}")
        try:
            parse_resurvey(self.resurvey, "resurvey")
        except ResurveyError as e:
            raise ManagerSettingsError(str(e)) from None
        for name in ("traffic_replan_time", "traffic_hold_timeout", "resume_wait", "vehicle_link_timeout",
                     "vehicle_link_wait", "gcs_link_timeout", "solver_grace", "cycle_retry_wait"):
            if not (_finite(getattr(self, name)) and getattr(self, name) > 0):
                raise ManagerSettingsError(f"{name} must be a positive number of seconds, "
                                           f"got {_show(getattr(self, name))}")
        self.traffic = _traffic_settings(self.traffic, "traffic")

    @classmethod
    def from_config(cls, data: Mapping[str, Any] | None, where: str = "config", **overrides: Any) -> "ManagerSettings":
        """Settings from a configuration mapping: the ``mission_manager`` section (keys = the
        field names, except ``spec``, ``moving_obstacles`` and ``traffic``), the ``mission_spec``
        section (:func:`~mission_server.mission_spec.parse_mission_config`) and the ``traffic``
        section (:meth:`~mission_server.traffic.TrafficSettings.from_mapping`, or ``false``).
        ``overrides`` (e.g. from the command line) win; ``ordered=True`` sets ``spec.ordered``."""
        from mission_server.mission_spec import MissionSpecError, parse_mission_config

        data = data or {}
        if not isinstance(data, Mapping):
            raise ManagerSettingsError(f"{where}: expected a mapping at the top level")
        try:
            spec, obstacles = parse_mission_config(data, where)
        except MissionSpecError as e:
            raise ManagerSettingsError(str(e)) from None
        section = data.get("mission_manager") or {}
        if not isinstance(section, Mapping):
            raise ManagerSettingsError(f"{where}: mission_manager must be a mapping of settings")
        known = [f.name for f in dataclasses.fields(cls) if f.name not in ("spec", "moving_obstacles", "traffic")]
        unknown = sorted(str(k) for k in section if k not in known)
        if unknown:
            raise ManagerSettingsError(f"{where}: mission_manager: unknown setting(s) {', '.join(unknown)}; "
                                       f"known: {', '.join(known)}")
        values = dict(section)
        if "traffic" in data:
            raw = data["traffic"]
            values["traffic"] = False if raw is False else _traffic_settings({} if raw is None else raw,
                                                                             f"{where}: traffic")
        ordered = overrides.pop("ordered", None)
        values.update({k: v for k, v in overrides.items() if v is not None})
        if ordered:
            spec = dataclasses.replace(spec, ordered=True)
        try:
            return cls(spec=spec, moving_obstacles=obstacles, **values)
        except MissionSpecError as e:
            raise ManagerSettingsError(str(e)) from None
        except TypeError as e:
            raise ManagerSettingsError(f"{where}: mission_manager: {e}") from None


def _show(v: Any, limit: int = 40) -> str:
    """``repr(v)`` cut to ``limit`` characters (a 400-digit number from a config file)."""
    try:
        text = repr(v)
    except ValueError:  # an int too large to print
        text = f"<{type(v).__name__} too large to print>"
    return text if len(text) <= limit else text[: limit - 4] + " ..."


def _finite(v: Any) -> bool:
    """A real number (not a bool) that is finite as a float: a huge int (10**400) is not."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _traffic_settings(value: Any, where: str) -> Any:
    """``traffic`` of the settings: False (ignore ADSB_VEHICLE), a TrafficSettings, or None
    (the defaults, when mission_server.traffic is installed). A mapping is the config's
    ``traffic:`` section (TrafficSettings.from_mapping; its errors name the key)."""
    if value is False or value is None:
        return value
    try:
        from mission_server.traffic import TrafficError, TrafficSettings
    except ImportError as e:  # pragma: no cover - the traffic module ships with the server
        raise ManagerSettingsError(f"{where}: traffic avoidance is not available ({e})") from None
    if isinstance(value, TrafficSettings):
        return value
    if isinstance(value, Mapping):
        try:
            return TrafficSettings.from_mapping(value, where)
        except TrafficError as e:
            raise ManagerSettingsError(str(e)) from None
    raise ManagerSettingsError(f"{where} must be a mapping of traffic settings (radius, height, stale_after, "
                               f"replan_shift, lookahead, max_speed) or false, got {_show(value)}")


# ----------------------------------------------------------------------------- STATUSTEXT


def statustext_messages(severity: int, text: str) -> list[Any]:
    """STATUSTEXT message(s) for ``text``: one when it fits 50 bytes, else MAVLink 2 chunks of
    50 bytes sharing an ``id`` (1..65535) with ``chunk_seq`` 0, 1, ... (MAVSDK and
    QGroundControl reassemble them)."""
    data = text.encode("utf-8", "replace")
    if len(data) <= 50:
        return [mavlink.MAVLink_statustext_message(int(severity), data)]
    statustext_messages.counter = statustext_messages.counter % 65535 + 1  # type: ignore[attr-defined]
    sid = statustext_messages.counter  # type: ignore[attr-defined]
    chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
    return [mavlink.MAVLink_statustext_message(int(severity), c, sid, n) for n, c in enumerate(chunks)]


statustext_messages.counter = 0  # type: ignore[attr-defined]


# ----------------------------------------------------------------------------- telemetry


@dataclass(frozen=True)
class _Sample:
    t: float      # vehicle seconds (time_boot_ms)
    wall: float   # monotonic wall time of receipt
    pos: np.ndarray  # ENU
    vel: np.ndarray  # ENU


class VehicleTelemetry:
    """What the vehicle tells, kept from the messages the server relays (thread-safe).

    Vehicle time and its speedup (module docstring), LOCAL_POSITION_NED in ENU with its
    times, the last ATTITUDE, armed state and PX4 custom mode from the HEARTBEAT, the home
    (HOME_POSITION) and origin (GPS_GLOBAL_ORIGIN), and COMMAND_ACKs addressed to the
    manager's ids.
    """

    def __init__(self, own_ids: tuple[int, int], speedup: float | None = None, keep: int = 6000) -> None:
        self.own_ids = own_ids
        self.fixed_speedup = speedup
        self._lock = threading.Condition()
        self._samples: deque[_Sample] = deque(maxlen=keep)
        self._clock: deque[tuple[float, float]] = deque(maxlen=400)  # (wall, vehicle t)
        self.attitude: tuple[float, float, float, float, float, float] | None = None  # NED roll pitch yaw, rates
        self.armed = False
        self.custom_main = -1
        self.custom_sub = -1
        self.heartbeat_wall = -math.inf
        self.mav_type = -1
        self.home: tuple[float, float, float] | None = None
        self.origin: tuple[float, float, float] | None = None
        self.landed_state = 0
        self._acks: dict[int, int] = {}
        self._ack_count = 0
        self.recording: list[tuple[float, float, float, float]] | None = None  # (t, n, e, d) during a flight
        self.last_wall = -math.inf  # monotonic time of the last message of any kind from the vehicle
        self.last_gap: tuple[float, float] = (-math.inf, 0.0)  # (end, length) of the last silence > 0.3 s

    # -- input (server thread)
    def update(self, msg: Any) -> None:
        kind = msg.get_type()
        now = time.monotonic()
        with self._lock:
            if now - self.last_wall > 0.3 and math.isfinite(self.last_wall):
                self.last_gap = (now, now - self.last_wall)
            self.last_wall = now
            if kind == "LOCAL_POSITION_NED":
                t = float(msg.time_boot_ms) / 1000.0
                pos = np.array([msg.y, msg.x, -msg.z], dtype=float)
                vel = np.array([msg.vy, msg.vx, -msg.vz], dtype=float)
                if self._samples and t < self._samples[-1].t - 1.0:  # the vehicle rebooted
                    self._samples.clear()
                    self._clock.clear()
                if not self._samples or t > self._samples[-1].t:
                    self._samples.append(_Sample(t, now, pos, vel))
                self._tick(now, t)
                if self.recording is not None:
                    self.recording.append((t, float(msg.x), float(msg.y), float(msg.z)))
            elif kind == "ATTITUDE":
                self.attitude = (float(msg.roll), float(msg.pitch), float(msg.yaw),
                                 float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
                self._tick(now, float(msg.time_boot_ms) / 1000.0)
            elif kind == "HEARTBEAT":
                if int(msg.autopilot) != MAV_AUTOPILOT_INVALID and int(msg.type) != MAV_TYPE_GCS \
                        and msg.get_srcComponent() == 1:
                    self.armed = bool(int(msg.base_mode) & MAV_MODE_FLAG_SAFETY_ARMED)
                    cm = int(msg.custom_mode)
                    self.custom_main, self.custom_sub = (cm >> 16) & 0xFF, (cm >> 24) & 0xFF
                    self.heartbeat_wall = now
                    self.mav_type = int(msg.type)
            elif kind == "HOME_POSITION":
                self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
            elif kind == "GPS_GLOBAL_ORIGIN":
                self.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
            elif kind == "EXTENDED_SYS_STATE":
                self.landed_state = int(msg.landed_state)
            elif kind == "COMMAND_ACK":
                ts, tc = int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0))
                if ts in (0, self.own_ids[0]) and tc in (0, self.own_ids[1]):
                    self._acks[int(msg.command)] = int(msg.result)
                    self._ack_count += 1
            else:
                return
            self._lock.notify_all()

    def _tick(self, wall: float, t: float) -> None:
        if not self._clock or t > self._clock[-1][1]:
            self._clock.append((wall, t))

    # -- queries
    @property
    def speedup(self) -> float:
        """Vehicle seconds per wall second (fixed, or measured over the last few seconds)."""
        if self.fixed_speedup is not None:
            return float(self.fixed_speedup)
        with self._lock:
            if len(self._clock) < 2:
                return 1.0
            w1, t1 = self._clock[-1]
            for w0, t0 in self._clock:
                if w1 - w0 <= 4.0:
                    break
            if w1 - w0 < 0.5:
                return 1.0
            return min(max((t1 - t0) / (w1 - w0), 0.05), 200.0)

    def now(self) -> float | None:
        """The vehicle's time now (seconds since its boot), None before any telemetry."""
        s = self.speedup
        with self._lock:
            if not self._clock:
                return None
            w, t = self._clock[-1]
        return t + s * (time.monotonic() - w)

    def has_position(self) -> bool:
        with self._lock:
            return bool(self._samples)

    def position(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Latest ENU position and velocity."""
        with self._lock:
            if not self._samples:
                return None
            s = self._samples[-1]
            return s.pos.copy(), s.vel.copy()

    def latest_time(self) -> float:
        with self._lock:
            return self._samples[-1].t if self._samples else -math.inf

    def position_age(self) -> float:
        """Wall seconds since the last LOCAL_POSITION_NED (inf before the first)."""
        with self._lock:
            return time.monotonic() - self._samples[-1].wall if self._samples else math.inf

    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """ENU position and velocity at vehicle time ``t``: interpolated between the messages
        around it, extrapolated with the last velocity after the last one."""
        with self._lock:
            if not self._samples:
                return None
            samples = self._samples
            last = samples[-1]
            if t >= last.t:
                return last.pos + last.vel * (t - last.t), last.vel.copy()
            # newest first: the sample times asked for are recent
            after = last
            for s in reversed(samples):
                if s.t <= t:
                    w = (t - s.t) / (after.t - s.t) if after.t > s.t else 0.0
                    return s.pos + w * (after.pos - s.pos), s.vel + w * (after.vel - s.vel)
                after = s
            first = samples[0]
            return first.pos.copy(), first.vel.copy()

    def mode(self) -> tuple[int, int]:
        with self._lock:
            return self.custom_main, self.custom_sub

    def in_offboard(self) -> bool:
        with self._lock:
            return self.custom_main == PX4_MAIN_OFFBOARD

    def clear_ack(self, command: int) -> None:
        with self._lock:
            self._acks.pop(int(command), None)

    def wait_ack(self, command: int, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        with self._lock:
            while int(command) not in self._acks:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(left)
            return self._acks.pop(int(command))

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait (wall seconds) until ``predicate()`` (called under the lock) is true."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.05))
            return True


def planner_state(model: Any, reference: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                  attitude: tuple[float, ...] | None) -> np.ndarray:
    """The planner's state vector from telemetry; states telemetry does not give keep the
    value of ``reference`` (the plan's state at that sample).

    ``pos``/``vel``: ENU. ``attitude``: ATTITUDE's (roll, pitch, yaw, p, q, r) in NED /
    forward-right-down. In ENU / forward-left-up: roll = roll, pitch = -pitch,
    yaw = pi/2 - yaw, body rates (p, -q, -r). The quadrotor model's phi / theta / p / q are
    tilts about the world axes (its yaw is 0: body x = east); for a vehicle with yaw psi the
    small-angle tilt (theta, -phi) is rotated by psi into the world frame, rates likewise.
    The car's heading theta is the ENU yaw.
    """
    x = np.array(reference, dtype=float)
    names = list(model.state_names)
    ix, iy = model.position_index
    x[ix], x[iy] = pos[0], pos[1]
    for i, n in enumerate(("vx", "vy", "vz")):
        if n in names:
            x[names.index(n)] = vel[i]
    if "z" in names:
        x[names.index("z")] = pos[2]
    if attitude is not None:
        roll, pitch, yaw, p, q, r = attitude
        pitch, q = -pitch, -q
        psi = math.pi / 2.0 - yaw
        c, s = math.cos(psi), math.sin(psi)
        if "phi" in names and "theta" in names:
            # (theta_w, -phi_w) = Rz(psi) (theta, -phi)
            theta_w = c * pitch + s * roll
            phi_w = c * roll - s * pitch
            x[names.index("phi")], x[names.index("theta")] = phi_w, theta_w
            if "p" in names and "q" in names:
                x[names.index("q")] = c * q + s * p
                x[names.index("p")] = c * p - s * q
        elif "theta" in names:  # car heading
            ref = x[names.index("theta")]
            x[names.index("theta")] = ref + math.remainder(psi - ref, 2 * math.pi)
    lo, hi = np.asarray(model.state_lower, dtype=float), np.asarray(model.state_upper, dtype=float)
    return np.clip(x, lo, hi)  # a measured state slightly beyond a bound would make the window infeasible


# ----------------------------------------------------------------------------- results


@dataclass
class PlannedMission:
    """The outcome of planning the current plans.

    ``status``: ``ok`` (a verified plan), ``refused`` (the mission cannot be translated),
    ``infeasible`` (proven, or found by the static analysis), ``failed`` (no plan within the
    time limit, or an internal error). ``result`` MAV_RESULT for COMMAND_ACK; ``message`` the
    STATUSTEXT; ``scenario`` the true scenario (monitor), ``planning`` the one with the margins
    (planner); ``plan`` the :class:`~mission_server.planner.PlanResult`. ``check``: the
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


class _Abort(Exception):
    """Ends a flight: the message goes to STATUSTEXT."""


class _LinkLost(Exception):
    """Cuts a cycle: the vehicle link was lost (or its silence made the vehicle fail safe);
    the rest of the cycle is planned again once it is back."""


class _Throttle:
    """At most one report per ``period`` wall seconds, counting the events in between."""

    def __init__(self, period: float) -> None:
        self.period, self.last, self.pending = float(period), -math.inf, 0

    def note(self) -> bool:
        """One more event; True when it is to be reported now (with :meth:`take`'s count)."""
        self.pending += 1
        return time.monotonic() - self.last >= self.period

    def take(self) -> int:
        n, self.pending, self.last = self.pending, 0, time.monotonic()
        return n


@dataclass
class _ReplanJob:
    """A receding-horizon replan running in its own thread (``record`` or ``error`` when it
    returned; ``finished`` the vehicle time it did)."""

    planner: Any
    k1: int
    due: float                     # vehicle time of sample k1: the plan must be ready by then
    budget: float                  # wall seconds until then
    saved: tuple[np.ndarray, np.ndarray]
    w0: float                      # monotonic start
    thread: Any = None
    record: Any = None
    error: BaseException | None = None
    finished: float | None = None
    late: bool = False             # counted as late (still running at its due time)
    stuck: bool = False            # reported as stuck


@dataclass
class _Leg:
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


@dataclass
class _RestJob:
    """A rest-of-cycle plan being made in a thread (``result`` (states, inputs) or ``error``)."""

    kind: str          # "dodge" (flying the plan until ks) or "hold" (holding until ks)
    ks: int            # the cycle sample the new plan starts at
    version: int       # traffic picture version it plans around
    names: tuple[str, ...] = ()
    budget: float = 0.0
    elapsed: float = 0.0
    thread: Any = None
    result: tuple[np.ndarray, np.ndarray] | None = None
    error: str = ""


class _TrafficMeter:
    """Clearance of the flown LOCAL_POSITION_NED to the traffic, measured as telemetry comes
    in (each new stretch with the picture of that moment, joined to the last point)."""

    def __init__(self) -> None:
        self.i = 0
        self.last: tuple[float, float, float, float] | None = None

    def update(self, recording: list | None, pic: Any, settings: Any, rec: "FlightRecord") -> None:
        if recording is None or settings is None:
            return
        new = recording[self.i:]
        if not new:
            return
        self.i += len(new)
        rows = ([self.last] if self.last is not None else []) + list(new)
        self.last = new[-1]
        intruders = pic.intruders()
        if not intruders:
            return
        A = np.asarray(rows, dtype=float)
        heights = [pic.half_height(it) if hasattr(pic, "half_height") else settings.height for it in intruders]
        c, who = traffic_clearance(intruders, settings.radius, heights, A[:, [2, 1]], A[:, 0], -A[:, 3])
        if c < rec.traffic_clearance:
            rec.traffic_clearance, rec.traffic_closest = c, who


def _traffic_regions(pic: Any, t0: float | None, altitude: float, scenario: Any, duration: float
                     ) -> dict[str, Region]:
    """The picture's moving obstacles at plan time 0 = ``t0`` that can reach the scenario's
    workspace within ``duration`` s ({} without a picture)."""
    if pic is None or t0 is None:
        return {}
    return pic.obstacles(t0, altitude, horizon=max(float(duration), 0.0), area=scenario.workspace.polygon)


def _rows(a: np.ndarray, n: int, zero: bool = False) -> np.ndarray:
    """The first n rows of ``a``, padded with its last row (or zeros) when it has fewer."""
    a = np.asarray(a, dtype=float)
    if a.shape[0] >= n:
        return a[:n].copy()
    fill = np.zeros((n - a.shape[0], a.shape[1])) if zero or a.shape[0] == 0 else np.repeat(a[-1:], n - a.shape[0], 0)
    return np.vstack([a, fill])


# ----------------------------------------------------------------------------- the manager


class MissionManager:
    """Plans and flies the missions of a :class:`~mission_server.server.MissionServer`.

    ``MissionManager(server, settings).attach().start()``; ``stop()`` ends the worker (a
    flight in progress is aborted: the vehicle is told to hold). ``state`` is one of
    ``idle``, ``planning``, ``ready``, ``refused``, ``flying``, ``complete``, ``aborted``;
    ``planned`` the last :class:`PlannedMission` made before a start, ``flight`` the
    :class:`FlightRecord` of the last (or current) cycle, ``cycles`` the
    :class:`~mission_server.cycles.CycleRecord` of every cycle flown, ``traffic`` the
    :class:`~mission_server.traffic.TrafficPicture` (None before home is known or with
    ``traffic: false``), ``resumed_at`` the monotonic time a restart's progress was acted on.
    ``cycle_time()``: seconds into the cycle flying now. ``on_event(text)`` (optional)
    receives every STATUSTEXT the manager sends.
    """

    def __init__(self, server: Any, settings: ManagerSettings | None = None, *,
                 on_event: Callable[[str], None] | None = None) -> None:
        self.server = server
        self.settings = settings or ManagerSettings()
        self.on_event = on_event
        cfg = server.config
        self.telemetry = VehicleTelemetry((cfg.server_system_id, cfg.server_component_id), self.settings.speedup)
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._prev_hooks: dict[str, Any] = {}
        self._dirty_since: float | None = None
        self._pending_plans: dict[int, tuple[MissionItem, ...]] = {}
        self._planning_key: tuple | None = None
        self._start_request: dict[str, Any] | None = None
        self._last_command_src: tuple[int, int] = (0, 0)
        self._streamer: SetpointStreamer | None = None
        self._reference: PlanReference | None = None
        self._t_start: float | None = None
        self._intervals_asked = 0.0
        self._home_asked = -math.inf
        self.state = "idle"
        self.planned: PlannedMission | None = None
        self.flight: FlightRecord | None = None
        self.events: list[str] = []
        self.cycles: list[CycleRecord] = []
        self.traffic: Any = None  # TrafficPicture, created once home is known
        self._traffic_home: tuple[float, float, float] | None = None
        self._resurveying = False
        self._epoch: float | None = None  # vehicle time of the first cycle's time 0
        self._last_plan_wall = 3.0
        self._resume: dict[str, Any] | None = None
        self._resume_since = 0.0
        self._store_warned = 0.0
        self.resumed_at: float | None = None  # monotonic time the resume decision was taken
        self._ref_lock = threading.Lock()
        self._traffic_settings: Any = None
        self._loop_wall_start = 0.0
        self._loop_cycles: int | None = None
        self._loop_tally: list = [0, 0, math.inf]
        self._gcs_seen = -math.inf  # monotonic time of the last ground station HEARTBEAT
        # failures (module docstring, Failures): the vehicle link, the ground station, hung solvers
        self._link_lock = threading.Lock()
        self._link_lost = False
        self._link_lost_hb = -math.inf   # the last HEARTBEAT before the loss (monotonic)
        self._link_back_wall = -math.inf  # the first HEARTBEAT after it
        self._link_epoch = 0              # losses so far
        self._link_ok = threading.Event()
        self._link_ok.set()
        # (lost, monotonic time, silence so far s) / (back, monotonic time, outage s)
        self.link_events: list[tuple[str, float, float]] = []
        self._gcs_lost = False
        self._gcs_command_wall = -math.inf  # the last COMMAND_* / SET_MODE from a ground station
        self._watch: threading.Thread | None = None
        self._replan_stuck: threading.Thread | None = None  # a replan still running past its deadline
        self._rest_stuck: threading.Thread | None = None    # a rest-of-cycle plan likewise

    # ------------------------------------------------------------------ wiring
    def attach(self) -> "MissionManager":
        """Install the hooks on the server (chaining hooks already there)."""
        s = self.server
        self._prev_hooks = {"on_plan_changed": s.on_plan_changed, "on_vehicle_message": s.on_vehicle_message,
                            "on_gcs_message": s.on_gcs_message}
        s.on_plan_changed = self._on_plan_changed
        s.on_vehicle_message = self._on_vehicle_message
        s.on_gcs_message = self._on_gcs_message
        s.on_mission_start = self._on_mission_start
        s.on_mission_mode = self._on_mission_mode
        return self

    def start(self) -> "MissionManager":
        if self._thread is not None:
            raise RuntimeError("the mission manager is already running")
        self._stop.clear()
        self._load_progress()
        self._thread = threading.Thread(target=self._run, name="mission-manager", daemon=True)
        self._thread.start()
        self._watch = threading.Thread(target=self._watch_links, name="mission-link-watch", daemon=True)
        self._watch.start()
        if any(self.server.plan(t) for t in MissionType):
            self._mark_dirty()
        return self

    def _store(self) -> Any:
        """The server's StateStore, or None (no state directory)."""
        return getattr(self.server, "state_store", None)

    def _load_progress(self) -> None:
        """Progress of a cycle cut by a restart (resumed by the worker once the vehicle is seen)."""
        store = self._store()
        if store is None:
            return
        try:
            raw = store.load_progress()
        except Exception as exc:  # noqa: BLE001 - StateStoreError: named file, reported
            self._status(SEVERITY_ERROR, f"cannot resume: {exc}")
            return
        if raw is None:
            return
        try:
            self._resume = check_progress(raw, str(getattr(store, "progress_path", "progress")))
        except ResurveyError as exc:
            self._status(SEVERITY_ERROR, f"cannot resume: {exc}")
            return
        self._resume_since = time.monotonic()
        log.info("progress found: %s", self._resume)

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._watch is not None:
            self._watch.join(2.0)
            self._watch = None
        self._stop_streaming()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def cycle_time(self) -> float | None:
        """Seconds of the cycle flying now (its plan time, vehicle clock); None between flights."""
        now = self.telemetry.now()
        with self._ref_lock:
            t_start = self._t_start
        return None if now is None or t_start is None or self.state != "flying" else now - t_start

    # ------------------------------------------------------------------ hooks (server thread)
    def _on_plan_changed(self, mission_type: int, items: tuple[MissionItem, ...]) -> None:
        flying = self.state == "flying" and int(mission_type) in (MissionType.MISSION, MissionType.FENCE)
        if flying and not self._resurveying:
            raise PlanRejected(reason="a mission is flying: changing its plans is refused until it ends")
        prev = self._prev_hooks.get("on_plan_changed")
        if prev is not None:
            prev(mission_type, items)  # may veto (PlanRejected propagates)
        with self._lock:
            self._pending_plans[int(mission_type)] = tuple(items)
        self._mark_dirty()
        if flying:
            what = MissionType(int(mission_type)).name.lower()
            if int(mission_type) == MissionType.MISSION and not items:
                self._status(SEVERITY_NOTICE, "mission cleared: the resurvey ends with this cycle")
            else:
                self._status(SEVERITY_NOTICE, f"{what} plan {'cleared' if not items else 'accepted'}: "
                                              "it takes effect at the next cycle")

    def _mark_dirty(self) -> None:
        with self._lock:
            self._dirty_since = time.monotonic()
            if self.state in ("ready", "refused", "complete", "aborted"):
                self.state = "idle"
        self._wake.set()

    def _on_vehicle_message(self, msg: Any) -> None:
        if msg.get_type() == "ADSB_VEHICLE":
            self._on_traffic(msg)
        else:
            self.telemetry.update(msg)
        prev = self._prev_hooks.get("on_vehicle_message")
        if prev is not None:
            prev(msg)

    def _on_gcs_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "SET_MODE" or (kind in ("COMMAND_LONG", "COMMAND_INT")
                                  and int(getattr(msg, "command", 0)) in _MODE_COMMANDS):
            self._gcs_command_wall = time.monotonic()  # a person may have taken the vehicle
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._last_command_src = (msg.get_srcSystem(), msg.get_srcComponent())
        elif kind == "ADSB_VEHICLE":
            self._on_traffic(msg)
        elif kind == "HEARTBEAT" and int(getattr(msg, "type", 0)) == MAV_TYPE_GCS:
            self._gcs_seen = time.monotonic()
        prev = self._prev_hooks.get("on_gcs_message")
        if prev is not None:
            prev(msg)

    def _on_mission_start(self, first: int, last: int) -> int:
        return self._start(300)

    def _on_mission_mode(self, base: int, main: int, sub: int) -> int:
        return self._start(MAV_CMD_DO_SET_MODE)

    def _start(self, command: int) -> int:
        """COMMAND_ACK result of a start request (module docstring); never blocks."""
        with self._lock:
            if self.state == "flying" or self._start_request is not None:
                self._status(SEVERITY_WARNING, "mission start refused: a mission is already starting or flying")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if self._link_lost:
                self._status(SEVERITY_WARNING, "mission start refused: the vehicle link is lost")
                return MAV_RESULT_TEMPORARILY_REJECTED
            home = self._home()
            if home is None:
                self._status(SEVERITY_ERROR, "mission refused: no home position (the vehicle sent no "
                                             "GPS_GLOBAL_ORIGIN / HOME_POSITION; set mission_manager.home)")
                return MAV_RESULT_DENIED
            items = self._current_plans()
            start = self._start_position()
            key = self._key(items, home)
            pm = self.planned
            if pm is not None and pm.key == key and self._near(pm.start, start):
                if pm.ok:
                    self._start_request = {"command": command, "src": None}
                    self._wake.set()
                    return MAV_RESULT_ACCEPTED
                self._status(SEVERITY_ERROR, pm.message)
                return pm.result
            self._start_request = {"command": command, "src": self._last_command_src}
            if self._planning_key != key:
                self._dirty_since = -math.inf  # plan now
            self._wake.set()
            self._status(SEVERITY_INFO, "mission start: planning, the final COMMAND_ACK follows")
            return MAV_RESULT_IN_PROGRESS

    def _on_traffic(self, msg: Any) -> None:
        """ADSB_VEHICLE from either link into the traffic picture, stamped with vehicle time."""
        now = self.telemetry.now()
        pic = self._traffic_picture()
        if pic is None or now is None:
            return
        try:
            pic.update(msg, now)
        except Exception:  # noqa: BLE001 - a malformed report must not stop the relay
            log.exception("traffic update failed")

    def _traffic_picture(self) -> Any:
        """The :class:`~mission_server.traffic.TrafficPicture` in the local frame of the
        current home (made anew when the home changes); None when traffic is off or home
        unknown."""
        if self.settings.traffic is False:
            return None
        home = self._home()
        if home is None:
            return None
        with self._lock:
            if self.traffic is None or self._traffic_home != home:
                try:
                    from mission_server.geodesy import LocalFrame
                    from mission_server.traffic import TrafficPicture, TrafficSettings
                except ImportError:
                    return None
                st = self.settings.traffic if self.settings.traffic is not None else TrafficSettings()
                self.traffic = TrafficPicture(st, LocalFrame(*home))
                self._traffic_settings = st
                self._traffic_home = home
            return self.traffic

    # ------------------------------------------------------------------ links (Failures)
    @property
    def vehicle_link_lost(self) -> bool:
        """No HEARTBEAT from the vehicle for ``vehicle_link_timeout`` s (and none since)."""
        return self._link_lost

    def _send_vehicle(self, msg: Any) -> None:
        """To the vehicle, unless its link is lost (no setpoints or commands into the void)."""
        if not self._link_lost:
            self.server.send_to_vehicle(msg)

    def _watch_links(self) -> None:
        """10 Hz: the vehicle's HEARTBEAT age and the ground station's (module docstring)."""
        while not self._stop.wait(0.1):
            try:
                self._check_link()
                self._check_gcs()
            except Exception:  # noqa: BLE001 - the watch must go on
                log.exception("link watch failed")

    def _check_link(self) -> None:
        """Declare the vehicle link lost after ``vehicle_link_timeout`` s without a HEARTBEAT,
        back at the first HEARTBEAT after that (STATUSTEXT both times)."""
        hb = self.telemetry.heartbeat_wall
        if not math.isfinite(hb):
            return  # never seen: nothing to lose
        now = time.monotonic()
        flying = self.state == "flying"
        text: tuple[int, str] | None = None
        with self._link_lock:
            if not self._link_lost and now - hb > self.settings.vehicle_link_timeout:
                self._link_lost, self._link_lost_hb = True, hb
                self._link_epoch += 1
                self._link_ok.clear()
                self.link_events.append(("lost", now, now - hb))
                text = (SEVERITY_CRITICAL if flying else SEVERITY_WARNING,
                        f"vehicle link lost: no HEARTBEAT for {now - hb:.1f} s; setpoints and commands stopped"
                        + ("; the vehicle's failsafe has it" if flying else ""))
            elif self._link_lost and hb > self._link_lost_hb:
                outage = hb - self._link_lost_hb
                self._link_lost, self._link_back_wall = False, hb
                self._link_ok.set()
                self.link_events.append(("back", now, outage))
                text = (SEVERITY_NOTICE, f"vehicle link back after {outage:.1f} s")
        if text is None:
            return
        if flying and self._link_lost:
            self.server.set_progress(state=MISSION_STATE_PAUSED, mode=2)
        self._status(*text)

    def _await_link(self, since: float | None = None) -> bool:
        """Wait (wall) until the vehicle link is back, at most ``vehicle_link_wait`` s after
        ``since`` (default: now); True when it is. Raises _Abort when the server stops."""
        deadline = (time.monotonic() if since is None else since) + self.settings.vehicle_link_wait
        while self._link_lost:
            if self._stop.is_set():
                raise _Abort("the mission server stops")
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._link_ok.wait(min(left, 0.2))
        return True

    def _failsafe_after_outage(self) -> bool:
        """The vehicle left OFFBOARD for a hold right after a silence of its link that was too
        short to be declared a loss, and no ground station asked for a mode change: its
        offboard failsafe, not a person (then the manager takes it back as after a loss)."""
        tel = self.telemetry
        main, sub = tel.mode()
        holding = main == PX4_MAIN_AUTO and sub in (0, 1, PX4_SUB_AUTO_LOITER)
        end, length = tel.last_gap
        now = time.monotonic()
        return holding and tel.armed and length >= 0.3 and now - end < 10.0 and now - self._gcs_command_wall > 10.0

    def _check_gcs(self) -> None:
        """Ground station silent for ``gcs_link_timeout`` s: noted, the mission goes on; back:
        it gets MISSION_CURRENT at once and a STATUSTEXT of where things stand."""
        seen = self._gcs_seen
        if not math.isfinite(seen):
            return
        age = time.monotonic() - seen
        if not self._gcs_lost and age > self.settings.gcs_link_timeout:
            self._gcs_lost = True
            self._status(SEVERITY_WARNING, f"ground station lost: no HEARTBEAT for {age:.1f} s; "
                                           f"{'the mission goes on' if self.state == 'flying' else 'carrying on'}")
        elif self._gcs_lost and age < self.settings.gcs_link_timeout:
            self._gcs_lost = False
            protocol = getattr(self.server, "protocol", None)
            if protocol is not None:
                self.server.send_to_gcs(protocol.mission_current_message())
            self._status(SEVERITY_INFO, f"ground station back: {self._situation()}")

    def _situation(self) -> str:
        """One line on what the manager does now (for a ground station that comes back)."""
        rec, state = self.flight, self.state
        if state == "flying" and rec is not None:
            cycles = self._loop_cycles
            what = f"cycle {cycles_text(rec.cycle, cycles)}" if cycles is not None else "mission"
            done = ", ".join(sorted(rec.tasks_done)) or "none"
            t = self.cycle_time()
            link = "; vehicle link LOST" if self._link_lost else ""
            return f"{what} flying" + (f", {t:.0f} s in" if t is not None else "") + f", tasks done {done}{link}"
        return {"idle": "no mission flying", "planning": "planning the mission", "ready": "mission planned, ready",
                "refused": "the mission has no plan", "complete": "the mission is complete",
                "aborted": "the last mission was aborted"}.get(state, state)

    # ------------------------------------------------------------------ helpers
    def _status(self, severity: int, text: str) -> None:
        log.info("STATUSTEXT: %s", text)
        self.events.append(text)
        if len(self.events) > 2 * EVENTS_KEPT:  # an endless resurvey must not grow without bound
            del self.events[:-EVENTS_KEPT]
        for m in statustext_messages(severity, text):
            self.server.send_to_gcs(m)
        if self.on_event is not None:
            try:
                self.on_event(text)
            except Exception:  # noqa: BLE001 - a printing error must not stop the manager
                log.exception("on_event failed")

    def _home(self) -> tuple[float, float, float] | None:
        t = self.telemetry
        return t.origin or t.home or self.settings.home

    def _current_plans(self) -> tuple[tuple[MissionItem, ...], ...]:
        # the server's plans are read without the manager's lock: the server calls the hooks
        # (which take it) while holding its own lock, so the other order would deadlock
        served = {int(mt): self.server.plan(mt) for mt in MissionType}
        with self._lock:
            return tuple(self._pending_plans.get(int(mt), served[int(mt)]) for mt in MissionType)

    def _start_position(self) -> np.ndarray:
        p = self.telemetry.position()
        return np.zeros(2) if p is None else p[0][:2].copy()

    def _near(self, a: np.ndarray, b: np.ndarray) -> bool:
        return float(np.linalg.norm(np.asarray(a) - np.asarray(b))) <= self.settings.start_tolerance

    @staticmethod
    def _key(items: tuple[tuple[MissionItem, ...], ...], home: tuple[float, float, float]) -> tuple:
        return tuple(plan_crc32(i) for i in items) + tuple(round(float(h), 7) for h in home)

    def _target(self) -> tuple[int, int]:
        return int(self.server.vehicle_system_id), 1

    def _command(self, command: int, *params: float, tries: int = 3, what: str = "") -> int:
        """COMMAND_LONG to the vehicle; returns the MAV_RESULT (raises _Abort on no answer)."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        ts, tc = self._target()
        for attempt in range(tries):
            if self._link_lost:  # nothing into the void
                raise _Abort(f"{what or f'command {command}'}: the vehicle link is lost")
            self.telemetry.clear_ack(command)
            self._send_vehicle(mavlink.MAVLink_command_long_message(ts, tc, command, attempt, *p))
            result = self.telemetry.wait_ack(command, self.settings.command_timeout)
            if result is not None:
                return result
            if self._stop.is_set():
                break
        raise _Abort(f"{what or f'command {command}'}: no COMMAND_ACK from the vehicle")

    def _ask_streams(self) -> None:
        """LOCAL_POSITION_NED and ATTITUDE at ``telemetry_rate`` (fire and forget, every 10 s)."""
        now = time.monotonic()
        if self.settings.telemetry_rate is None or now - self._intervals_asked < 10.0:
            return
        self._intervals_asked = now
        ts, tc = self._target()
        for mid in (MSG_ID_LOCAL_POSITION_NED, MSG_ID_ATTITUDE):
            self._send_vehicle(mavlink.MAVLink_command_long_message(
                ts, tc, MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), 1e6 / self.settings.telemetry_rate,
                0, 0, 0, 0, 0))

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            try:
                self._step()
            except Exception as exc:  # noqa: BLE001 - the worker must survive
                log.exception("mission manager step failed")
                self._status(SEVERITY_ERROR, f"manager error: {type(exc).__name__}: {exc}")
                with self._lock:
                    self._start_request = None
                    if self.state == "flying":
                        self.state = "aborted"

    def _ask_home(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE for HOME_POSITION and GPS_GLOBAL_ORIGIN, every 2 s until the
        vehicle has told both (a vehicle streams them rarely, a ground station asks)."""
        tel = self.telemetry
        now = time.monotonic()
        if (tel.home is not None and tel.origin is not None) or now - self._home_asked < 2.0 \
                or tel.custom_main < 0:
            return
        self._home_asked = now
        ts, tc = self._target()
        for mid in (MSG_ID_HOME_POSITION, MSG_ID_GPS_GLOBAL_ORIGIN):
            self._send_vehicle(mavlink.MAVLink_command_long_message(
                ts, tc, MAV_CMD_REQUEST_MESSAGE, 0, float(mid), 0, 0, 0, 0, 0, 0))

    def _step(self) -> None:
        self._ask_home()
        if self.telemetry.has_position():
            self._ask_streams()
        pic, now = self._traffic_picture(), self.telemetry.now()
        if pic is not None and now is not None:
            pic.prune(now)  # (the flight loop prunes in flight)
        with self._lock:
            request = self._start_request
            dirty = self._dirty_since
            home = self._home()
        if self._resume is not None:
            self._try_resume()
            return
        if home is None:
            return
        items = self._current_plans()
        key = self._key(items, home)
        pm = self.planned
        fresh = pm is not None and pm.key == key and self._near(pm.start, self._start_position())
        pic = self._traffic_picture()
        if fresh and pic is not None and (pm.traffic_names or pic.intruders()) \
                and pic.version() != pm.traffic_version:
            fresh = False  # planned around another traffic picture
        if request is not None:
            if not fresh:
                pm = self._plan(items, home, key)
            self._answer(request, pm)
            if pm.ok:
                self._fly(pm, cycles=self.settings.cycles)
            return
        if dirty is not None and time.monotonic() - dirty >= self.settings.preplan_delay and not fresh:
            if not items[0]:  # cleared: nothing to plan (a start is refused by the server)
                with self._lock:
                    self._dirty_since = None
                    self.planned = None
                return
            self._plan(items, home, key)

    def _answer(self, request: dict[str, Any], pm: PlannedMission) -> None:
        with self._lock:
            self._start_request = None
        src = request.get("src")
        if src is not None:  # the start got IN_PROGRESS: the final COMMAND_ACK now
            if not pm.ok:
                self._status(SEVERITY_ERROR, pm.message)
            self.server.send_to_gcs(mavlink.MAVLink_command_ack_message(
                request["command"], pm.result, 100, 0, src[0], src[1]))

    # ------------------------------------------------------------------ planning
    def _plan(self, items: tuple[tuple[MissionItem, ...], ...], home: tuple[float, float, float],
              key: tuple, *, t0: float | None = None, done: Sequence[str] = (), in_flight: bool = False,
              cycle: int | None = None, abandoned: threading.Event | None = None) -> PlannedMission:
        """Plan the current plans from the vehicle's position (STATUSTEXT, plan record).
        ``t0``: the vehicle time the plan starts at (moving obstacles and traffic are placed
        for it); ``done``: tasks already done (a resumed cycle); ``in_flight``: a plan made
        while a mission flies (the next cycle, a resume): the manager's state and
        ``planned`` are left alone. ``abandoned``: set by a caller that gave this planning up
        as hung (:meth:`_plan_bounded`): when it returns after all, it says nothing."""
        if not in_flight:
            with self._lock:
                self._planning_key = key
                self._dirty_since = None
                self.state = "planning"
        w0 = time.monotonic()
        start = self._start_position()
        try:
            pm = self._plan_mission(items, home, key, start, t0=t0, done=tuple(done))
        except Exception as exc:  # noqa: BLE001 - reported, never raised into the worker
            log.exception("planning failed")
            pm = PlannedMission(key, "failed", MAV_RESULT_FAILED,
                                f"no plan: internal error: {type(exc).__name__}: {exc}", start, items=items)
        pm.wall_time = time.monotonic() - w0
        pm.t0 = t0
        if pm.ok:
            self._last_plan_wall = pm.wall_time
        stale = False
        if not in_flight:
            with self._lock:
                self._planning_key = None
                self.planned = pm
                stale = self._dirty_since is not None
                self.state = "ready" if pm.ok else "refused"
        if abandoned is not None and abandoned.is_set():
            log.warning("a planning given up as hung returned after %.1f s: %s", pm.wall_time, pm.message)
            self._write_plan_record(pm, cycle)
            return pm
        if pm.ok:
            r = pm.plan
            what = f"cycle {cycle} plan" if cycle is not None else "plan found"
            self._status(SEVERITY_INFO, f"{what}: cost {r.objective:.3g}, {pm.planning.horizon} steps of "
                                        f"{pm.planning.dt:g} s ({pm.wall_time:.1f} s to plan)"
                                        + ("" if in_flight else "; ready"))
        else:
            self._status(SEVERITY_ERROR if pm.status != "failed" else SEVERITY_WARNING, pm.message)
        self._write_plan_record(pm, cycle)
        if stale:
            self._wake.set()
        return pm

    def _plan_bounded(self, items: tuple[tuple[MissionItem, ...], ...], home: tuple[float, float, float],
                      key: tuple, *, t0: float | None, done: Sequence[str] = (), cycle: int | None = None
                      ) -> PlannedMission:
        """:meth:`_plan` in flight, in a thread (``replan_nice``), given up as hung when it has
        not returned ``time_limit + solver_grace`` wall seconds later (a ``failed`` result; the
        thread is left to end on its own and says nothing then)."""
        s = self.settings
        box: dict[str, PlannedMission] = {}
        abandoned = threading.Event()
        limit = s.time_limit + s.solver_grace
        w0 = time.monotonic()
        finished = _run_niced(lambda: box.update(pm=self._plan(items, home, key, t0=t0, done=done, in_flight=True,
                                                                cycle=cycle, abandoned=abandoned)),
                              s.replan_nice, timeout=limit)
        if not finished:
            abandoned.set()
        if "pm" in box:
            return box["pm"]
        message = (f"no plan: the planner did not return within {limit:g} s (time limit {s.time_limit:g} s "
                   f"+ {s.solver_grace:g} s); given up as hung")
        log.error(message)
        return PlannedMission(key, "failed", MAV_RESULT_FAILED, message, self._start_position(), items=items,
                              wall_time=time.monotonic() - w0, t0=t0)

    def _write_plan_record(self, pm: PlannedMission, cycle: int | None) -> None:
        store = self._store()
        if store is None:
            return
        rec: dict[str, Any] = {
            "cycle": cycle, "status": pm.status, "message": pm.message, "plan_key": list(pm.key[:3]),
            "home": list(pm.key[3:]), "start": [float(v) for v in pm.start], "wall_time_s": pm.wall_time,
            "tasks_done_before": list(pm.done), "traffic": list(pm.traffic_names),
        }
        if pm.ok:
            r = pm.plan
            rec.update({"cost": r.objective, "steps": int(pm.planning.horizon), "dt": float(pm.planning.dt),
                        "spec": pm.planning.spec_text, "backend": r.backend, "verified": bool(r.verified),
                        "altitude": pm.altitude, "positions": np.asarray(r.positions, dtype=float)})
        self._store_call("write_record", "plan", rec)

    def _store_call(self, method: str, *args: Any) -> Any:
        """A StateStore call that must not stop a flight: a failure is a STATUSTEXT warning
        (at most one per 10 s) and the log."""
        store = self._store()
        if store is None:
            return None
        try:
            return getattr(store, method)(*args)
        except Exception as exc:  # noqa: BLE001 - StateStoreError names the file
            log.exception("state store %s failed", method)
            if time.monotonic() - self._store_warned > 10.0:
                self._store_warned = time.monotonic()
                self._status(SEVERITY_WARNING, f"state store: {exc}")
            return None

    def _plan_mission(self, items, home, key, start, *, t0: float | None = None,
                      done: tuple[str, ...] = ()) -> PlannedMission:
        plan_t0 = t0  # (t0 is reused below for the wall clock)
        from encoders.encoder import encode
        from encoders.problem import EncoderOptions, EncodingError
        from mission_server.mission_spec import MissionSpecError, mission_to_scenario
        from mission_server.planner import PlanSettings, solve_encoding

        s = self.settings
        mission, fence, rally = items
        if not mission:
            return PlannedMission(key, "refused", MAV_RESULT_DENIED, "mission refused: no mission uploaded", start,
                                  items=items)
        spec_settings = s.spec
        altitude = self._altitude(mission, spec_settings)
        if altitude is not None:
            spec_settings = dataclasses.replace(spec_settings, altitude=altitude)
        block, cost = self._vehicle_block(spec_settings)
        try:
            truth = mission_to_scenario(
                mission, fence, rally, home, dataclasses.replace(spec_settings, vehicle_config=block, cost=cost),
                s.moving_obstacles, initial_state={"x": float(start[0]), "y": float(start[1])})
            derated = dataclasses.replace(spec_settings, vehicle_config=_derate(block, s.derate), cost=cost)
            planning = mission_to_scenario(mission, fence, rally, home, derated, s.moving_obstacles,
                                           initial_state={"x": float(start[0]), "y": float(start[1])})
        except MissionSpecError as e:
            return PlannedMission(key, "refused", MAV_RESULT_DENIED, f"mission refused: {e}", start, items=items)
        z_names = list(truth.vehicle.state_names)
        alt = float(truth.initial_state[z_names.index("z")]) if "z" in z_names else 0.0
        done = tuple(n for n in done if n in truth.task_items)
        if done:  # a resumed cycle: only the rest
            spec = rest_spec(truth.spec, done, truth.task_dwell)
            truth = dataclasses.replace(truth, spec=spec, spec_text=str(spec))
            planning = dataclasses.replace(planning, spec=spec, spec_text=str(spec))
        if t0 is not None and self._epoch is not None:  # moving obstacles where they are at t0
            truth, planning = shift_moving(truth, t0 - self._epoch), shift_moving(planning, t0 - self._epoch)
        try:
            planning, check = _with_margin(planning, s.margin)
        except ValueError as e:
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED, f"mission infeasible: {e}", start, truth,
                                  items=items)
        base_planning, base_check = planning, check
        pic = self._traffic_picture()
        traffic_version, traffic = 0, {}
        if pic is not None:
            now = self.telemetry.now()
            if now is not None:
                pic.prune(now)  # aircraft gone silent are dropped before the picture is read
            traffic_version = pic.version()
            t_traffic = t0 if t0 is not None else now
            if t_traffic is not None:
                traffic = _traffic_regions(pic, t_traffic, alt, planning, planning.horizon * planning.dt + 30.0)
            planning, check = with_avoided(planning, traffic), with_avoided(check, traffic)
        if not planning.workspace.contains(np.atleast_2d(start), 0.0)[0]:
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED,
                                  f"mission infeasible: the vehicle at ({start[0]:.2f}, {start[1]:.2f}) m is less "
                                  f"than the flight margin {s.margin:g} m inside the inclusion fence", start,
                                  truth, planning, items=items)
        options = EncoderOptions(inset=s.margin, clearance=max(s.margin, 1e-3))
        t0 = time.monotonic()
        try:
            enc = encode(_problem(planning), options)
        except EncodingError as e:
            return PlannedMission(key, "refused", MAV_RESULT_DENIED, f"mission refused: {e}", start, truth, planning,
                                  items=items)
        fixed_horizon = s.spec.horizon is not None
        reasons = list(enc.infeasible_reasons)
        if reasons and fixed_horizon:  # a horizon the user set: proven for it
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED,
                                  "mission infeasible: " + "; ".join(reasons), start, truth, planning, items=items)
        result = None
        rest = _rest_at_end(planning, truth.end_region, alt)
        if s.first_plan == "staged":  # it chooses the horizon (at most the user's)
            staged = staged_plan(planning, options, s.backend, stage_time=s.stage_time,
                                 deadline=t0 + max(s.time_limit - s.improve_time, 0.5 * s.time_limit), rest=rest,
                                 max_horizon=planning.horizon if fixed_horizon else None)
            log.info("staged first plan: %s in %.1f s", "found" if staged is not None else "none",
                     time.monotonic() - t0)
            if staged is not None:
                ix, iy = planning.vehicle.position_index
                result, planning, check = self._improve(planning, check, options, staged, t0 + s.time_limit,
                                                        keep_end=rest(staged[0][-1, [ix, iy]]) is not None)
        if result is None and reasons:  # only an estimated horizon, but nothing better found
            return PlannedMission(key, "infeasible", MAV_RESULT_DENIED,
                                  f"mission infeasible within the estimated {planning.horizon} steps: "
                                  + "; ".join(reasons), start, truth, planning, items=items)
        if result is None:
            left = max(s.time_limit - (time.monotonic() - t0), 1.0)
            settings = PlanSettings(backend=s.backend, time_limit=left, gap=s.gap, threads=s.threads,
                                    clearance=max(s.margin, 1e-3))
            term = rest(np.asarray(start, dtype=float))
            if term is not None:
                enc = encode(_problem(planning, tail_positions=np.zeros((0, 2)), terminal_state=term), options)
            result = solve_encoding(check, settings, enc)
        if not result.has_plan:
            if result.status == "infeasible":
                why = "; ".join(result.infeasible_reasons) or (
                    f"no trajectory of {planning.horizon} steps satisfies {planning.spec_text} with "
                    f"{s.margin:g} m margins (proven by {s.backend})")
                return PlannedMission(key, "infeasible", MAV_RESULT_DENIED, f"mission infeasible: {why}", start,
                                      truth, planning, result, items=items)
            return PlannedMission(key, "failed", MAV_RESULT_FAILED,
                                  f"no plan: none found within the time limit of {s.time_limit:g} s "
                                  f"({result.status}); try a longer horizon or time limit", start, truth, planning,
                                  result, items=items)
        if not result.verified:
            problems = "; ".join(result.verification.problems) if result.verification else "?"
            return PlannedMission(key, "failed", MAV_RESULT_FAILED,
                                  f"no plan: internal error, the plan failed its verification: {problems}", start,
                                  truth, planning, result, items=items)
        n = planning.horizon
        return PlannedMission(key, "ok", MAV_RESULT_ACCEPTED, "plan found", start, truth, planning, result, alt,
                              items=items, check=check, base_planning=base_planning.with_horizon(n),
                              base_check=base_check.with_horizon(n), t0=plan_t0, traffic_version=traffic_version,
                              traffic_names=tuple(sorted(traffic)), done=done)

    def _improve(self, planning: Any, check: Any, options: Any, staged: tuple[np.ndarray, np.ndarray],
                 deadline: float, keep_end: bool = False) -> tuple[Any, Any, Any]:
        """(PlanResult, planning, check) at the staged plan's horizon: the staged plan itself
        (verified by :func:`~mission_server.verification.check_plan`), or the full MILP's
        better plan found with it as hint before ``deadline`` (ending in the staged plan's
        final state, at rest, when ``keep_end``)."""
        from encoders.encoder import encode
        from mission_server.planner import PlanResult, PlanSettings, solve_encoding
        from mission_server.verification import always_avoided_windows, check_plan

        s = self.settings
        X, U = staged
        n = U.shape[0]
        planning, check = planning.with_horizon(n), check.with_horizon(n)
        t0 = time.monotonic()
        model = planning.vehicle
        extra = {}
        if keep_end:  # keep the staged plan's stop at the end
            extra = {"tail_positions": np.zeros((0, 2)), "terminal_state": X[-1].copy()}
        enc = encode(_problem(planning, **extra), options)
        ix, iy = model.position_index
        windows = always_avoided_windows(check.spec, check.dt, n)
        report = check_plan(check, X, U, avoided=windows)
        w = np.broadcast_to(np.asarray(planning.cost_weights, dtype=float), (model.n_inputs,))
        cost = float(np.sum(np.abs(U) @ w))
        best = PlanResult(
            scenario=planning.name, status="feasible", verified=report.ok, objective=cost, bound=None, gap=None,
            backend=f"staged/{s.backend}", encoding=options.encoding, solve_time=0.0, build_time=enc.build_time,
            time_to_first=0.0, time_limit=s.time_limit, dt=planning.dt, horizon=n, model=enc.model.summary(),
            state_names=tuple(model.state_names), input_names=tuple(model.input_names),
            times=np.arange(n + 1) * planning.dt, positions=X[:, [ix, iy]].copy(), states=X.copy(), inputs=U.copy(),
            verification=report, obstacles=list(windows))
        left = min(deadline - time.monotonic(), s.improve_time)
        if left >= 1.0:
            settings = PlanSettings(backend=s.replan_backend, time_limit=left, gap=s.gap, threads=s.threads,
                                    clearance=max(s.margin, 1e-3))
            try:
                r = solve_encoding(check, settings, enc, hint=enc.hint_from(X, U))
            except Exception:  # noqa: BLE001 - the staged plan stands
                log.exception("improving the staged plan failed")
                r = None
            if r is not None and r.has_plan and r.verified and (not best.verified or r.objective < cost - 1e-9):
                r.backend = f"staged/{s.backend} + {s.replan_backend}"
                best = r
        best.solve_time = time.monotonic() - t0 if best.solve_time == 0.0 else best.solve_time
        return best, planning, check

    def _altitude(self, mission: Sequence[MissionItem], spec_settings: Any) -> float | None:
        """Take-off altitude (m above home) for the quadrotor (see ManagerSettings)."""
        if spec_settings.vehicle != "quadrotor":
            return None
        if self.settings.takeoff_altitude is not None:
            alt = self.settings.takeoff_altitude
        elif spec_settings.altitude is not None:
            alt = spec_settings.altitude
        else:
            cands = [it.z for it in mission if it.command == CMD_NAV_TAKEOFF and it.frame in _RELATIVE_FRAMES]
            cands += [it.z for it in mission if it.command in (16, 19) and it.frame in _RELATIVE_FRAMES]
            alt = next((float(z) for z in cands if _finite(z) and z > 0), None)
            if alt is None:
                return None
        return float(alt)

    def _vehicle_block(self, spec_settings: Any) -> tuple[dict, Any]:
        from mission_server.mission_spec import default_vehicle_block

        if spec_settings.vehicle_config is not None:
            return copy.deepcopy(dict(spec_settings.vehicle_config)), spec_settings.cost
        block, cost, _ = default_vehicle_block(spec_settings.vehicle)
        return copy.deepcopy(block), spec_settings.cost if spec_settings.cost is not None else cost

    # ------------------------------------------------------------------ flight
    def _fly(self, pm: PlannedMission, *, cycles: int | None, first_cycle: int = 1,
             resumed: Mapping[str, tuple[int, float]] | None = None) -> None:
        """Fly ``pm`` as cycle ``first_cycle`` and, with ``cycles`` (-1: until stopped or
        cleared, N: up to cycle N), the cycles after it; then the end action. ``resumed``:
        tasks of the first cycle done before a restart of the server."""
        s = self.settings
        n = first_cycle
        self._loop_wall_start = time.time() - 1e-3
        self._loop_tally = [0, 0, math.inf]  # cycles recorded, satisfied, min clearance
        rec = self._new_record(pm, n, resumed)
        with self._lock:
            self.state = "flying"
            self.flight = rec
            self._resurveying = cycles is not None
            self._loop_cycles = cycles
        mission = pm.items[0]
        takeoff_seq = None if resumed is not None else next(
            (it.seq for it in mission if it.command == CMD_NAV_TAKEOFF), None)
        aborted = False
        try:
            self._announce_cycle(pm, n, cycles, takeoff_seq)
            self._prepare(pm, takeoff_seq)
            while True:
                self._save_progress("cycle", pm, rec, cycles)
                try:
                    _run_niced(lambda: self._fly_cycle(pm, rec), s.replan_nice)
                except _LinkLost as lost:  # plan the rest of the cycle once the link is back
                    pm, rec = self._resume_after_outage(pm, rec, cycles, str(lost))
                    with self._lock:
                        self.flight = rec
                    continue
                self._complete_cycle(pm, rec, cycles)
                if self._stop.is_set():  # hold, keep the progress: a restart goes on from here
                    raise _Abort("the mission server stops")
                if cycles is None or (cycles > 0 and n >= cycles):
                    break
                nxt = self._next_cycle(n + 1, cycles, self._link_epoch)
                if nxt is None:
                    break
                pm, n = nxt, n + 1
                rec = self._new_record(pm, n, None)
                with self._lock:
                    self.flight = rec
                self._announce_cycle(pm, n, cycles, None)
                if self._streamer is None:  # the vehicle held by itself after a link outage
                    self._prepare(pm, None)
            self._end_mission(pm, cycles)
            self._store_call("clear_progress")
        except _Abort as exc:
            aborted = True
            if not rec.recorded:  # (not a cycle already complete: the abort came between cycles)
                rec.outcome, rec.message = "aborted", str(exc)
                self._record_cycle(pm, rec, cycles)
            self._abort(str(exc))
            if not self._stop.is_set():  # stopping the server keeps the progress: a restart resumes
                self._store_call("clear_progress")
        except Exception as exc:  # noqa: BLE001
            log.exception("flight failed")
            aborted = True
            if not rec.recorded:
                rec.outcome, rec.message = "aborted", f"{type(exc).__name__}: {exc}"
                self._record_cycle(pm, rec, cycles)
            self._abort(f"manager error: {type(exc).__name__}: {exc}")
            self._store_call("clear_progress")
        finally:
            rec.wall_end = time.monotonic()
            with self._lock:
                self._resurveying = False
                self.state = "complete" if rec.outcome == "complete" and not aborted else "aborted"

    def _resume_after_outage(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None, reason: str
                             ) -> tuple[PlannedMission, FlightRecord]:
        """The vehicle link was lost in cycle ``rec.cycle`` (or a silence of it made the vehicle
        fail safe): stop the setpoints, wait for the link (``vehicle_link_wait``), check that
        the vehicle holds in the air and nobody took it, plan the rest of the cycle (the tasks
        not done yet, the end) from where it is (``cycle_plan_tries`` tries), re-enter OFFBOARD.
        Returns the plan and the record of the rest of the cycle; raises _Abort when it
        cannot go on (the vehicle stays in its own hold)."""
        s, tel = self.settings, self.telemetry
        n = rec.cycle
        t_cut = time.monotonic()
        self._stop_streaming()  # nothing more into the void: PX4's offboard failsafe holds it
        log.warning("cycle %d cut: %s", n, reason)
        tries = 0
        while True:
            if self._link_lost and not self._await_link(t_cut):
                raise _Abort(f"vehicle link lost for {s.vehicle_link_wait:g} s; the vehicle's own failsafe has it")
            self._vehicle_holding_after_outage(f"cycle {n}")
            done = dict(rec.tasks_done)
            names = ", ".join(sorted(done)) if done else "none"
            what = "the mission" if cycles is None else f"cycle {cycles_text(n, cycles)}"
            self._status(SEVERITY_NOTICE, f"resuming {what} after the link outage: tasks done {names}; "
                                          "planning the rest from here")
            epoch = self._link_epoch
            now = tel.now() or 0.0
            t0 = now + max(1.0, 1.5 * self._last_plan_wall + 0.5) * tel.speedup
            home = self._home() or tuple(pm.key[3:])
            nxt = self._plan_bounded(pm.items, home, pm.key, t0=t0, done=tuple(done), cycle=n)
            if self._link_lost or self._link_epoch != epoch:
                continue  # lost again while planning
            if nxt.ok:
                try:
                    rest = self._new_record(nxt, n, None)
                    rest.tasks_done.update(done)
                    rest.utc_start, rest.resumed, rest.resumed_tasks = rec.utc_start, rec.resumed, rec.resumed_tasks
                    rest.outage_tasks = tuple(sorted(done))
                    rest.link_losses = rec.link_losses + 1
                    rest.outage = rec.outage + (time.monotonic() - t_cut)
                    rest.stream_max_gap = rec.stream_max_gap
                    with self._lock:
                        self.flight = rest
                    self._prepare(nxt, None)
                except _Abort:
                    if self._link_lost:
                        continue  # lost again while taking it back
                    raise
                self._announce_rest(nxt, n, cycles, done)
                return nxt, rest
            tries += 1
            if tries >= s.cycle_plan_tries or nxt.status == "refused":
                raise _Abort(f"no plan for the rest of cycle {n} after the link outage ({nxt.message}); "
                             "the vehicle holds")
            self._status(SEVERITY_WARNING, f"cycle {n}: no plan for the rest yet; the vehicle holds, trying again "
                                           f"in {s.cycle_retry_wait:g} s ({tries + 1}/{s.cycle_plan_tries})")
            self._stop.wait(s.cycle_retry_wait)

    def _announce_rest(self, pm: PlannedMission, n: int, cycles: int | None, done: Mapping[str, Any]) -> None:
        """MISSION_CURRENT ACTIVE again, on the task not yet done that comes first (the last
        item, the return, when all are done)."""
        todo = {k: v for k, v in pm.scenario.task_items.items() if k not in done}
        seq = min(todo.values()) if todo else max(len(pm.items[0]) - 1, 0)
        self.server.set_progress(seq=seq, state=MISSION_STATE_ACTIVE, mode=1)
        sc = pm.planning
        what = "the mission" if cycles is None else f"cycle {cycles_text(n, cycles)}"
        left = f"{len(todo)} task{'' if len(todo) == 1 else 's'} left"
        self._status(SEVERITY_INFO, f"{what} goes on: {left}, {sc.horizon * sc.dt:g} s plan")

    def _new_record(self, pm: PlannedMission, n: int, resumed: Mapping[str, tuple[int, float]] | None
                    ) -> FlightRecord:
        rec = FlightRecord(dt=pm.planning.dt, wall_start=time.monotonic(),
                           plan_positions=np.asarray(pm.plan.positions), cycle=n, utc_start=time.time(),
                           plan_key=tuple(pm.key[:3]))
        if resumed is not None:
            rec.tasks_done.update({k: (int(v[0]), float(v[1])) for k, v in resumed.items()})
            rec.resumed_tasks = tuple(resumed)
            rec.resumed = True
        return rec

    def _announce_cycle(self, pm: PlannedMission, n: int, cycles: int | None, takeoff_seq: int | None) -> None:
        """MISSION_CURRENT back to the first item (ACTIVE) and the start STATUSTEXT."""
        tasks = dict(pm.scenario.task_items)
        todo = {k: v for k, v in tasks.items() if k not in pm.done}
        first = takeoff_seq if takeoff_seq is not None else (min(todo.values()) if todo else 0)
        self.server.set_progress(seq=first, state=MISSION_STATE_ACTIVE, mode=1)
        sc = pm.planning
        if cycles is None:
            self._status(SEVERITY_INFO, f"mission start: {len(todo)} tasks, {sc.horizon * sc.dt:g} s plan")
        else:
            self._status(SEVERITY_INFO, f"cycle {cycles_text(n, cycles)} start: {len(todo)} tasks, "
                                        f"{sc.horizon * sc.dt:g} s plan")

    def _save_progress(self, phase: str, pm: PlannedMission, rec: FlightRecord, cycles: int | None) -> None:
        if self._store() is None:
            return
        self._store_call("save_progress", make_progress(
            phase=phase, cycle=rec.cycle, cycles=cycles, plan_key=pm.key[:3], home=pm.key[3:],
            tasks_done=rec.tasks_done, cycle_wall_start=rec.utc_start, vehicle_epoch=self._epoch,
            altitude=pm.altitude))

    def _next_cycle(self, n: int, cycles: int | None, epoch: int) -> PlannedMission | None:
        """Plan cycle ``n`` from where the vehicle hovers, with the current plans and obstacle
        picture; None (with the reason in a STATUSTEXT) ends the loop. ``epoch``: the link
        losses counted when the last cycle ended (a loss since explains a vehicle that left
        OFFBOARD for a hold: its failsafe). While a plan fails (a solver timeout, error or
        hang; no way around traffic) the vehicle holds where it is (the last setpoint) and the
        planning is tried again, ``cycle_plan_tries`` times in all; a plan that is never
        verified is never flown."""
        s, tel = self.settings, self.telemetry
        tries = 0
        while not self._stop.is_set():
            if self._link_lost:
                self._stop_streaming()  # nothing into the void; PX4's failsafe holds the vehicle
                if not self._await_link():
                    raise _Abort(f"vehicle link lost between cycles for {s.vehicle_link_wait:g} s; "
                                 "the vehicle's failsafe has it")
            if self._streamer is not None and not tel.in_offboard():
                if self._link_epoch == epoch and not self._failsafe_after_outage():
                    raise _Abort("the vehicle left OFFBOARD between cycles")
                self._stop_streaming()  # its failsafe after a link outage: taken back with the next plan
            if self._streamer is None:
                self._vehicle_holding_after_outage(f"cycle {n}")
            items = self._current_plans()
            if not items[0]:
                self._status(SEVERITY_NOTICE, f"resurvey ends after cycle {n - 1}: the mission was cleared")
                return None
            home = self._home()
            key = self._key(items, home)
            now = tel.now() or 0.0
            t0 = now + max(1.0, 1.5 * self._last_plan_wall + 0.5) * tel.speedup
            lost_before = self._link_epoch
            pm = self._plan_bounded(items, home, key, t0=t0, cycle=n)
            if self._link_epoch != lost_before:
                continue  # the link was lost while planning: plan again from where it is then
            if pm.ok:
                if self._streamer is None:  # still holding, and nobody took the vehicle meanwhile
                    self._vehicle_holding_after_outage(f"cycle {n}")
                if self.flight is not None and tuple(key[:3]) != tuple(self.flight.plan_key):
                    self._status(SEVERITY_INFO, f"cycle {cycles_text(n, cycles)} flies the plans uploaded meanwhile")
                left = (t0 - (tel.now() or t0)) / max(tel.speedup, 0.05)
                if left > 0 and any(r.is_moving for r in pm.planning.regions.values()):
                    self._stop.wait(left)  # start at the time the moving obstacles were placed for
                return pm
            tries += 1
            pic = self._traffic_picture()
            traffic = pic is not None and bool(pic.intruders())
            retry = pm.status == "failed" or (traffic and pm.status != "refused")
            if tries >= s.cycle_plan_tries or not retry:
                self._status(SEVERITY_ERROR, f"resurvey ends after cycle {n - 1}: cycle {n} has no plan "
                                             f"({pm.message})" + (f" after {tries} tries" if tries > 1 else ""))
                return None
            why = "around the traffic" if pm.status != "failed" else (
                "(the planner hung)" if "hung" in pm.message else "(the planner failed)")
            self._status(SEVERITY_WARNING, f"cycle {n}: no plan yet {why}; holding, trying again in "
                                           f"{s.cycle_retry_wait:g} s ({tries + 1}/{s.cycle_plan_tries})")
            self._stop.wait(s.cycle_retry_wait)
        return None

    def _vehicle_holding_after_outage(self, what: str) -> None:
        """After the vehicle link came back (or its failsafe fired), the vehicle must be armed,
        in the air and holding (OFFBOARD or AUTO.LOITER / READY) to be taken back; else the
        mission is aborted and the vehicle left to its pilot or failsafe. Waits (up to 5 s) for
        telemetry from after the return."""
        tel = self.telemetry
        back = max(self._link_back_wall, tel.last_gap[0])
        if not tel.wait_for(lambda: bool(tel._samples) and tel._samples[-1].wall > back
                            and tel.heartbeat_wall >= back, 5.0):
            raise _Abort(f"{what}: no position and HEARTBEAT from the vehicle after its link came back")
        since = tel.last_gap[0] - tel.last_gap[1]  # the start of the latest silence of the link
        if self._gcs_command_wall >= since:
            raise _Abort(f"{what}: a ground station commanded the vehicle during the link outage; left to it")
        main, sub = tel.mode()
        pos = tel.position()
        aerial = tel.mav_type not in (10, 11, 12)
        if not tel.armed or (aerial and (pos is None or pos[0][2] < 0.3) and tel.landed_state != 2):
            raise _Abort(f"{what}: the vehicle is not flying any more (armed {tel.armed})")
        if not (main == PX4_MAIN_OFFBOARD or (main == PX4_MAIN_AUTO and sub in (0, 1, PX4_SUB_AUTO_LOITER))):
            raise _Abort(f"{what}: the vehicle is in PX4 mode {main}/{sub}, not holding; left to it")

    def _set_reference(self, ref: PlanReference | None, t_start: Any = "keep") -> None:
        """Replace the reference the setpoint stream samples (and its time 0) at once."""
        with self._ref_lock:
            self._reference = ref
            if t_start != "keep":
                self._t_start = t_start

    def _fly_cycle(self, pm: PlannedMission, rec: FlightRecord) -> None:
        """Fly one cycle: the module docstring's steps 4 and 5, Traffic and Holding."""
        tel = self.telemetry
        t_start = tel.now()
        if t_start is None:
            raise _Abort("no vehicle time")
        if self._epoch is None:
            self._epoch = t_start
        tel.recording = []
        try:
            self._fly_cycle_loop(pm, rec, t_start)
        finally:
            recording, tel.recording = tel.recording, None
            if recording:
                rec.telemetry = [(t - t_start, n, e, d) for (t, n, e, d) in recording]

    def _fly_cycle_loop(self, pm: PlannedMission, rec: FlightRecord, t_start: float) -> None:
        from encoders.problem import EncoderOptions
        from mission_server.receding import RecedingHorizonPlanner, RecedingSettings
        from mission_server.verification import always_avoided_windows

        s, tel = self.settings, self.telemetry
        model, dt = pm.planning.vehicle, pm.planning.dt
        pos_idx = list(model.position_index)
        shift = 0.0 if pm.t0 is None else t_start - pm.t0
        X0, U0 = np.asarray(pm.plan.states, dtype=float), np.asarray(pm.plan.inputs, dtype=float)
        n0 = X0.shape[0] - 1
        base_plan = pm.base_planning if pm.base_planning is not None else pm.planning
        base_check = pm.base_check if pm.base_check is not None else (pm.check or pm.planning)
        leg = _Leg(truth=shift_moving(pm.scenario.with_horizon(n0), shift),
                   base_plan=shift_moving(base_plan.with_horizon(n0), shift),
                   base_check=shift_moving(base_check.with_horizon(n0), shift),
                   planning=shift_moving(pm.planning.with_horizon(n0), shift), states=X0.copy(), inputs=U0.copy())
        rec.truth = leg.truth
        self._set_reference(PlanReference.from_plan(model, leg.states, pm.altitude), t_start)
        encoding = EncoderOptions(inset=s.margin, clearance=max(s.margin, 1e-3))

        def planner_for(sc: Any) -> Any:
            if not s.replan:
                return None
            return RecedingHorizonPlanner(
                sc, RecedingSettings(window=s.window, backend=s.replan_backend, deadline=0.1,
                                     full_replan_deadline=0.05, threads=1, encoding=encoding),
                leg.states, leg.inputs)

        leg.planner = planner_for(leg.planning)
        aerial = "z" in model.state_names
        truth = leg.truth
        task_formulas = {n: parse(f"F G[0,{_num(d)}] {n}" if d > 0 else f"F {n}")
                         for n, d in truth.task_dwell.items()}
        end = truth.end_region
        end_formula = parse(f"G {end}") if end else None
        avoided = set(always_avoided_windows(truth.spec, dt, n0)) & set(truth.regions)
        moving = {n: r for n, r in leg.base_check.regions.items() if n in avoided and r.is_moving}
        pic = self._traffic_picture()
        meter = _TrafficMeter()
        k_rec, k_replan = -1, -1
        off_since: float | None = None
        late = _Throttle(s.late_report_period)
        errors = _Throttle(s.late_report_period)
        hold: dict[str, Any] | None = None
        job: _RestJob | None = None
        rj: _ReplanJob | None = None  # the replan running in its thread
        recheck = bool(moving) or pic is not None  # the obstacles where they are now, at the first sample
        try:
            while True:
                if self._stop.is_set():
                    raise _Abort("the mission server stops")
                self._check_link()
                if self._link_lost:
                    raise _LinkLost("the vehicle link is lost")
                now = tel.now() or t_start
                kv = int(math.floor((now - t_start) / dt + 1e-9))
                N = leg.N
                limit = kv if (hold is not None or job is not None) else min(kv, N)
                # -- record the samples whose time has come and that telemetry covers (never more
                # than half a wall second extrapolated: a silent link records nothing)
                while k_rec < limit:
                    j = k_rec + 1
                    tj = t_start + j * dt
                    ahead = tj - tel.latest_time()
                    if ahead > 0 and (now - tj < 0.1 * max(tel.speedup, 1.0) or ahead > 0.5 * tel.speedup):
                        break  # wait a moment for the message after tj
                    st = tel.state_at(tj)
                    rec.times.append(j * dt)
                    rec.positions.append(st[0][:2].copy())
                    k_rec = j
                    try:
                        self._monitor(pm, rec, task_formulas, leg.states, k_rec)
                    except Exception as exc:  # noqa: BLE001
                        log.exception("monitor failed")
                        self._status(SEVERITY_ERROR, f"manager error (monitor): {exc}; flying the last verified plan")
                if tel.position_age() > 2 * s.vehicle_link_timeout:
                    raise _Abort(f"no LOCAL_POSITION_NED from the vehicle for {tel.position_age():.1f} s "
                                 "(its HEARTBEAT still comes): cannot monitor the flight")
                version = leg.version
                if pic is not None:
                    meter.update(tel.recording, pic, self._traffic_settings, rec)
                    pic.prune(now)
                    version = pic.version()
                free = hold is None and job is None
                if free and k_rec >= N:
                    rec.outcome = "horizon"
                    break
                if free and k_rec >= 0 and len(rec.tasks_done) == len(task_formulas) and end_formula is not None \
                        and _holding(model, leg.states[k_rec:]):
                    rest = np.vstack([rec.flown[-1:], leg.states[k_rec + 1:, pos_idx]])
                    if holds(end_formula, labels(leg.truth.regions, rest, dt), dt):
                        rec.outcome = "early"
                        break
                # -- the vehicle must stay in OFFBOARD
                if tel.in_offboard():
                    off_since = None
                else:
                    off_since = now if off_since is None else off_since
                    if now - off_since > s.offboard_grace:
                        main, sub = tel.mode()
                        if self._failsafe_after_outage():
                            raise _LinkLost(f"the vehicle link fell silent for {tel.last_gap[1]:.1f} s and the "
                                            f"vehicle failed safe (PX4 mode {main}/{sub})")
                        raise _Abort(f"the vehicle left OFFBOARD (PX4 mode {main}/{sub}); holding")
                on_time = k_rec >= 0 and k_rec == kv
                # -- the replan in its thread: take it, or note that it is late / stuck
                if rj is not None:
                    if not rj.thread.is_alive():
                        self._replan_done(rj, leg, rec, pm, model, late, errors)
                        rj = None
                    else:
                        self._replan_overdue(rj, rec, late)
                # -- moving obstacles and traffic
                if job is not None:
                    overdue = now >= t_start + (job.ks - 0.1) * dt and job.thread.is_alive()
                    if overdue:  # not ready when needed: as late (a dodge stops), the thread is left
                        job.error = job.error or f"not ready by {job.ks * dt:g} s"
                        self._rest_stuck = job.thread
                    if overdue or not job.thread.is_alive():
                        hold = self._rest_job_done(job, leg, rec, pm, pic, moving, hold, k_rec, now, t_start,
                                                   planner_for)
                        job = None
                        continue
                elif on_time and hold is None and (recheck or version != leg.version):
                    recheck = False
                    job, hold = self._obstacles_changed(leg, rec, pm, pic, moving, version, k_rec, now, t_start,
                                                        planner_for)
                    continue
                elif on_time and hold is not None:
                    if now - hold["t"] > s.traffic_hold_timeout:
                        raise _Abort(f"traffic: no safe plan for {s.traffic_hold_timeout:g} s of holding")
                    stuck = self._rest_stuck is not None and self._rest_stuck.is_alive()
                    if k_rec >= hold["retry"] and not stuck:
                        job = self._hold_job(leg, rec, pm, pic, hold, k_rec, now, t_start)
                        continue
                # -- replan: from the state predicted at the next sample, due before that sample
                planner = leg.planner
                busy = rj is not None or (self._replan_stuck is not None and self._replan_stuck.is_alive())
                if free and planner is not None and not busy and k_rec > k_replan and on_time \
                        and k_rec + 1 + s.window < N:
                    k_replan = k_rec
                    k1 = k_rec + 1
                    due = t_start + k1 * dt
                    budget = (due - now) / max(tel.speedup, 1e-3)  # wall seconds left
                    if budget > 0.02:
                        rj = self._start_replan(planner, leg, rec, model, aerial, k_rec, due, budget, t_start)
                    continue
                # -- sleep until the next sample (or a short while)
                wait = ((k_rec + 1) * dt + t_start - now) / max(tel.speedup, 1e-3)
                self._stop.wait(min(max(wait, 0.002), 0.02))
        finally:
            if rj is not None and rj.thread.is_alive():  # no new replan until it returns
                self._replan_stuck = rj.thread
        rec.plan_positions = leg.states[:, pos_idx].copy()
        rec.truth = leg.truth

    # ------------------------------------------------------------------ replans in a thread
    def _start_replan(self, planner: Any, leg: "_Leg", rec: FlightRecord, model: Any, aerial: bool, k: int,
                      due: float, budget: float, t_start: float) -> _ReplanJob:
        """Start the replan for sample k + 1 (due at vehicle time ``due``, ``budget`` wall
        seconds from now) in a thread of its own: the flight loop never waits for a solver."""
        s, tel = self.settings, self.telemetry
        planner.settings.deadline = 0.7 * budget
        planner.settings.full_replan_deadline = 0.15 * budget
        k1 = k + 1
        job = _ReplanJob(planner=planner, k1=k1, due=due, budget=budget,
                         saved=(planner.plan_states.copy(), planner.plan_inputs.copy()), w0=time.monotonic())
        st = tel.state_at(t_start + k * leg.base_plan.dt)
        att = tel.attitude if s.measured_attitude or not aerial else None
        ref_k = planner.plan_states[k]
        x = ref_k if st is None else planner_state(model, ref_k, st[0], st[1], att)
        # predicted state at k1: the plan's, with the tracking error of sample k
        x1 = np.clip(planner.plan_states[k1] + (x - ref_k), model.state_lower, model.state_upper)
        history = rec.flown[:k1]

        def work() -> None:
            try:
                job.record = planner.make_step(k1, x1, history)
            except BaseException as exc:  # noqa: BLE001 - reported by the flight loop
                job.error = exc
            finally:
                job.finished = tel.now()

        job.thread = threading.Thread(target=work, name="replan", daemon=True)
        job.thread.start()
        return job

    def _replan_overdue(self, job: _ReplanJob, rec: FlightRecord, late: "_Throttle") -> None:
        """A replan still running: late once its sample has come, stuck (reported once) after
        five times its budget and at least 2 s; the plan in flight stays the last verified one."""
        tel = self.telemetry
        if not job.late and (tel.now() or job.due) > job.due:
            job.late = True
            rec.late += 1
            if late.note():
                self._status(SEVERITY_NOTICE, f"replan late: not ready after {job.budget:.2f} s "
                                              f"(x{late.take()}); flying the last verified plan")
        running = time.monotonic() - job.w0
        if not job.stuck and running > max(2.0, 5.0 * job.budget):
            job.stuck = True
            self._status(SEVERITY_WARNING, f"replanner stuck: running for {running:.1f} s, its deadline was "
                                           f"{job.budget:.2f} s; flying the last verified plan, no replans until "
                                           "it returns")

    def _replan_done(self, job: _ReplanJob, leg: "_Leg", rec: FlightRecord, pm: PlannedMission, model: Any,
                     late: "_Throttle", errors: "_Throttle") -> None:
        """A replan returned: fly it when it is accepted, in time and for the planner still in
        use; else put the planner's plan back (the one flown)."""
        planner = job.planner
        current = planner is leg.planner
        r, elapsed = job.record, time.monotonic() - job.w0
        if job.stuck:
            self._status(SEVERITY_NOTICE, f"replanner back after {elapsed:.1f} s; replanning again")
        if job.error is not None:
            planner.plan_states, planner.plan_inputs = job.saved
            exc = job.error
            log.error("replan failed", exc_info=(type(exc), exc, exc.__traceback__))
            if errors.note():
                self._status(SEVERITY_ERROR, f"manager error (replan): {type(exc).__name__}: {exc} "
                                             f"(x{errors.take()}); flying the last verified plan")
            return
        if r is None:
            return
        rec.replans.append(r)
        in_time = job.finished is not None and job.finished <= job.due and not job.late
        if r.accepted and in_time and current:
            leg.states, leg.inputs = planner.plan_states.copy(), planner.plan_inputs.copy()
            self._set_reference(PlanReference.from_plan(model, leg.states, pm.altitude))
            return
        if r.accepted:  # too late to fly (the vehicle is past its first sample), or a planner replaced
            planner.plan_states, planner.plan_inputs = job.saved
            r.accepted, r.message = False, "late: discarded" if current else "superseded: discarded"
        if not in_time and not job.late:
            job.late = True
            rec.late += 1
            if late.note():
                self._status(SEVERITY_NOTICE, f"replan late: {elapsed:.2f} s > {job.budget:.2f} s "
                                              f"(x{late.take()}); flying the last verified plan")

    # ------------------------------------------------------------------ traffic in flight
    def _m_need(self, dt: float) -> int:
        """Samples a rest-of-cycle plan gets (``traffic_replan_time`` wall seconds, + 1)."""
        return int(math.ceil(self.settings.traffic_replan_time * max(self.telemetry.speedup, 1e-3) / dt)) + 1

    def _measured_state(self, leg: "_Leg", k: int, t_start: float) -> np.ndarray:
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        st = self.telemetry.state_at(t_start + k * dt)
        ref = leg.states[min(k, leg.N)]
        if st is None:
            return ref.copy()
        aerial = "z" in model.state_names
        att = self.telemetry.attitude if self.settings.measured_attitude or not aerial else None
        return planner_state(model, ref, st[0], st[1], att)

    def _obstacles_changed(self, leg: "_Leg", rec: FlightRecord, pm: PlannedMission, pic: Any,
                           moving: Mapping[str, Region], version: int, k: int, now: float, t_start: float,
                           planner_for: Callable[[Any], Any]) -> tuple["_RestJob | None", dict | None]:
        """The traffic picture changed (or the cycle starts): the planner gets the new regions;
        a plan that now conflicts is replanned around them in time, else the vehicle stops."""
        s = self.settings
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        pos_idx = list(model.position_index)
        k1 = k + 1
        traffic = _traffic_regions(pic, t_start, pm.altitude, leg.base_plan, leg.N * dt)
        before = set(leg.traffic)
        leg.version, leg.traffic = version, tuple(sorted(traffic))
        leg.planning = with_avoided(leg.base_plan, traffic, k1 * dt)
        rec.traffic_seen.update(traffic)
        positions = np.vstack([rec.flown[:k1], leg.states[k1:, pos_idx]])
        conflict = first_conflict(positions, {**moving, **traffic}, dt, k1, 0.5 * s.margin)
        if conflict is None:
            leg.planner = planner_for(leg.planning)
            new = set(traffic) - before
            if new:
                self._status(SEVERITY_INFO, f"traffic: {', '.join(sorted(new))} seen; the plan keeps clear")
            return None, None
        kc, who = conflict
        lead = (kc - k) * dt
        m = self._m_need(dt)
        if kc - k1 - 2 >= m:
            ks = k1 + min(2 * m, kc - k1 - 3)  # up to twice the nominal time, if the conflict is that far
            x_s = np.clip(leg.states[ks] + (self._measured_state(leg, k, t_start) - leg.states[k]),
                          model.state_lower, model.state_upper)
            self._status(SEVERITY_NOTICE, f"traffic: {who} conflicts with the plan in {lead:.1f} s; "
                                          "planning around it")
            return self._rest_job(leg, rec, pm, pic, "dodge", ks, x_s, t_start, now), None
        # no time to plan around it before the conflict: stop, unless stopping is no better
        x = self._measured_state(leg, k, t_start)
        B, _ = braking_states(model, x, dt)
        pad = max(leg.N, kc) + 2 - k1
        hold_pos = np.vstack([rec.flown[:k1], B[1:, pos_idx], np.repeat(B[-1:, pos_idx], max(pad, 1), axis=0)])
        worse = first_conflict(hold_pos, {**moving, **traffic}, dt, k1, 0.5 * s.margin)
        if worse is not None and worse[0] <= kc:
            ks = max(k1 + 1, kc - 2)
            x_s = np.clip(leg.states[min(ks, leg.N)] + (x - leg.states[k]), model.state_lower, model.state_upper)
            self._status(SEVERITY_WARNING, f"traffic: {who} conflicts with the plan in {lead:.1f} s and stopping "
                                           "does not avoid it; replanning")
            return self._rest_job(leg, rec, pm, pic, "dodge", ks, x_s, t_start, now), None
        return None, self._begin_hold(leg, rec, pm, k, t_start,
                                      f"{who} conflicts with the plan in {lead:.1f} s, no time to plan around it")

    def _begin_hold(self, leg: "_Leg", rec: FlightRecord, pm: PlannedMission, k: int, t_start: float,
                    reason: str) -> dict[str, Any]:
        """Stop where the vehicle is (braking reference, then hold) and say why."""
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        B, Ub = braking_states(model, self._measured_state(leg, k, t_start), dt)
        leg.states = np.vstack([_rows(leg.states, k), B])
        leg.inputs = np.vstack([_rows(leg.inputs, k, zero=True), Ub])
        leg.planner = None
        self._set_reference(PlanReference.from_plan(model, leg.states, pm.altitude))
        rec.holds += 1
        self._status(SEVERITY_WARNING, f"traffic: {reason}; holding position")
        return {"since": k, "t": self.telemetry.now() or t_start, "retry": k, "end": k + len(B) - 1}

    def _hold_job(self, leg: "_Leg", rec: FlightRecord, pm: PlannedMission, pic: Any, hold: dict[str, Any],
                  k: int, now: float, t_start: float) -> "_RestJob":
        """Plan the rest of the cycle from the hold position (at rest)."""
        ks = max(hold["end"], k + self._m_need(leg.base_plan.dt))
        hold["retry"] = ks + 1
        x_s = leg.states[min(hold["end"], leg.N)].copy()
        return self._rest_job(leg, rec, pm, pic, "hold", ks, x_s, t_start, now)

    def _rest_job(self, leg: "_Leg", rec: FlightRecord, pm: PlannedMission, pic: Any, kind: str, ks: int,
                  x_s: np.ndarray, t_start: float, now: float) -> "_RestJob":
        """Start planning, in a thread, the rest of the cycle (the tasks not yet done, the
        end) from state ``x_s`` at sample ``ks``, around the obstacles where they will be."""
        from encoders.problem import EncoderOptions
        from mission_server.verification import check_plan

        s, tel = self.settings, self.telemetry
        dt = leg.base_plan.dt
        t0 = t_start + ks * dt
        budget = max(0.3, 0.8 * (t0 - now) / max(tel.speedup, 1e-3))
        traffic = _traffic_regions(pic, t0, pm.altitude, leg.base_plan, max(leg.N - ks, 0) * dt + 30.0)
        spec = rest_spec(leg.truth.spec, rec.tasks_done, leg.truth.task_dwell)
        plan_sc = with_avoided(shift_moving(leg.base_plan, ks * dt), traffic, 0.0, spec=spec).with_initial_state(x_s)
        check_sc = with_avoided(shift_moving(leg.base_check, ks * dt), traffic, 0.0, spec=spec) \
            .with_initial_state(x_s)
        job = _RestJob(kind=kind, ks=ks, version=pic.version() if pic is not None else leg.version,
                       names=tuple(sorted(traffic)), budget=budget)
        options = EncoderOptions(inset=s.margin, clearance=max(s.margin, 1e-3))
        rest = _rest_at_end(plan_sc, leg.truth.end_region, pm.altitude)
        deadline = time.monotonic() + budget

        def work() -> None:
            w0 = time.monotonic()
            try:
                r = staged_plan(plan_sc, options, s.backend, stage_time=max(0.2, min(s.stage_time, budget)),
                                deadline=deadline, rest=rest)
                if r is None:
                    job.error = f"no plan within {budget:.1f} s"
                    return
                X, U = r
                report = check_plan(check_sc.with_horizon(U.shape[0]), X, U)
                if not report.ok:
                    job.error = "the plan failed its check: " + "; ".join(report.problems)
                    return
                job.result = (X, U)
            except Exception as exc:  # noqa: BLE001 - a failed job means holding
                log.exception("rest-of-cycle plan failed")
                job.error = f"{type(exc).__name__}: {exc}"
            finally:
                job.elapsed = time.monotonic() - w0
                log.info("rest-of-cycle plan (%s from sample %d, %.2f s budget): %s in %.2f s", kind, ks, budget,
                         "found" if job.result is not None else job.error, job.elapsed)

        job.thread = threading.Thread(target=work, name="traffic-replan", daemon=True)
        job.thread.start()
        return job

    def _rest_job_done(self, job: "_RestJob", leg: "_Leg", rec: FlightRecord, pm: PlannedMission, pic: Any,
                       moving: Mapping[str, Region], hold: dict[str, Any] | None, k: int, now: float,
                       t_start: float, planner_for: Callable[[Any], Any]) -> dict[str, Any] | None:
        """Splice a rest-of-cycle plan in at its sample, or stop / try again (returns the hold)."""
        s = self.settings
        model, dt = leg.base_plan.vehicle, leg.base_plan.dt
        pos_idx = list(model.position_index)
        ks = job.ks
        reason = job.error or "late"
        if job.result is not None and now < t_start + (ks - 0.1) * dt and ks > k:
            X, U = job.result
            states = np.vstack([_rows(leg.states, ks), X])
            inputs = np.vstack([_rows(leg.inputs, ks, zero=True), U])
            traffic = _traffic_regions(pic, t_start, pm.altitude, leg.base_plan, (states.shape[0] - 1) * dt)
            k1 = k + 1
            positions = np.vstack([rec.flown[:k1], states[k1:, pos_idx]])
            c = first_conflict(positions, {**moving, **traffic}, dt, ks, 0.25 * s.margin)
            if c is None:
                n = states.shape[0] - 1
                leg.states, leg.inputs = states, inputs
                leg.truth = leg.truth.with_horizon(n)
                leg.base_plan, leg.base_check = leg.base_plan.with_horizon(n), leg.base_check.with_horizon(n)
                leg.planning = with_avoided(leg.base_plan, traffic, k1 * dt)
                leg.traffic = tuple(sorted(traffic))
                leg.version = job.version
                leg.planner = planner_for(leg.planning)
                rec.truth = leg.truth
                self._set_reference(PlanReference.from_plan(model, states, pm.altitude))
                rec.traffic_replans += 1
                held = "" if hold is None else f" (holding since {hold['since'] * dt:g} s)"
                self._status(SEVERITY_NOTICE, f"traffic: new plan around {', '.join(job.names) or 'the obstacles'} "
                                              f"from {ks * dt:g} s{held}")
                return None
            reason = f"the traffic moved while planning ({c[1]})"
        log.info("rest-of-cycle plan (%s, sample %d) not used: %s", job.kind, ks, reason)
        if job.kind == "dodge" or hold is None:
            return self._begin_hold(leg, rec, pm, k, t_start, f"no plan around the traffic in time ({reason})")
        hold["retry"] = k + 1
        return hold

    # ------------------------------------------------------------------ end of a cycle
    def _cycle_clearance(self, rec: FlightRecord) -> tuple[float, str | None]:
        """Smallest clearance of the cycle to the obstacles the spec avoids (static, moving;
        flown samples, LOCAL_POSITION_NED and between them) and to the traffic."""
        from mission_server.verification import always_avoided_windows

        best, where = math.inf, None
        truth = rec.truth
        if truth is not None and rec.positions:
            names = set(always_avoided_windows(truth.spec, truth.dt, len(rec.positions) - 1)) & set(truth.regions)
            c, w = region_clearance(truth.regions, sorted(names), rec.flown, np.asarray(rec.times))
            if c < best:
                best, where = c, w
            if rec.telemetry:
                T = np.asarray(rec.telemetry, dtype=float)
                c, w = region_clearance(truth.regions, sorted(names), T[:, [2, 1]], T[:, 0])
                if c < best:
                    best, where = c, w
        if rec.traffic_clearance < best:
            icao = rec.traffic_closest
            best, where = rec.traffic_clearance, (f"ADSB{int(icao):06X}" if isinstance(icao, (int, np.integer))
                                                  else "traffic")
        return best, where

    def _record_cycle(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None) -> CycleRecord:
        """The cycle's :class:`CycleRecord` (kept in ``cycles``, written to the state store)."""
        best, where = self._cycle_clearance(rec)
        replans = [r for r in rec.replans if getattr(r, "status", "") != "skipped"]
        plan = pm.plan
        cyc = CycleRecord(
            cycle=rec.cycle, cycles=1 if cycles is None else (None if cycles < 0 else cycles),
            wall_start=rec.utc_start, wall_end=time.time(), duration=float(rec.times[-1]) if rec.times else 0.0,
            plan_cost=None if plan is None else float(plan.objective),
            plan_steps=int(pm.planning.horizon) if pm.planning is not None else 0,
            dt=float(pm.planning.dt) if pm.planning is not None else 0.0,
            replans=len(replans), accepted=sum(1 for r in replans if r.accepted), late=rec.late,
            traffic_replans=rec.traffic_replans, holds=rec.holds, traffic_seen=sorted(rec.traffic_seen),
            min_clearance=best, min_clearance_to=where,
            traffic_clearance=rec.traffic_clearance if math.isfinite(rec.traffic_clearance) else None,
            satisfied=rec.satisfied, robustness=rec.robustness, tasks_done=dict(rec.tasks_done),
            outcome=rec.outcome, message=rec.message, resumed=rec.resumed,
            tasks_before_restart=list(rec.resumed_tasks), plan_key=tuple(pm.key[:3]), link_losses=rec.link_losses,
            outage=rec.outage, tasks_before_outage=list(rec.outage_tasks))
        with self._lock:
            self.cycles.append(cyc)
            if len(self.cycles) > 2 * CYCLES_KEPT:  # (the state store keeps them all)
                del self.cycles[:-CYCLES_KEPT]
            self._loop_tally[0] += 1
            self._loop_tally[1] += bool(cyc.satisfied)
            self._loop_tally[2] = min(self._loop_tally[2], cyc.min_clearance)
        rec.recorded = True
        self._store_call("write_record", "cycle", cyc.to_json())
        return cyc

    def _complete_cycle(self, pm: PlannedMission, rec: FlightRecord, cycles: int | None) -> CycleRecord:
        """The verdict on the flown cycle, its record, STATUSTEXT, MISSION_ITEM_REACHED of
        the last item, progress 'between cycles'."""
        truth = rec.truth if rec.truth is not None else pm.scenario
        flown = rec.flown
        dt = truth.dt
        rec.satisfied = bool(holds(truth.spec, labels(truth.regions, flown, dt), dt))
        rec.robustness = float(robustness(truth.spec, margins(truth.regions, flown, dt), dt)[0])
        rec.outcome = "complete"
        best, _ = self._cycle_clearance(rec)
        verdict = (f"spec satisfied (margin {rec.robustness:.2f} m)" if rec.satisfied
                   else f"spec VIOLATED (by {-rec.robustness:.2f} m)")
        clear = f", min clearance {best:.2f} m" if math.isfinite(best) else ""
        if cycles is None:
            rec.message = (f"mission complete: {len(rec.tasks_done)}/{len(truth.task_items)} tasks, {verdict}, "
                           f"{rec.late} late replans{clear}")
        else:
            rec.message = f"cycle {cycles_text(rec.cycle, cycles)} complete: {verdict}{clear}"
        if rec.link_losses:
            rec.message += f" ({rec.link_losses} link outage{'s' if rec.link_losses > 1 else ''}: the rest replanned)"
        self._status(SEVERITY_INFO if rec.satisfied else SEVERITY_WARNING, rec.message)
        n_items = len(pm.items[0])
        if n_items:
            self.server.item_reached(n_items - 1)
        cyc = self._record_cycle(pm, rec, cycles)
        self._save_progress("between", pm, rec, cycles)
        return cyc

    def _end_mission(self, pm: PlannedMission, cycles: int | None) -> None:
        """MISSION_CURRENT complete, the loop's summary, settle, then the end action."""
        n_items = len(pm.items[0])
        if cycles is not None:
            count, ok, clear = self._loop_tally
            self._status(SEVERITY_INFO, f"mission complete: {count} cycles, {ok} satisfied"
                                        + (f", min clearance {clear:.2f} m" if math.isfinite(clear) else ""))
        self.server.set_progress(seq=n_items, state=MISSION_STATE_COMPLETE, mode=0)
        self._end_action("z" in pm.planning.vehicle.state_names, "the mission")

    def _end_action(self, aerial: bool, what_end: str) -> None:
        """Let the vehicle settle on the last setpoint, then LAND (aerial, ``end_action: land``)
        or AUTO.LOITER; the setpoint stream stops."""
        tel = self.telemetry
        try:
            if self._link_lost:  # the vehicle holds by itself meanwhile: act once the link is back
                self._stop_streaming()
                if not self._await_link():
                    raise _Abort(f"end of {what_end}: the vehicle link is lost; the vehicle's failsafe has it")
            tel.wait_for(lambda: bool(tel._samples) and float(np.hypot(*tel._samples[-1].vel[:2])) < 0.15,
                         3.0 / max(tel.speedup, 0.05))
            if self.settings.end_action == "land" and aerial:
                r = self._command(MAV_CMD_NAV_LAND, what="land")
                what = "landing"
            else:
                r = self._command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_AUTO,
                                  PX4_SUB_AUTO_LOITER, what="hold")
                what = "holding"
            if r == MAV_RESULT_ACCEPTED:
                tel.wait_for(lambda: tel.custom_main != PX4_MAIN_OFFBOARD, 2.0)
                self._status(SEVERITY_INFO, f"{what} at the end of {what_end}")
            else:
                self._status(SEVERITY_WARNING, f"{what} refused by the vehicle (MAV_RESULT {r})")
        except _Abort as exc:
            self._status(SEVERITY_WARNING, str(exc))
        finally:
            self._stop_streaming()

    # ------------------------------------------------------------------ resume after a restart
    def _try_resume(self) -> None:
        """Decide, once the vehicle is seen, whether the progress left by a previous run of
        the server is a cycle in flight to finish (module docstring, Resume)."""
        s, tel = self.settings, self.telemetry
        prog = self._resume
        if prog is None:
            return
        seen = tel.custom_main >= 0 and tel.has_position() and self._home() is not None
        if not seen:
            if time.monotonic() - self._resume_since > s.resume_wait:
                self._resume = None
                self._status(SEVERITY_WARNING, f"not resuming cycle {prog['cycle']}: no heartbeat, position and "
                                               f"home from the vehicle within {s.resume_wait:g} s")
            return
        if self._gcs_seen < self._resume_since and time.monotonic() - self._resume_since < RESUME_GCS_WAIT:
            return  # a moment for the ground station to come back, so that it hears what happens
        self._resume = None
        self.resumed_at = time.monotonic()
        n, cycles = int(prog["cycle"]), prog.get("cycles")
        aerial = tel.mav_type not in (10, 11, 12)  # MAV_TYPE_GROUND_ROVER, SURFACE_BOAT, SUBMARINE
        pos = tel.position()
        up = pos is not None and pos[0][2] > 0.3
        airborne = tel.armed and (not aerial or up or tel.landed_state == 2)
        if not airborne:
            self._status(SEVERITY_INFO, f"progress of cycle {n} found, but the vehicle is not flying: not resuming")
            self._store_call("clear_progress")
            return
        main, sub = tel.mode()
        if not (main == PX4_MAIN_OFFBOARD or (main == PX4_MAIN_AUTO and sub in (0, 1, PX4_SUB_AUTO_LOITER))):
            # a pilot (manual modes) or the autopilot's own failsafe (RTL, LAND) has the vehicle
            self._status(SEVERITY_WARNING, f"not resuming cycle {n}: the vehicle is in PX4 mode {main}/{sub}, "
                                           "not holding")
            self._store_call("clear_progress")
            return
        items = self._current_plans()
        home = self._home()
        key = self._key(items, home)
        same = list(key[:3]) == list(prog["plan_key"]) and np.allclose(key[3:], prog["home"], atol=1e-6)
        done: dict[str, tuple[int, float]] = {}
        if prog["phase"] == "cycle" and same:
            nxt, done = n, dict(prog["tasks_done"])
        else:
            nxt = n + 1
            if prog["phase"] == "cycle":
                self._status(SEVERITY_NOTICE, f"cycle {n} was cut by the restart and its plans were replaced "
                                              "since: starting the next cycle with the new plans")
        last = cycles is None or (cycles > 0 and nxt > cycles)
        if not items[0] or last:
            why = "the mission was cleared" if not items[0] else "the mission was complete"
            self._status(SEVERITY_NOTICE, f"resuming after restart: {why}; {self.settings.end_action} now")
            self._store_call("clear_progress")
            self._end_action(aerial, "the mission")
            return
        epoch = prog.get("vehicle_epoch")
        now = tel.now()
        self._epoch = float(epoch) if isinstance(epoch, (int, float)) and now is not None and epoch <= now else None
        names = ", ".join(sorted(done)) if done else "none"
        self._status(SEVERITY_NOTICE, f"resuming cycle {cycles_text(nxt, cycles)} after restart: tasks done {names}")
        t0 = (now or 0.0) + max(1.0, 1.5 * self._last_plan_wall + 0.5) * tel.speedup
        pm = self._plan_bounded(items, home, key, t0=t0, done=tuple(done), cycle=nxt)
        if not pm.ok:
            self._status(SEVERITY_ERROR, f"cannot resume cycle {nxt}: {pm.message}; the vehicle holds")
            self._store_call("clear_progress")
            return
        self._fly(pm, cycles=cycles, first_cycle=nxt, resumed=done if nxt == n else None)

    def _prepare(self, pm: PlannedMission, takeoff_seq: int | None) -> None:
        """Arm, take off (quadrotor), warm up the stream, switch to OFFBOARD."""
        tel = self.telemetry
        if not tel.wait_for(lambda: tel.custom_main >= 0 and bool(tel._samples), 5.0):
            raise _Abort("no heartbeat or position from the vehicle")
        if not tel.armed:
            r = self._command(MAV_CMD_COMPONENT_ARM_DISARM, 1.0, what="arm")
            if r != MAV_RESULT_ACCEPTED:
                raise _Abort(f"arming refused by the vehicle (MAV_RESULT {r})")
            if not tel.wait_for(lambda: tel.armed, 3.0):
                raise _Abort("the vehicle did not arm")
        aerial = "z" in pm.planning.vehicle.state_names
        if aerial:
            alt = pm.altitude
            pos = tel.position()
            if pos is None or pos[0][2] < alt - 0.3:
                home_alt = (self._home() or (0.0, 0.0, 0.0))[2]
                r = self._command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home_alt + alt,
                                  what="takeoff")
                if r != MAV_RESULT_ACCEPTED:
                    raise _Abort(f"take-off refused by the vehicle (MAV_RESULT {r})")
                self._status(SEVERITY_INFO, f"taking off to {alt:g} m")
                wall_limit = self.settings.takeoff_timeout / max(tel.speedup, 0.05)
                if not tel.wait_for(lambda: bool(tel._samples) and abs(tel._samples[-1].pos[2] - alt) < 0.15
                                    and abs(tel._samples[-1].vel[2]) < 0.3, wall_limit):
                    raise _Abort(f"take-off did not reach {alt:g} m within {self.settings.takeoff_timeout:g} s")
            if takeoff_seq is not None:
                self.server.item_reached(takeoff_seq)
        # setpoint stream: plan time 0 until the switch
        self._set_reference(PlanReference.from_plan(pm.planning.vehicle, pm.plan.states, pm.altitude), None)
        self._start_streaming()
        warm = self.settings.offboard_warmup
        t_w = tel.now() or 0.0
        tel.wait_for(lambda: False, max(0.2, warm / max(tel.speedup, 0.05)))
        if (tel.now() or 0.0) - t_w < warm * 0.9:
            tel.wait_for(lambda: False, 0.5)
        r = self._command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD, 0,
                          what="offboard")
        if r != MAV_RESULT_ACCEPTED:
            raise _Abort(f"OFFBOARD refused by the vehicle (MAV_RESULT {r})")
        if not tel.wait_for(lambda: tel.custom_main == PX4_MAIN_OFFBOARD, 3.0):
            raise _Abort("the vehicle did not enter OFFBOARD")

    def _start_streaming(self) -> None:
        s = self.settings
        ts, tc = self._target()
        tel = self.telemetry

        def make() -> Any:
            with self._ref_lock:
                ref, t_start = self._reference, self._t_start
            now = tel.now()
            if ref is None or now is None or self._link_lost:  # no setpoints into the void
                return None
            t_plan = 0.0 if t_start is None else now - t_start
            return setpoint_message(ref.sample(t_plan), int(now * 1000.0), ts, tc, s.type_mask)

        def rate() -> float:
            return min(max(s.setpoint_rate * tel.speedup, 10.0), 250.0)

        self._stop_streaming()
        self._streamer = SetpointStreamer(self._send_vehicle, make, rate).start()

    def _stop_streaming(self) -> None:
        if self._streamer is not None:
            self._streamer.stop()
            if self.flight is not None:
                self.flight.stream_max_gap = max(self.flight.stream_max_gap, self._streamer.max_interval)
            self._streamer = None

    def _monitor(self, pm: PlannedMission, rec: FlightRecord, task_formulas: Mapping[str, Any],
                 plan_states: np.ndarray, k: int) -> None:
        """Tasks done on the flown samples 0..k; MISSION_CURRENT = the task the plan does next."""
        truth = rec.truth if rec.truth is not None else pm.scenario
        dt = truth.dt
        flown = rec.flown
        lab = labels(truth.regions, flown, dt)
        for name, f in task_formulas.items():
            if name not in rec.tasks_done and holds(f, lab, dt):
                seq = truth.task_items[name]
                rec.tasks_done[name] = (seq, k * dt)
                self._save_progress("cycle", pm, rec, self._loop_cycles)  # durable before it is told
                self.server.item_reached(seq)
                self._status(SEVERITY_INFO, f"task {name} (item {seq}) done at {k * dt:g} s "
                                            f"[{len(rec.tasks_done)}/{len(task_formulas)}]")
        todo = [n for n in task_formulas if n not in rec.tasks_done]
        if not todo:  # on the way to the end: the last item (e.g. RETURN_TO_LAUNCH) is current
            if pm.items[0]:
                self.server.set_progress(seq=len(pm.items[0]) - 1)
            return
        ix, iy = pm.planning.vehicle.position_index
        full = np.vstack([flown, plan_states[k + 1:, [ix, iy]]])
        lab_full = labels({n: truth.regions[n] for n in todo}, full, dt)
        when = {n: _dwell_done(lab_full[n], int(round(truth.task_dwell[n] / dt))) for n in todo}
        nxt = min(todo, key=lambda n: (when[n] if when[n] is not None else math.inf, truth.task_items[n]))
        self.server.set_progress(seq=truth.task_items[nxt])

    def _abort(self, reason: str) -> None:
        self.server.set_progress(state=MISSION_STATE_PAUSED, mode=2)
        self._status(SEVERITY_CRITICAL, f"mission aborted: {reason}")
        try:
            if self._streamer is not None and self.telemetry.in_offboard() and not self._stop.is_set():
                self._command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_AUTO,
                              PX4_SUB_AUTO_LOITER, tries=1, what="hold")
        except _Abort:
            pass
        finally:
            self._stop_streaming()

    # ------------------------------------------------------------------ waiting (tests, demo)
    def wait_state(self, states: Sequence[str], timeout: float) -> bool:
        """Wait until ``state`` is one of ``states`` (wall seconds); True when it is."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.state in states:
                return True
            time.sleep(0.05)
        return self.state in states


# ----------------------------------------------------------------------------- first plan


def _problem(scenario: Any, **kw: Any) -> Any:
    from encoders.problem import PlanningProblem

    p = PlanningProblem(vehicle=scenario.vehicle, horizon=kw.pop("horizon", scenario.horizon),
                        initial_state=np.asarray(kw.pop("initial_state", scenario.initial_state), dtype=float),
                        spec=kw.pop("spec", scenario.spec), regions=scenario.regions, workspace=scenario.workspace,
                        cost_weights=scenario.cost_weights, loop=scenario.loop, **kw)
    p.validate()
    return p


def _extent(f: Any) -> float:
    """Seconds into the future the truth of ``f`` depends on (inf for unbounded operators)."""
    from encoders.mtl.syntax import Always, Eventually, Next, Release, Until, children

    own = 0.0
    if isinstance(f, (Eventually, Always, Until, Release)):
        own = f.interval.hi
    elif isinstance(f, Next):
        own = math.nan  # dt-dependent; not used by mission specs
    sub = max((_extent(c) for c in children(f)), default=0.0)
    return own + sub if not math.isnan(own) else math.inf


def staged_plan(scenario: Any, options: Any, backend: str, *, stage_time: float = 3.0,
                deadline: float | None = None, speed_fraction: float = 0.5,
                rest: Callable[[np.ndarray], np.ndarray | None] | None = None,
                max_horizon: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """A plan that does the tasks one at a time: states (N+1, n) and inputs (N, m), N chosen here.

    The specification's top-level conjuncts (negation normal form) are split into *tasks*
    (``F[a,b] phi`` with phi of bounded extent e, e.g. ``F G[0,d] T``), *end conditions*
    (``F`` of an unbounded phi, e.g. ``F G RALLY``) and the rest (``G !(O1 | ...)``,
    orderings). Stage j starts at sample s with the state reached so far (earlier samples are
    history, fixed data) and plans a window s..s+W for

        rest & (tasks done so far) & F[a, min(b, (s+W) dt - e)] phi_j,

    i.e. the nearest task not yet done (by the distance to its region at time s dt) must be
    done inside the window; W starts at the straight-line estimate (distance / (speed_fraction
    * top speed) + e, in steps, + 2) and grows by half until the stage is feasible. The stage's
    trajectory is kept up to the first sample c at which the task holds on the prefix, and the
    next stage starts at c + 1 (sample c stays history, so the next stage does not re-impose
    the margins on a sample the solver put on their edge). Stage j's margins (inset and
    clearance) are the options' plus (J - j) 1e-4 m, J the number of stages, so that each
    stage's fixed first sample lies strictly inside the next stage's, smaller, margins. A last
    stage plans ``rest & tasks & end conditions``, its window grown until feasible, and ends
    in the state ``rest(position)`` when that gives one (e.g. at rest in the end region); N is
    its end. None when a stage stays infeasible (its end beyond ``max_horizon``, default 4 x
    the scenario's horizon + 8) or the ``deadline`` (time.monotonic()) passes. The plan
    satisfies the specification with the options' margins (each stage's monitor-checked
    prefix does) -- the caller verifies it.
    """
    import shapely

    from encoders.backends import SolveSettings, get_backend
    from encoders.encoder import encode
    from encoders.mtl.nnf import to_nnf
    from encoders.mtl.syntax import And, Const, Eventually, Interval, atoms

    be = get_backend(backend)
    nnf = to_nnf(scenario.spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    tasks = [c for c in conjuncts if isinstance(c, Eventually) and math.isfinite(_extent(c.arg))]
    ends = [c for c in conjuncts if isinstance(c, Eventually) and not math.isfinite(_extent(c.arg))]
    rest_parts = [c for c in conjuncts if not isinstance(c, Eventually)]
    model, dt = scenario.vehicle, scenario.dt
    ix, iy = model.position_index
    n_stages = len(tasks) + 1
    limit = int(max_horizon) if max_horizon is not None else 4 * scenario.horizon + 8
    X = np.zeros((limit + 2, model.n_states))
    U = np.zeros((limit + 1, model.n_inputs))
    lo, hi = np.asarray(model.state_lower, float), np.asarray(model.state_upper, float)
    X[0] = np.clip(np.asarray(scenario.initial_state, dtype=float), lo, hi)
    speed = speed_fraction * _top_speed_of(model)

    def conj(parts: list) -> Any:
        return Const(True) if not parts else parts[0] if len(parts) == 1 else And(tuple(parts))

    def distance(f: Any, s: int) -> float:
        names = [n for n in atoms(f) if n in scenario.regions]
        p = shapely.Point(X[s, [ix, iy]])
        return min((scenario.regions[n].polygon_at(s * dt).distance(p) for n in names), default=0.0)

    def solve(parts: list, s: int, end: int, j: int, terminal: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray] | None:
        bump = (n_stages - j) * 1e-4
        opts = dataclasses.replace(options, inset=options.inset + bump, clearance=options.clearance + bump)
        x0 = np.clip(X[s], lo, hi)
        extra = {} if terminal is None else {"tail_positions": np.zeros((0, 2)), "terminal_state": terminal}
        try:
            enc = encode(_problem(scenario, horizon=end, initial_state=x0, spec=conj(parts), start=s,
                                  history=X[:s, [ix, iy]] if s else None, **extra), opts)
        except Exception:  # noqa: BLE001 - a stage that cannot be encoded is a failed stage
            log.debug("stage encoding failed", exc_info=True)
            return None
        if enc.infeasible_reasons:
            return None
        tl = stage_time if deadline is None else min(stage_time, deadline - time.monotonic())
        if tl <= 0.05:
            return None
        r = be.solve(enc.model, SolveSettings(time_limit=tl, relative_gap=0.2, threads=1))
        if r.x is None:
            return None
        tr = enc.decode(r.x)
        return tr.states, tr.inputs

    s, done, todo = 0, [], list(tasks)
    j = 0
    while todo:
        todo.sort(key=lambda f: distance(f, s))
        progressed = False
        for task in todo:
            e = _extent(task.arg)
            w = int(math.ceil((distance(task, s) / speed + e) / dt)) + 2
            stage = None
            while stage is None and w <= limit - s:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                end = s + w
                last = end * dt - e
                if last >= task.interval.lo:
                    bounded = Eventually(task.arg, Interval(task.interval.lo, min(task.interval.hi, last)))
                    stage = solve(rest_parts + done + [bounded], s, end, j)
                if stage is None:
                    w = int(w * 1.5) + 1
            if stage is None:
                continue
            st, inp = stage
            full = np.vstack([X[:s, [ix, iy]], st[:, [ix, iy]]])
            c = next((c for c in range(s, s + len(st))
                      if holds(task, labels(scenario.regions, full[: c + 1], dt), dt)), None)
            if c is None:
                continue
            c1 = min(c + 1, s + len(st) - 1)
            X[s:c1 + 1] = st[: c1 - s + 1]
            U[s:c1] = inp[: c1 - s]
            s = c1
            done.append(task)
            todo.remove(task)
            j += 1
            progressed = True
            break
        if not progressed:
            return None
    # the last stage: every task done (history), the end conditions
    target = [n for f in ends for n in atoms(f) if n in scenario.regions]
    p = shapely.Point(X[s, [ix, iy]])
    dist = min((scenario.regions[n].polygon.distance(p) for n in target), default=0.0)
    w = int(math.ceil(dist / speed / dt)) + 3
    terminal = rest(X[s, [ix, iy]]) if rest is not None else None
    while w <= limit - s:
        if deadline is not None and time.monotonic() >= deadline:
            return None
        final = solve(rest_parts + done + ends, s, s + w, n_stages, terminal)
        if final is not None:
            st, inp = final
            X[s:s + w + 1], U[s:s + w] = st, inp
            return X[:s + w + 1].copy(), U[:s + w].copy()
        w = int(w * 1.5) + 1
    return None


def _top_speed_of(model: Any) -> float:
    """Largest speed along one axis the model allows (m/s); 1 when unbounded."""
    names = list(model.state_names)
    speeds = [min(abs(model.state_lower[names.index(v)]), abs(model.state_upper[names.index(v)]))
              for v in ("vx", "vy") if v in names]
    if not speeds and "speed" in model.input_names:
        speeds.append(abs(model.input_upper[list(model.input_names).index("speed")]))
    v = min(speeds) if speeds else math.inf
    return v if math.isfinite(v) and v > 0 else 1.0


# ----------------------------------------------------------------------------- pieces


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:.12g}"


def _rest_at_end(scenario: Any, end_region: str | None, altitude: float
                 ) -> Callable[[np.ndarray], np.ndarray | None]:
    """``rest(position)``: the state at rest (velocities, tilts, rates 0) at the centroid of the
    static end region nearest ``position``, at ``altitude`` (z); None for a model without
    velocity states (the car stops by itself) or without an end region."""
    from encoders.mtl import atoms
    from shapely.geometry import Point

    model = scenario.vehicle
    names = list(model.state_names)
    regions = []
    if end_region and "vx" in names and "vy" in names:
        try:
            regions = [scenario.regions[n] for n in sorted(atoms(parse(end_region)))
                       if n in scenario.regions and not scenario.regions[n].is_moving]
        except Exception:  # noqa: BLE001 - no stop then
            regions = []
    ix, iy = model.position_index
    lo, hi = np.asarray(model.state_lower, float), np.asarray(model.state_upper, float)

    def rest(position: np.ndarray) -> np.ndarray | None:
        if not regions:
            return None
        p = Point(float(position[0]), float(position[1]))
        r = min(regions, key=lambda r: r.polygon.distance(p))
        c = r.polygon.centroid
        x = np.zeros(len(names))
        x[ix], x[iy] = c.x, c.y
        if "z" in names:
            x[names.index("z")] = altitude
        return np.clip(x, lo, hi)

    return rest


def _run_niced(fn: Callable[[], None], nice: int, timeout: float | None = None) -> bool:
    """Run ``fn`` in a thread whose scheduling priority is ``nice`` steps lower (Linux threads
    are tasks: os.setpriority on the native thread id; threads it starts inherit it), wait
    for it (at most ``timeout`` wall seconds), and re-raise its exception here. False when it
    is still running after ``timeout`` (it is left to finish on its own: a Python thread
    cannot be killed)."""
    box: dict[str, BaseException] = {}

    def body() -> None:
        if nice > 0 and hasattr(os, "setpriority"):
            try:
                tid = threading.get_native_id()
                os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + int(nice))
            except OSError:
                pass
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
            box["error"] = exc

    t = threading.Thread(target=body, name="mission-flight", daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        return False
    if "error" in box:
        raise box["error"]
    return True


def _holding(model: Any, states: np.ndarray, speed: float = 0.1) -> bool:
    """The plan from here on stays put: every planar speed (velocity states, else the step
    displacement / dt) below ``speed`` m/s."""
    X = np.asarray(states, dtype=float)
    names = list(model.state_names)
    if "vx" in names and "vy" in names:
        v = np.hypot(X[:, names.index("vx")], X[:, names.index("vy")])
    else:
        ix, iy = model.position_index
        v = np.hypot(np.diff(X[:, ix]), np.diff(X[:, iy])) / model.dt if len(X) > 1 else np.zeros(1)
    return bool(np.all(v < speed))


def _dwell_done(inside: np.ndarray, steps: int) -> int | None:
    """First sample c with inside[c - steps .. c] all true (the dwell of F G[0,d] done at c)."""
    run = 0
    for c, v in enumerate(np.asarray(inside, dtype=bool)):
        run = run + 1 if v else 0
        if run >= steps + 1:
            return c
    return None


def _derate(block: Mapping[str, Any], factor: float) -> dict:
    """The vehicle block with the velocity-type bounds (DERATED_BOUNDS) scaled by ``factor``."""
    out = copy.deepcopy(dict(block))
    bounds = out.get("bounds")
    if factor >= 1.0 or not isinstance(bounds, Mapping):
        return out
    bounds = dict(bounds)
    for key in DERATED_BOUNDS:
        v = bounds.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            bounds[key] = float(v) * factor
        elif isinstance(v, (list, tuple)) and all(isinstance(c, (int, float)) for c in v):
            bounds[key] = [float(c) * factor for c in v]
    out["bounds"] = bounds
    return out


def _with_margin(scenario: Any, margin: float) -> tuple[Any, Any]:
    """(planning scenario, checking scenario): the workspace shrunk by ``margin`` for the
    encoder, and by ``margin`` less 1 mm for the plan's verification (the solver's feasibility
    tolerance must not make a plan on the shrunk edge fail its check)."""
    if margin <= 0:
        return scenario, scenario
    poly = scenario.workspace.polygon

    def shrunk(m: float) -> Region:
        inner = poly.buffer(-m, join_style="mitre")
        if inner.is_empty or inner.geom_type != "Polygon":
            raise ValueError(f"the workspace (inclusion fence) is thinner than twice the flight margin {margin:g} m")
        return Region("workspace", inner)

    plan = dataclasses.replace(scenario, workspace=shrunk(margin))
    check = dataclasses.replace(scenario, workspace=shrunk(max(margin - 1e-3, 0.0))) if margin > 1e-3 else scenario
    return plan, check


# ----------------------------------------------------------------------------- serve


def add_serve_arguments(parser: Any) -> Any:
    """``serve`` with the mission manager: the server's options plus the manager's."""
    from mission_server.server import add_serve_arguments as server_arguments

    server_arguments(parser)
    parser.add_argument("--ordered", action="store_true",
                        help="fly the tasks in upload order (each task not entered before the previous one)")
    parser.add_argument("--time-limit", type=float, default=None, metavar="S",
                        help="seconds for the initial full-horizon plan (default 30)")
    parser.add_argument("--no-manager", action="store_true",
                        help="relay and mission protocol only: MISSION_START is answered UNSUPPORTED")
    parser.add_argument("--resurvey", nargs="?", const=True, default=None, type=_cycles_argument,
                        metavar="CYCLES",
                        help="fly the mission again and again without landing: CYCLES cycles, or until "
                             "stopped or cleared without a number (config: mission_manager.resurvey)")
    return parser


def _cycles_argument(text: str) -> int:
    import argparse

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of cycles, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive number of cycles, got {text!r}")
    return n


def run_serve(args: Any) -> int:
    """``python -m mission_server serve``: the server with a mission manager attached."""
    import sys

    from mission_server.scenario import ScenarioError, read_yaml
    from mission_server.server import run_serve as server_run

    if getattr(args, "no_manager", False):
        return server_run(args)
    data: Mapping[str, Any] = {}
    if getattr(args, "config", None):
        try:  # the guarded reader: size, UTF-8, nesting, aliases, duplicate keys
            data = read_yaml(args.config, "config")[0] or {}
        except ScenarioError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    try:
        settings = ManagerSettings.from_config(data, str(getattr(args, "config", None) or "config"),
                                               ordered=bool(getattr(args, "ordered", False)),
                                               time_limit=getattr(args, "time_limit", None),
                                               resurvey=getattr(args, "resurvey", None))
    except ManagerSettingsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    holder: dict[str, MissionManager] = {}

    def attach(server: Any) -> Callable[[], None]:
        holder["m"] = MissionManager(server, settings).attach().start()
        return holder["m"].stop

    from mission_server.cli import filtered_native_stderr

    with filtered_native_stderr():  # gSCIP's harmless callback noise
        return server_run(args, attach=attach)
