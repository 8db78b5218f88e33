"""The mission manager: plan the uploaded mission, fly it with setpoints, report progress.

:class:`MissionManager` hooks into a :class:`~mission_server.mavlink.server.MissionServer` (its hooks
``on_plan_changed``, ``on_mission_start``, ``on_mission_mode``, ``on_vehicle_message``,
``on_gcs_message``) and does everything slow in its own worker thread; the server's protocol
loop only ever takes a lock for a few microseconds.

Life cycle
----------
1. **Planning, before the start.** Once the mission, fence and rally plans have been quiet
   for ``preplan_delay`` seconds after an upload (and the home position is known: the
   manager asks the vehicle for HOME_POSITION and GPS_GLOBAL_ORIGIN), the worker builds the
   scenario (:func:`~mission_server.missions.translation.mission_to_scenario`: the local frame is
   centred on the vehicle's GPS_GLOBAL_ORIGIN, else its HOME_POSITION, else ``home`` of the
   settings; the start is the vehicle's measured position, the height the take-off
   altitude) and plans it with the flight margins (below) within ``time_limit`` seconds:
   first :func:`staged_plan` (the tasks one at a time, nearest first, each a small MILP, then
   a stop at rest in the end region; seconds where the whole MILP takes minutes to find any
   plan), then improved at that horizon for at most ``improve_time`` s (kept when it is
   cheaper and verified): the MILP with the staged plan's obstacle sides fixed, round after
   round from each new plan's sides, then the whole MILP from the best one
   (:mod:`encoders.heuristics.side_search`); the whole MILP alone when the
   staged plan fails. Every plan flown has passed :func:`~mission_server.planning.verification.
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
   mode 6), then stream the plan (:mod:`mission_server.flight.setpoints`: interpolated positions,
   velocities and accelerations, ENU -> NED) at ``setpoint_rate`` per *vehicle* second (so
   ``setpoint_rate * speedup`` per wall second, at least 10, at most 250), from a second
   thread that never waits for the planner.
4. **Every sample** t_k = t_start + k dt of vehicle time: the flown position at t_k
   (LOCAL_POSITION_NED interpolated to t_k) joins the history; the MTL monitor on the
   history decides whether each task's formula ``F G[0,d] T`` now holds (then
   MISSION_ITEM_REACHED of its item and a STATUSTEXT); MISSION_CURRENT names the task the plan
   does next (the server sends it at 1 Hz); and :class:`~mission_server.planning.receding.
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
cleared``), then the end action. Each cycle leaves a :class:`~mission_server.flight.cycles.
CycleRecord` (``cycles``; a JSON ``cycle`` record in the state store): times, plan cost,
replans (accepted / late), the smallest clearance to any obstacle (static, moving, traffic;
on the flown samples, on every LOCAL_POSITION_NED and between them) and the verdict and
robustness of the specification on the flown cycle. A plan record is written after every
planning.

Traffic
-------
ADSB_VEHICLE from either link feeds a :class:`~mission_server.flight.traffic.TrafficPicture` (config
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

Modules
-------
This module holds :class:`MissionManager` (the hooks, the worker, the flight and its cycles,
the links, resume); its pieces live in modules of their own and are re-exported here:
:mod:`~mission_server.flight.settings` (ManagerSettings), :mod:`~mission_server.flight.telemetry`
(VehicleTelemetry, planner_state), :mod:`~mission_server.mavlink.statustext`,
:mod:`~mission_server.flight.records` (PlannedMission, FlightRecord),
:mod:`~mission_server.flight.mission_planner` (MissionPlanner: planning a mission),
:mod:`~encoders.heuristics.staged` (staged_plan), :mod:`~mission_server.flight.margins`,
:mod:`~mission_server.flight.replans` (ReplanRunner: replans in threads),
:mod:`~mission_server.flight.traffic_response` (TrafficResponse), :mod:`~mission_server.flight.niced_thread`,
:mod:`~mission_server.flight.checks`, :mod:`~mission_server.mavlink.autopilot_modes` and
:mod:`~mission_server.commands.serve` (``serve``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from encoders.mtl import holds, parse, robustness
from encoders.regions import labels, margins
from mission_server.flight.cycles import (
    CycleRecord,
    ResurveyError,
    check_progress,
    cycles_text,
    make_progress,
    region_clearance,
    shift_moving,
)
from mission_server.flight.checks import _dwell_done, _holding, _num
from mission_server.flight.margins import DERATED_BOUNDS, _derate, _with_margin
from mission_server.flight.records import FlightRecord, PlannedMission, _Leg
from mission_server.mavlink.autopilot_modes import (
    _MODE_COMMANDS,
    CMD_NAV_TAKEOFF,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_TYPE_GCS,
    MSG_ID_ATTITUDE,
    MSG_ID_GPS_GLOBAL_ORIGIN,
    MSG_ID_HOME_POSITION,
    MSG_ID_LOCAL_POSITION_NED,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LOITER,
    SEVERITY_CRITICAL,
    SEVERITY_ERROR,
    SEVERITY_INFO,
    SEVERITY_NOTICE,
    SEVERITY_WARNING,
)
from mission_server.flight.settings import ManagerSettings, ManagerSettingsError, _finite, _show, _traffic_settings
from mission_server.mavlink.links import mavlink
from mission_server.missions.items import MissionItem, MissionType, plan_crc32
from mission_server.flight.mission_planner import MissionPlanner, _traffic_regions
from mission_server.mavlink.protocol import (
    MISSION_STATE_ACTIVE,
    MISSION_STATE_COMPLETE,
    MISSION_STATE_PAUSED,
    PlanRejected,
)
from mission_server.flight.niced_thread import _run_niced
from mission_server.flight.replans import ReplanRunner, _ReplanJob, _Throttle
from mission_server.commands.serve import _cycles_argument, add_serve_arguments, run_serve
from mission_server.flight.setpoints import PlanReference, SetpointStreamer, setpoint_message
from encoders.heuristics.staged import _extent, _problem, _rest_at_end, _top_speed_of, staged_plan
from mission_server.mavlink.statustext import statustext_messages
from mission_server.flight.telemetry import VehicleTelemetry, _Sample, planner_state
from mission_server.flight.traffic_response import TrafficResponse, _RestJob, _rows, _TrafficMeter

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
] + [  # the pieces moved to their own modules, still importable from here
    "_finite", "_show", "_traffic_settings", "_derate", "_with_margin", "DERATED_BOUNDS", "_dwell_done",
    "_holding", "_num", "_rest_at_end", "_problem", "_extent", "_top_speed_of", "_Sample", "_cycles_argument",
    "_run_niced", "_traffic_regions", "_rows", "_TrafficMeter", "_RestJob", "_ReplanJob", "_Throttle", "_Leg",
]

#: STATUSTEXTs (``events``) and cycle records (``cycles``) kept in memory (the newest; an
#: endless resurvey must not grow without bound; the state store keeps every record)
EVENTS_KEPT, CYCLES_KEPT = 1000, 500

#: wall seconds a resume waits for a ground station's HEARTBEAT (it reconnects within ~1 s)
RESUME_GCS_WAIT = 2.0


class _Abort(Exception):
    """Ends a flight: the message goes to STATUSTEXT."""


class _LinkLost(Exception):
    """Cuts a cycle: the vehicle link was lost (or its silence made the vehicle fail safe);
    the rest of the cycle is planned again once it is back."""


class MissionManager:
    """Plans and flies the missions of a :class:`~mission_server.mavlink.server.MissionServer`.

    ``MissionManager(server, settings).attach().start()``; ``stop()`` ends the worker (a
    flight in progress is aborted: the vehicle is told to hold). ``state`` is one of
    ``idle``, ``planning``, ``ready``, ``refused``, ``flying``, ``complete``, ``aborted``;
    ``planned`` the last :class:`PlannedMission` made before a start, ``flight`` the
    :class:`FlightRecord` of the last (or current) cycle, ``cycles`` the
    :class:`~mission_server.flight.cycles.CycleRecord` of every cycle flown, ``traffic`` the
    :class:`~mission_server.flight.traffic.TrafficPicture` (None before home is known or with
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
        self._planner = MissionPlanner(self.settings, self.telemetry, self._traffic_picture,
                                       lambda: self._epoch)
        self._replans = ReplanRunner(self.settings, self.telemetry, self._status, self._set_reference)
        self._flight_traffic = TrafficResponse(self.settings, self.telemetry, self._status,
                                               self._set_reference)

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
        """The :class:`~mission_server.flight.traffic.TrafficPicture` in the local frame of the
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
                    from mission_server.missions.geodesy import LocalFrame
                    from mission_server.flight.traffic import TrafficPicture, TrafficSettings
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
            # the relative gap (cost - bound) / cost: 0 % is proven optimal
            proven = f", gap {r.gap:.1%} to the bound" if r.gap is not None else ""
            self._status(SEVERITY_INFO, f"{what}: cost {r.objective:.3g}{proven}, {pm.planning.horizon} steps of "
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
            rec.update({"cost": r.objective, "bound": r.bound, "gap": r.gap,
                        "steps": int(pm.planning.horizon), "dt": float(pm.planning.dt),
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
        """Plan ``items`` from ``start`` (:meth:`~mission_server.flight.mission_planner.MissionPlanner.plan`)."""
        return self._planner.plan(items, home, key, start, t0=t0, done=done)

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
        from encoders.encoding.problem import EncoderOptions
        from mission_server.planning.receding import RecedingHorizonPlanner, RecedingSettings
        from mission_server.planning.verification import always_avoided_windows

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
                        self._replans.done(rj, leg, rec, pm, model, late, errors)
                        rj = None
                    else:
                        self._replans.overdue(rj, rec, late)
                # -- moving obstacles and traffic
                if job is not None:
                    overdue = now >= t_start + (job.ks - 0.1) * dt and job.thread.is_alive()
                    if overdue:  # not ready when needed: as late (a dodge stops), the thread is left
                        job.error = job.error or f"not ready by {job.ks * dt:g} s"
                        self._rest_stuck = job.thread
                    if overdue or not job.thread.is_alive():
                        hold = self._flight_traffic.rest_job_done(job, leg, rec, pm, pic, moving, hold, k_rec, now,
                                                                  t_start, planner_for)
                        job = None
                        continue
                elif on_time and hold is None and (recheck or version != leg.version):
                    recheck = False
                    job, hold = self._flight_traffic.obstacles_changed(leg, rec, pm, pic, moving, version, k_rec, now,
                                                                       t_start, planner_for)
                    continue
                elif on_time and hold is not None:
                    if now - hold["t"] > s.traffic_hold_timeout:
                        raise _Abort(f"traffic: no safe plan for {s.traffic_hold_timeout:g} s of holding")
                    stuck = self._rest_stuck is not None and self._rest_stuck.is_alive()
                    if k_rec >= hold["retry"] and not stuck:
                        job = self._flight_traffic.hold_job(leg, rec, pm, pic, hold, k_rec, now, t_start)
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
                        rj = self._replans.start(planner, leg, rec, model, aerial, k_rec, due, budget, t_start)
                    continue
                # -- sleep until the next sample (or a short while)
                wait = ((k_rec + 1) * dt + t_start - now) / max(tel.speedup, 1e-3)
                self._stop.wait(min(max(wait, 0.002), 0.02))
        finally:
            if rj is not None and rj.thread.is_alive():  # no new replan until it returns
                self._replan_stuck = rj.thread
        rec.plan_positions = leg.states[:, pos_idx].copy()
        rec.truth = leg.truth

    # ------------------------------------------------------------------ end of a cycle
    def _cycle_clearance(self, rec: FlightRecord) -> tuple[float, str | None]:
        """Smallest clearance of the cycle to the obstacles the spec avoids (static, moving;
        flown samples, LOCAL_POSITION_NED and between them) and to the traffic."""
        from mission_server.planning.verification import always_avoided_windows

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
