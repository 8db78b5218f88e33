"""The mission server: a MAVLink relay between the vehicle and the ground station that
answers the mission protocol itself.

::

    python -m mission_server serve --vehicle udpout:127.0.0.1:14560 \\
                                   --gcs udpout:127.0.0.1:14550 [--config server.yaml]

The default ground-station link, ``udpout:127.0.0.1:14550``, speaks first to
QGroundControl's default UDP port on this machine (QGroundControl listens there and talks to
no one first); QGroundControl answers to the server's socket, which the link then hears. A
ground station on another machine: ``--gcs udpout:ITS_ADDRESS:14550``; one that connects to
the server instead (MAVSDK ``udpout://``, MAVProxy ``--master``): ``--gcs udpin:0.0.0.0:14550``.

Towards the ground station the server stands in for the autopilot:

* every message of the vehicle is relayed unchanged (heartbeats, telemetry, command acks),
  except the mission protocol messages, MISSION_CURRENT and MISSION_ITEM_REACHED (the
  server owns those) and AUTOPILOT_VERSION, whose capabilities get MISSION_INT,
  MISSION_FENCE, MISSION_RALLY and MAVLINK2 added (MAVSDK refuses mission transfers
  without MISSION_INT);
* mission protocol messages addressed to the vehicle (target_system = the vehicle's id,
  target_component 1, 0 or 190) are answered by :class:`~mission_server.mavlink.protocol.
  MissionProtocol` with the vehicle's autopilot ids as source (system id learned from the
  vehicle's heartbeat, default 1; component 1), as MAVSDK expects;
* MISSION_CURRENT (seq, total, mission_state, mission plan ids) is published at 1 Hz, and
  at once when the current item changes;
* commands for the mission manager are answered with COMMAND_ACK by the server:
  MAV_CMD_MISSION_START (300) -> ``on_mission_start(first, last)``;
  MAV_CMD_DO_SET_MODE (176) asking for the mission mode (PX4 AUTO.MISSION: custom main mode
  4, sub mode 4; ArduCopter's AUTO, custom mode 3, when the vehicle's HEARTBEAT says
  ArduPilot; or MAV_MODE_FLAG_AUTO_ENABLED without a custom mode) ->
  ``on_mission_mode(base_mode, custom_main_mode, custom_sub_mode)``;
  MAV_CMD_DO_SET_MISSION_CURRENT (224) and MAV_CMD_REQUEST_MESSAGE (512) for MISSION_CURRENT
  are answered directly; while the manager flies, a hold in place (MAV_CMD_DO_REPOSITION
  without a position, QGroundControl's Pause of PX4; or, for an ArduPilot vehicle, DO_SET_MODE
  or the SET_MODE message asking for BRAKE, QGroundControl's Pause of a copter) ->
  ``on_mission_pause()``. Other modes and commands go to the vehicle (a mode change away
  from the mission ends it).
* the SET_MODE *message* (QGroundControl's way for PX4) asking for AUTO.MISSION ->
  ``on_mission_mode_message(base_mode, main, sub)``, not relayed and not answered (the mode
  shows in the HEARTBEAT);
* the vehicle's HEARTBEAT is relayed with the mode ``on_heartbeat_mode`` says (the mission
  manager shows PX4's AUTO.MISSION or ArduCopter's AUTO while it flies the vehicle in OFFBOARD
  or GUIDED).
* everything else from the ground station goes to the vehicle unchanged.

Towards the vehicle the server is a companion computer (default ids 1/191): it sends its
own HEARTBEAT at 1 Hz (so that a vehicle listening with ``udpin`` learns its address).

Signing (``signing_key``, ``serve --signing-key FILE``; :mod:`mission_server.mavlink.signing`): the
ground-station link speaks MAVLink 2 signing. Everything sent to the ground station is
signed (relayed vehicle messages too); from it, only correctly signed messages with a fresh
timestamp are accepted, except unsigned HEARTBEAT / RADIO_STATUS / RADIO. Refused messages
(unsigned, badly signed, replayed) are dropped, never relayed, counted in
``server.signing.refusals()``, logged, and reported to the ground station by a STATUSTEXT
warning at most every 5 s.
SETUP_SIGNING from a ground station is never relayed (signing on or off), as the spec asks.

State directory (``state_dir``, ``serve --state-dir DIR``; :mod:`mission_server.mavlink.state_store`):
every accepted mission, fence and rally plan, and every clear, is written there atomically
BEFORE the final MISSION_ACK ACCEPTED (the file is prepared and synced before the mission
manager's ``on_plan_changed`` hook is asked, renamed into place after it agreed); when it
cannot be written the upload gets MISSION_ACK ERROR with a STATUSTEXT saying why, and the old
plan stays, in memory and on disk. A server started on the directory serves the stored plans
at once (download and MISSION_CURRENT plan ids: the same items, so the same opaque ids). The
directory is locked: a second server on it is refused. ``server.state_store`` is the
:class:`~mission_server.mavlink.state_store.StateStore` (None without a state directory), where the
mission manager keeps its progress and JSON records. The telemetry log (``tlog``, ``serve
--tlog FILE``, default ``DIR/logs/<UTC time>.tlog`` with a state directory;
:mod:`mission_server.mavlink.tlog`) holds every packet received and sent on both links.

Why one module of this size: it is the relay's one loop, and every part of it (routing, the
commands it answers, the heartbeat it rewrites, MISSION_CURRENT) reads the same two links and
the same vehicle ids. The jobs that stand alone already live beside it: the protocol state
machine (:mod:`~mission_server.mavlink.protocol`), its settings
(:mod:`~mission_server.mavlink.server_config`), persistence, signing and the mode tables.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mission_server.mavlink.autopilot_modes import (
    COPTER_AUTO,
    COPTER_BRAKE,
    PX4_MAIN_AUTO,
    PX4_SUB_AUTO_MISSION,
    px4_custom_mode,
    px4_modes_of,
)
from mission_server.mavlink.links import (
    MISSION_PROTOCOL_TYPES,
    LinkError,
    MavlinkLink,
    encode,
    mavlink,
    wait_readable,
)
from mission_server.mavlink.protocol import MissionProtocol, PlanChangedHook, PlanRejected, SetCurrentHook
from mission_server.mavlink.server_config import ServerConfig
from mission_server.mavlink.signing import SigningPolicy
from mission_server.mavlink.state_store import StateStore, StateStoreError, utc_stamp
from mission_server.mavlink.tlog import LINK_GCS, LINK_VEHICLE, TlogError, TlogWriter
from mission_server.missions.items import MissionItem, MissionResult, MissionType, plan_crc32, validate_plan

log = logging.getLogger(__name__)

__all__ = ["MissionServer"]

#: AUTOPILOT_VERSION.capabilities bits the server adds: it answers the mission protocol itself
MISSION_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                        | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)

_OWN_VEHICLE_SIDE = MISSION_PROTOCOL_TYPES | {"MISSION_CURRENT", "MISSION_ITEM_REACHED"}

#: HEARTBEAT.base_mode of PX4 in an AUTO mode (the armed flag is the vehicle's)
_PX4_AUTO_BASE_MODE = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
                       | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
_INT32_MAX = 2**31 - 1

MissionStartHook = Callable[[int, int], "int | None"]
MissionModeHook = Callable[[int, int, int], "int | None"]
MissionPauseHook = Callable[[], "int | None"]
HeartbeatModeHook = Callable[[int, int], "tuple[int, int] | None"]
VehicleMessageHook = Callable[[Any], None]
"""Observer of received messages (vehicle side or ground station side)."""


class MissionServer:
    """The relay + mission protocol server, run in a background thread.

    With ``config.state_dir`` the constructor opens the state directory and installs its plans
    (StateStoreError when it cannot, e.g. a corrupt plan file), and :meth:`start` locks it and
    opens the telemetry log (StateStoreError, TlogError).

    Hooks (all optional, all called from the server thread; keep them short):

    ``on_plan_changed(mission_type, items)``
        a complete valid plan (``()`` = cleared) is about to replace the current one; runs
        before the MISSION_ACK; raise :class:`~mission_server.mavlink.protocol.PlanRejected`
        to veto. With a state directory the new plan is already written (not yet in place)
        when the hook runs, and is put in place only when it agreed.
    ``on_set_current(seq)``
        the ground station set the current mission item; raise PlanRejected to refuse.
    ``on_mission_start(first, last)``
        MAV_CMD_MISSION_START; return a MAV_RESULT (None = ACCEPTED). Without the hook the
        command is answered UNSUPPORTED; with an empty mission DENIED.
    ``on_mission_mode(base_mode, custom_main_mode, custom_sub_mode)``
        the ground station asks for the mission mode (MAVSDK ``start_mission``); same
        return convention as ``on_mission_start``.
    ``on_vehicle_message(msg)``
        every message received from the vehicle (observer, e.g. telemetry for the manager).
    ``on_gcs_message(msg)``
        every message received from a ground station, before it is routed (observer, e.g.
        to notice a mode change away from the mission that is relayed to the vehicle).
    ``on_mission_mode_message(base_mode, custom_main_mode, custom_sub_mode)``
        the SET_MODE *message* asks for the mission mode (QGroundControl's Start Mission and
        Continue Mission for PX4, Continue Mission for ArduCopter: AUTO). Nothing is
        answered (the message has no acknowledgement: the mode shows in the HEARTBEAT); the
        message is not relayed.
    ``on_mission_pause()``
        a ground station asks the vehicle to hold where it is: MAV_CMD_DO_REPOSITION without
        a position (QGroundControl's Pause of PX4), or BRAKE for an ArduPilot vehicle
        (DO_SET_MODE or the SET_MODE message: QGroundControl's Pause of a copter). Return a
        MAV_RESULT when the server takes it (the COMMAND_ACK, none for the message; it is not
        relayed), None to relay it to the vehicle.
    ``on_heartbeat_mode(custom_main_mode, custom_sub_mode)``
        for each relayed HEARTBEAT of a PX4 or ArduPilot vehicle: the (main, sub) mode the
        ground station is to see instead (ArduPilot: the mode number, sub 0), or None for the
        vehicle's own.

    ``signing``: the :class:`~mission_server.mavlink.signing.SigningPolicy` of the ground-station
    link (loaded from ``config.signing_key`` by :meth:`start`; may be set before start), or
    None: no signing.
    """

    signing: SigningPolicy | None = None

    def __init__(
        self,
        config: ServerConfig | None = None,
        *,
        on_plan_changed: PlanChangedHook | None = None,
        on_set_current: SetCurrentHook | None = None,
        on_mission_start: MissionStartHook | None = None,
        on_mission_mode: MissionModeHook | None = None,
        on_vehicle_message: VehicleMessageHook | None = None,
        on_gcs_message: VehicleMessageHook | None = None,
        on_mission_mode_message: MissionModeHook | None = None,
        on_mission_pause: MissionPauseHook | None = None,
        on_heartbeat_mode: HeartbeatModeHook | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config or ServerConfig()
        self._plan_hook = on_plan_changed
        self.protocol = MissionProtocol(
            self.config.vehicle_system_id, self.config.vehicle_component_id,
            max_items=self.config.max_items,
            max_retries=self.config.mission_retries, retry_interval_s=float(self.config.mission_retry_interval_s),
            on_plan_changed=self._plan_changed, on_set_current=on_set_current,
        )
        self.state_store: StateStore | None = None
        """Plans, progress and records (None without ``config.state_dir``)."""
        self.tlog_path: Path | None = None
        """The telemetry log being written (set by :meth:`start`), or None."""
        self._tlog: TlogWriter | None = None
        if self.config.state_dir is not None:
            self.state_store = StateStore(self.config.state_dir)  # StateStoreError
            self._restore_plans()
        self.on_mission_start = on_mission_start
        self.on_mission_mode = on_mission_mode
        self.on_vehicle_message = on_vehicle_message
        self.on_gcs_message = on_gcs_message
        self.on_mission_mode_message = on_mission_mode_message
        self.on_mission_pause = on_mission_pause
        self.on_heartbeat_mode = on_heartbeat_mode
        self._clock = clock
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._vehicle: MavlinkLink | None = None
        self._gcs: MavlinkLink | None = None
        self._next_status = 0.0
        self._signing_dirty = False
        self._next_signing_save = 0.0
        self.vehicle_seen = threading.Event()
        self.vehicle_autopilot = -1  # HEARTBEAT.autopilot of the vehicle (MAV_AUTOPILOT_*), -1 before one
        """Set once a heartbeat of the vehicle's autopilot arrived."""

    # ------------------------------------------------------------------ hooks
    @property
    def on_plan_changed(self) -> PlanChangedHook | None:
        return self._plan_hook

    @on_plan_changed.setter
    def on_plan_changed(self, hook: PlanChangedHook | None) -> None:
        self._plan_hook = hook

    def _plan_changed(self, mission_type: MissionType, items: tuple[MissionItem, ...]) -> None:
        """The protocol's hook: store the plan (two phases around the user's hook)."""
        store = self.state_store
        pending = None
        if store is not None:
            try:
                pending = store.prepare_plan(mission_type, items, plan_crc32(items))
            except StateStoreError as exc:
                self._storage_failed(mission_type, exc)
                raise PlanRejected(MissionResult.ERROR, f"cannot store the plan: {exc}") from exc
        try:
            if self._plan_hook is not None:
                self._plan_hook(mission_type, items)
        except BaseException:
            if pending is not None:
                pending.abort()
            raise
        if pending is None:
            return
        try:
            pending.commit()
        except StateStoreError as exc:
            self._storage_failed(mission_type, exc)
            if self._plan_hook is not None:  # it agreed to a change that does not happen
                try:
                    self._plan_hook(mission_type, self.protocol.plan(mission_type))
                except Exception:
                    log.exception("on_plan_changed hook failed while the old plan was restored")
            raise PlanRejected(MissionResult.ERROR, f"cannot store the plan: {exc}") from exc

    def _storage_failed(self, mission_type: int, exc: StateStoreError) -> None:
        name = MissionType(int(mission_type)).name.lower()
        log.error("%s plan refused: %s", name, exc)
        why = str(exc.__cause__.strerror) if isinstance(exc.__cause__, OSError) \
            and exc.__cause__.strerror else exc.reason
        self._to_gcs([mavlink.MAVLink_statustext_message(
            mavlink.MAV_SEVERITY_ERROR, f"{name} not saved: {why}"[:50].encode("ascii", "replace"))])

    def _restore_plans(self) -> None:
        """Install the plans of the state directory (StateStoreError when one is unreadable)."""
        assert self.state_store is not None
        plans = self.state_store.load_plans()
        for t, (items, stored_id) in sorted(plans.items()):
            served = self.protocol.set_plan(t, items)
            if served != stored_id:
                log.warning("%s: stored opaque_id %08x does not match its items (edited?); "
                            "serving it as %08x", self.state_store.plan_path(t), stored_id, served)
        if plans:
            log.info("restored from %s: %s", self.state_store.directory,
                     ", ".join(f"{MissionType(t).name.lower()} ({len(p[0])} items)"
                               for t, p in sorted(plans.items())))

    @property
    def on_set_current(self) -> SetCurrentHook | None:
        return self.protocol.on_set_current

    @on_set_current.setter
    def on_set_current(self, hook: SetCurrentHook | None) -> None:
        self.protocol.on_set_current = hook

    # ------------------------------------------------------------------ life cycle
    def start(self) -> MissionServer:
        """Open both links and start the server thread. Raises LinkError (and SigningError
        when ``config.signing_key`` cannot be read)."""
        if self._thread is not None:
            raise RuntimeError("MissionServer already started")
        if self.signing is None and self.config.signing_key is not None:
            self.signing = SigningPolicy.from_file(self.config.signing_key)  # SigningError
        if self.signing is not None:
            log.info("MAVLink 2 signing on the ground-station link (key %s)", self.signing.fingerprint)
        self._open_storage()  # StateStoreError (directory in use), TlogError
        try:
            self._vehicle = MavlinkLink(self.config.vehicle, self.config.server_system_id,
                                        self.config.server_component_id, name="vehicle")
        except LinkError:
            self._close_storage()
            raise
        try:
            self._gcs = MavlinkLink(self.config.gcs, self.config.vehicle_system_id,
                                    self.config.vehicle_component_id, name="gcs",
                                    signing=self.signing)
        except LinkError:
            self._vehicle.close()
            self._close_storage()
            raise
        self._restore_signing_streams()
        if self._tlog is not None:
            self._vehicle.on_packet = self._tlog.sink(LINK_VEHICLE)
            self._gcs.on_packet = self._tlog.sink(LINK_GCS)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mission-server", daemon=True)
        self._thread.start()
        log.info("mission server: vehicle %s, ground station %s", self.config.vehicle, self.config.gcs)
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread and close the links (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._save_signing_streams()
        for link in (self._vehicle, self._gcs):
            if link is not None:
                link.close()
        self._close_storage()

    def _open_storage(self) -> None:
        if self.state_store is not None:
            self.state_store.acquire_lock()
            log.info("state directory: %s", self.state_store.directory)
        path = self._tlog_target()
        if path is None:
            return
        try:
            self._tlog = TlogWriter(path, on_error=self._tlog_failed).start()
        except TlogError:
            if self.state_store is not None:
                self.state_store.release_lock()
            raise
        self.tlog_path = path

    def _close_storage(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self.state_store is not None:
            self.state_store.release_lock()

    def _tlog_target(self) -> Path | None:
        tlog = self.config.tlog
        if tlog == "none":
            return None
        if tlog is not None:
            return Path(tlog)
        if self.state_store is None:
            return None
        stamp = utc_stamp(millis=False)
        path = self.state_store.logs_dir / f"{stamp}.tlog"
        n = 1
        while path.exists():  # a restart within the same second
            path = self.state_store.logs_dir / f"{stamp}-{n}.tlog"
            n += 1
        return path

    def _tlog_failed(self, text: str) -> None:
        self.send_to_gcs(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING,
                                                            text[:50].encode("ascii", "replace")))

    def __enter__(self) -> MissionServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ thread-safe API
    @property
    def vehicle_system_id(self) -> int:
        return self.protocol.system_id

    def plan(self, mission_type: int) -> tuple[MissionItem, ...]:
        with self._lock:
            return self.protocol.plan(mission_type)

    def opaque_id(self, mission_type: int) -> int:
        with self._lock:
            return self.protocol.opaque_id(mission_type)

    def set_plan(self, mission_type: int, items: Any, *, notify: bool = False) -> int:
        """Install a plan directly; see MissionProtocol.set_plan (ItemError; with ``notify``
        PlanRejected). With a state directory the plan is stored first (StateStoreError, or
        PlanRejected with ``notify``: nothing changed)."""
        with self._lock:
            if self.state_store is None or notify:
                return self.protocol.set_plan(mission_type, items, notify=notify)
            t = MissionType(mission_type)
            items = tuple(items)
            validate_plan(items, t)
            self.state_store.save_plan(t, items, plan_crc32(items))
            return self.protocol.set_plan(t, items)

    def set_progress(self, seq: int | None = None, state: int | None = None,
                     mode: int | None = None) -> None:
        """Mission manager: report the current item / MISSION_STATE / mission mode. A change
        of the current item is announced with MISSION_CURRENT at once."""
        with self._lock:
            before = self.protocol.current_seq
            self.protocol.set_progress(seq, state, mode)
            if seq is not None and self.protocol.current_seq != before:
                self._to_gcs([self.protocol.mission_current_message()])

    def item_reached(self, seq: int) -> None:
        """Mission manager: announce MISSION_ITEM_REACHED(seq) to the ground station."""
        with self._lock:
            self._to_gcs([MissionProtocol.item_reached_message(seq)])

    def send_to_vehicle(self, msg: Any) -> None:
        """Send a message to the vehicle as the server (companion computer ids)."""
        with self._lock:
            if self._vehicle is not None:
                self._vehicle.send(msg)

    def send_to_gcs(self, msg: Any) -> None:
        """Send a message to the ground station as the vehicle's autopilot."""
        with self._lock:
            self._to_gcs([msg])

    # ------------------------------------------------------------------ loop
    def _run(self) -> None:
        assert self._vehicle is not None and self._gcs is not None
        links = (self._vehicle, self._gcs)
        while not self._stop.is_set():
            wait_readable(links, 0.01)
            try:
                self._step(self._clock())
            except Exception:  # the relay must keep running whatever arrives
                log.exception("mission server: step failed")

    def _step(self, now: float) -> None:
        assert self._vehicle is not None and self._gcs is not None
        with self._lock:
            for msg in self._vehicle.recv():
                self._guard(self._from_vehicle, msg)
            for msg in self._gcs.recv():
                self._guard(self._from_gcs, msg, now)
            self._signing_warning(now)
            if self._signing_dirty and now >= self._next_signing_save:
                self._next_signing_save = now + 1.0
                self._save_signing_streams()
            self._to_gcs(self.protocol.tick(now))
            if now >= self._next_status:
                self._next_status = now + 1.0 / float(self.config.status_rate_hz)
                self._to_gcs([self.protocol.mission_current_message()])
                self._vehicle.send(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE,
                    3))  # mavlink_version: 3 for MAVLink 2

    @staticmethod
    def _guard(fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:
            log.exception("mission server: cannot process %r", args[0])

    def _to_gcs(self, msgs: list[Any]) -> None:
        if not msgs or self._gcs is None:
            return
        source = (self.protocol.system_id, self.protocol.component_id)
        for m in msgs:
            self._gcs.send(m, source=source)

    def _from_vehicle(self, msg: Any) -> None:
        assert self._gcs is not None
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._learn_vehicle(msg)
        if self.on_vehicle_message is not None:
            try:
                self.on_vehicle_message(msg)
            except Exception:
                log.exception("on_vehicle_message hook failed")
        if kind in _OWN_VEHICLE_SIDE:
            return
        if kind == "AUTOPILOT_VERSION":
            msg.capabilities = int(msg.capabilities) | MISSION_CAPABILITIES
            self._gcs.send_raw(encode(msg, msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()))
            return
        if kind == "HEARTBEAT" and self._show_mode(msg):
            self._gcs.send_raw(encode(msg, msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()))
            return
        self._gcs.send_raw(bytes(msg.get_msgbuf()))

    def _show_mode(self, msg: Any) -> bool:
        """Rewrite an autopilot HEARTBEAT's mode as ``on_heartbeat_mode`` says (True when it
        did). PX4: custom_mode packs (main, sub); base_mode keeps the armed flag and says custom,
        auto, guided and stabilised, as PX4 does in its AUTO modes. ArduPilot: custom_mode is
        the mode number (sub 0); base_mode stays, as ArduCopter sets the same flags in GUIDED,
        AUTO and BRAKE."""
        hook = self.on_heartbeat_mode
        autopilot = int(msg.autopilot)
        if hook is None or autopilot not in (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA) \
                or msg.get_srcComponent() != self.protocol.component_id:
            return False
        px4 = autopilot == mavlink.MAV_AUTOPILOT_PX4
        try:
            shown = hook(*(px4_modes_of(int(msg.custom_mode)) if px4 else (int(msg.custom_mode), 0)))
        except Exception:
            log.exception("on_heartbeat_mode hook failed")
            return False
        if shown is None:
            return False
        if px4:
            msg.custom_mode = px4_custom_mode(*shown)
            msg.base_mode = (int(msg.base_mode) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) | _PX4_AUTO_BASE_MODE
        else:
            msg.custom_mode = int(shown[0])
        return True

    def _learn_vehicle(self, msg: Any) -> None:
        if (msg.get_srcComponent() != self.protocol.component_id
                or int(msg.autopilot) == mavlink.MAV_AUTOPILOT_INVALID or int(msg.type) == mavlink.MAV_TYPE_GCS):
            return
        sysid = int(msg.get_srcSystem())
        if sysid != self.protocol.system_id:
            log.info("vehicle system id is %d (was %d)", sysid, self.protocol.system_id)
            self.protocol.system_id = sysid
        self.vehicle_autopilot = int(msg.autopilot)
        self.vehicle_seen.set()

    def _from_gcs(self, msg: Any, now: float) -> None:
        assert self._vehicle is not None
        kind = msg.get_type()
        if not self._signing_admits(msg, now):
            return
        if self.on_gcs_message is not None:
            try:
                self.on_gcs_message(msg)
            except Exception:
                log.exception("on_gcs_message hook failed")
        if kind in MISSION_PROTOCOL_TYPES and self.protocol.accepts(msg):
            self._to_gcs(self.protocol.handle(msg, now))
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT") and self._command_for_us(msg):
            replies = self._handle_command(msg)
            if replies is not None:
                self._to_gcs(replies)
                return
        if kind == "SET_MODE" and int(msg.target_system) == self.protocol.system_id and self._handle_set_mode(msg):
            return
        self._vehicle.send_raw(bytes(msg.get_msgbuf()))

    def _handle_set_mode(self, msg: Any) -> bool:
        """The SET_MODE message asking for the mission mode: True when the server took it (the
        message has no acknowledgement; the mode shows in the HEARTBEAT), False to relay it
        (another mode, or no mission manager)."""
        base = int(msg.base_mode)
        if self.vehicle_autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            main, sub = int(msg.custom_mode), 0
        else:
            main, sub = px4_modes_of(int(msg.custom_mode))
        if _is_pause_mode(base, main, self.vehicle_autopilot):
            return self._pause() is not None  # not flying: the vehicle brakes itself
        if _is_mission_mode(base, main, sub, self.vehicle_autopilot):
            if not self.protocol.plan(MissionType.MISSION):
                self._to_gcs([mavlink.MAVLink_statustext_message(
                    mavlink.MAV_SEVERITY_WARNING, b"mission start refused: no mission uploaded")])
                return True
            if self.on_mission_mode_message is None:
                return False
            try:
                self.on_mission_mode_message(base, main, sub)
            except Exception:
                log.exception("on_mission_mode_message hook failed")
            return True
        return False

    def _pause(self) -> int | None:
        """``on_mission_pause()``: a MAV_RESULT when the server takes the hold, None to relay it."""
        if self.on_mission_pause is None:
            return None
        try:
            return self.on_mission_pause()
        except Exception:
            log.exception("on_mission_pause hook failed")
            return mavlink.MAV_RESULT_FAILED

    def _signing_admits(self, msg: Any, now: float) -> bool:
        """The signing gate of ground-station messages: False = drop it (see the module
        docstring)."""
        policy = self.signing
        if policy is None:
            if msg.get_type() == "SETUP_SIGNING":  # carries a key: never forwarded
                log.warning("SETUP_SIGNING from %d/%d not relayed to the vehicle",
                            msg.get_srcSystem(), msg.get_srcComponent())
                return False
            return True
        if not policy.admit(msg):
            return False
        if msg.get_signed():
            # a commanding message is acted on only once its timestamp is on disk (no replay
            # after a restart); telemetry-type ones at most once a second (_step)
            if policy.allows_unsigned(msg.get_type()):
                self._signing_dirty = True
            else:
                self._save_signing_streams()
        return True

    def _restore_signing_streams(self) -> None:
        signer = self._gcs.signer if self._gcs is not None else None
        if signer is None or self.state_store is None:
            return
        streams = self.state_store.load_signing_streams()  # StateStoreError: corrupt file
        signer.restore(streams)
        if streams:
            log.info("signing: %d stream timestamp(s) restored from the state directory", len(streams))

    def _save_signing_streams(self) -> None:
        signer = self._gcs.signer if self._gcs is not None else None
        self._signing_dirty = False
        if signer is None or self.state_store is None:
            return
        try:
            self.state_store.save_signing_streams(signer.streams())
        except Exception as exc:  # a full disk must not stop the relay
            log.warning("signing stream timestamps not saved: %s", exc)

    def _signing_warning(self, now: float) -> None:
        """The policy's refusal warning (log + STATUSTEXT WARNING), when one is due."""
        text = self.signing.take_warning(now) if self.signing is not None else None
        if text is not None:
            self._to_gcs([mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING,
                                                             text.encode("ascii", "replace"))])

    def _command_for_us(self, msg: Any) -> bool:
        return (int(msg.target_system) in (self.protocol.system_id, 0)
                and int(msg.target_component) in (self.protocol.component_id, 0))

    def _handle_command(self, msg: Any) -> list[Any] | None:
        """Replies for a command the server answers itself, or None to relay it."""
        cmd = int(msg.command)
        p1, p2, p3 = float(msg.param1), float(msg.param2), float(msg.param3)
        extra: list[Any] = []
        if cmd == mavlink.MAV_CMD_MISSION_START:
            result = self._call_manager(self.on_mission_start, _to_int(p1, 0), _to_int(p2, -1))
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            base, main, sub = _to_int(p1, 0), _to_int(p2, 0), _to_int(p3, 0)
            if _is_pause_mode(base, main, self.vehicle_autopilot):
                paused = self._pause()
                if paused is None:
                    return None
                result = paused
            elif not _is_mission_mode(base, main, sub, self.vehicle_autopilot):
                return None
            else:
                result = self._call_manager(self.on_mission_mode, base, main, sub)
        elif cmd == mavlink.MAV_CMD_DO_REPOSITION and _hold_in_place(msg):
            paused = self._pause()
            if paused is None:
                return None
            result = paused
        elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = _to_int(p1, -1)
            if seq < 0:
                seq = self.protocol.current_seq
            extra = self.protocol.request_set_current(seq)
            ok = bool(extra) and extra[0].get_type() == "MISSION_CURRENT"
            result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE and _to_int(p1, -1) == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            result = mavlink.MAV_RESULT_ACCEPTED
            extra = [self.protocol.mission_current_message()]
        else:
            return None
        ack = mavlink.MAVLink_command_ack_message(
            cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        return [ack, *extra]

    def _call_manager(self, hook: Callable[..., int | None] | None, *args: int) -> int:
        if not self.protocol.plan(MissionType.MISSION):
            return mavlink.MAV_RESULT_DENIED
        if hook is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        try:
            result = hook(*args)
        except Exception:
            log.exception("mission manager hook failed")
            return mavlink.MAV_RESULT_FAILED
        return mavlink.MAV_RESULT_ACCEPTED if result is None else int(result)


def _to_int(value: float, default: int) -> int:
    try:
        return int(value)
    except (ValueError, OverflowError):  # NaN / inf from the wire
        return default


def _hold_in_place(msg: Any) -> bool:
    """MAV_CMD_DO_REPOSITION that only holds where the vehicle is (QGroundControl's Pause): no
    position (latitude and longitude NaN in COMMAND_LONG, 0 or INT32_MAX in COMMAND_INT), no
    altitude and no yaw (NaN). A change of altitude or heading (QGroundControl's Change
    Altitude, Change Heading) is not a pause."""
    if msg.get_type() == "COMMAND_INT":
        return int(msg.x) in (0, _INT32_MAX) and int(msg.y) in (0, _INT32_MAX) \
            and math.isnan(float(msg.z)) and math.isnan(float(msg.param4))
    return all(math.isnan(float(getattr(msg, f"param{i}"))) for i in (4, 5, 6, 7))


def _is_pause_mode(base: int, main: int, autopilot: int) -> bool:
    """The mode asked for is ArduCopter's BRAKE (QGroundControl's pause of a copter)."""
    return (autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and bool(base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            and main == COPTER_BRAKE)


def _is_mission_mode(base: int, main: int, sub: int, autopilot: int) -> bool:
    """The mode asked for is the mission mode: ArduCopter's AUTO for an ArduPilot vehicle, else PX4's AUTO.MISSION."""
    if base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            return main == COPTER_AUTO
        return main == PX4_MAIN_AUTO and sub == PX4_SUB_AUTO_MISSION
    return bool(base & mavlink.MAV_MODE_FLAG_AUTO_ENABLED)
