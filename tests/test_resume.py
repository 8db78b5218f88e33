"""Resuming a cycle after the server was killed (the manager's part).

Processes on 127.0.0.1 with free ports, every wait bounded, every process stopped at the end:
the stub vehicle (``python -m sitl_stubs.vehicle``), the server with its manager
(``python -m mission_server serve --state-dir D --resurvey 2 ...``) and a pymavlink ground
station. The ground station uploads a two-task mission and starts it; once the first task is
done the server gets SIGKILL (no clean-up of any kind). Without setpoints the stub falls back
to HOLD in the air, armed. The server is started again on the same state directory: it must
report the same plans on download, resume the cut cycle with the task not yet done (STATUSTEXT
``resuming cycle 1/2 after restart: tasks done T1``, or T2: whichever the plan did first),
re-enter OFFBOARD, finish the cycle and the loop (cycle 2), land, and leave a JSON record per
cycle and no progress behind.

In-process (the stub in a thread, a server on a state directory): progress found with the
vehicle on the ground is dropped, not acted on; an unreadable progress file is reported with
its name and kept.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from mission_server.flight.cycles import make_progress
from mission_server.flight.manager import MissionManager
from mission_server.flight.settings import ManagerSettings
from mission_server.mavlink.server import MissionServer
from mission_server.mavlink.server_config import ServerConfig
from mission_server.mavlink.state_store import StateStore
from mission_server.missions.items import MissionResult
from tests.durability_rig import ServeProcess, download, same_items, upload
from tests.loopback import HOME, Gcs, free_udp_port, quick_flight
from tests.resurvey_rig import (
    StubProcess,
    offboard_shown,
    probe_heartbeat,
    px4_main_mode,
    task_mission,
    texts,
    vehicle_heartbeats,
    wait_text,
)

SPEEDUP = 3.0


class _StoreRig:
    """The stub vehicle (thread) and a server on a state directory holding ``progress``, with
    a manager attached only then (it reads the progress when it starts)."""

    def __init__(self, state: Path, progress: dict | None, raw: bytes | None = None) -> None:
        from sitl_stubs import StubVehicle

        store = StateStore(state)
        if progress is not None:
            store.save_progress(progress)
        if raw is not None:
            store.progress_path.write_bytes(raw)
        vp, gp = free_udp_port(), free_udp_port()
        self.stub = StubVehicle("quadrotor", f"udpin:127.0.0.1:{vp}", HOME, 2.0).start()
        self.server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}",
                                                 state_dir=str(state), tlog="none")).start()
        assert self.server.state_store is not None
        self.gcs = Gcs(gp)
        self.manager = MissionManager(self.server, ManagerSettings(**quick_flight(), resume_wait=10)).attach().start()

    def close(self) -> None:
        self.gcs.close()
        self.manager.stop()
        self.server.stop()
        self.stub.stop()


def _progress(**kw):
    base = dict(phase="cycle", cycle=1, cycles=2, plan_key=[1, 0, 0], home=HOME, tasks_done={"T1": (1, 6.0)},
                cycle_wall_start=time.time(), vehicle_epoch=None, altitude=1.0)
    base.update(kw)
    return make_progress(**base)


def test_progress_with_the_vehicle_on_the_ground_is_dropped(tmp_path):
    rig = _StoreRig(tmp_path / "state", _progress())
    try:
        deadline = time.monotonic() + 20
        while rig.manager.resumed_at is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rig.manager.resumed_at is not None, rig.manager.events
        assert "progress of cycle 1 found, but the vehicle is not flying: not resuming" in rig.manager.events
        assert rig.server.state_store.load_progress() is None
        time.sleep(0.5)
        assert not rig.stub.armed and rig.manager.state != "flying"
    finally:
        rig.close()


def test_an_unreadable_progress_file_is_reported_with_its_name(tmp_path):
    rig = _StoreRig(tmp_path / "state", None, raw=b"{not json")
    try:
        msg = next((e for e in rig.manager.events if e.startswith("cannot resume")), None)
        assert msg is not None and "progress.json" in msg, rig.manager.events
        assert rig.server.state_store.progress_path.exists()  # kept for the operator to look at
    finally:
        rig.close()


def _wait_heartbeat(gcs: Gcs, pred, timeout: float, start: int = 0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for i, hb in vehicle_heartbeats(list(gcs.msgs)):
            if i >= start and pred(hb):
                return i, hb
        time.sleep(0.05)
    return -1, None


@pytest.mark.slow
def test_sigkill_mid_cycle_then_restart_resumes_the_cycle_and_finishes_the_loop(tmp_path):
    vp, gp = free_udp_port(), free_udp_port()
    state = tmp_path / "state"
    cfg = tmp_path / "serve.yaml"
    cfg.write_text("mission_spec:\n  dt: 1.0\nmission_manager:\n  preplan_delay: 0.2\n  time_limit: 20\n")
    args = ["--vehicle", f"udpout:127.0.0.1:{vp}", "--gcs", f"udpin:127.0.0.1:{gp}", "--state-dir", str(state),
            "--resurvey", "2", "--config", str(cfg), "--log-level", "INFO"]
    stub = StubProcess(vp, SPEEDUP, tmp_path / "stub.log")
    servers: list[ServeProcess] = []
    gcs = None
    try:
        assert stub.wait_ready(30), stub.output()
        servers.append(ServeProcess(args, tmp_path / "serve1.log"))
        gcs = Gcs(gp)
        assert _wait_heartbeat(gcs, lambda hb: True, 60)[1] is not None, servers[0].output()
        mission = task_mission([(2.0, 0.0), (2.0, 3.0)])
        result, opaque = upload(gcs, mission)
        assert result == MissionResult.ACCEPTED
        assert wait_text(gcs, lambda t: t.startswith("plan found"), 60)[1], (texts(gcs), servers[0].output())
        gcs.command(300, 0, 0)
        i, text = wait_text(gcs, lambda t: t.startswith("task T"), 90)  # the first task the plan does
        assert i >= 0, (texts(gcs), servers[0].output()[-3000:])
        first = text.split()[1]
        second = {"T1": "T2", "T2": "T1"}[first]
        servers[0].kill()
        assert not any(t.startswith(f"task {second}") for t in texts(gcs))  # cut in the middle of cycle 1
        t_kill = time.monotonic()
        # no setpoints: the stub's offboard failsafe holds it in the air, armed, out of OFFBOARD;
        # asked directly (no server runs), before a restarted server can decide on what it finds
        held = probe_heartbeat(vp, lambda hb: hb.base_mode & 128 and px4_main_mode(hb) != 6, 20)
        assert held is not None, stub.output()[-3000:]
        n = len(gcs.msgs)
        servers.append(ServeProcess(args, tmp_path / "serve2.log"))
        t_restart = time.monotonic()
        j, text = wait_text(gcs, lambda t: t.startswith("resuming cycle"), 60, n)
        assert j >= 0, (texts(gcs)[-10:], servers[1].output()[-3000:])
        t_resume = time.monotonic()
        _, hb = _wait_heartbeat(gcs, lambda hb: True, 10, n)
        assert hb is not None and hb.base_mode & 128, hb  # the vehicle kept flying, armed
        # what the restarted server found: the failsafe hold seen by the probe above; the vehicle
        # heartbeats relayed to the ground station before the resume decision (none when the
        # resume came before the next 1 Hz heartbeat) say the same
        before = [h for i, h in vehicle_heartbeats(list(gcs.msgs)) if n <= i < j]
        assert all(h.base_mode & 128 and not offboard_shown(h) for h in before), before
        assert text == f"resuming cycle 1/2 after restart: tasks done {first}", text
        k, _ = _wait_heartbeat(gcs, lambda hb: offboard_shown(hb) and hb.base_mode & 128, 60, j)
        assert k >= 0, servers[1].output()[-3000:]
        t_offboard = time.monotonic()
        # nothing lost: the same plan on download, from the restarted server
        items, got_id = download(gcs, 0)
        assert same_items(items, mission) and got_id == opaque
        # the cut cycle is finished (T2 only), then cycle 2, then the landing
        assert wait_text(gcs, lambda t: t.startswith(f"task {second} "), 90, j)[1], texts(gcs)[-10:]
        assert wait_text(gcs, lambda t: t.startswith("cycle 1/2 complete: spec satisfied"), 90, j)[1], \
            texts(gcs)[-10:]
        m, _ = wait_text(gcs, lambda t: t.startswith("mission complete: 2 cycles, 2 satisfied"), 120, j)
        assert m >= 0, (texts(gcs)[-12:], servers[1].output()[-3000:])
        assert _wait_heartbeat(gcs, lambda hb: not hb.base_mode & 128, 60, m)[1] is not None  # landed, disarmed
        assert servers[1].interrupt(20) == 0
        store = StateStore(state)
        recs = store.records("cycle")
        assert [r["cycle"] for r in recs] == [1, 2], recs
        assert recs[0]["resumed"] and recs[0]["tasks_before_restart"] == [first] and recs[0]["satisfied"]
        assert set(recs[0]["tasks_done"]) == {"T1", "T2"}
        assert not recs[1]["resumed"] and recs[1]["satisfied"] and set(recs[1]["tasks_done"]) == {"T1", "T2"}
        assert store.load_progress() is None
        print(f"restart to resume decision {t_resume - t_restart:.1f} s, to OFFBOARD again "
              f"{t_offboard - t_restart:.1f} s (kill to OFFBOARD {t_offboard - t_kill:.1f} s); "
              f"cycle 1 robustness {recs[0]['robustness_m']:.2f} m, cycle 2 {recs[1]['robustness_m']:.2f} m")
    finally:
        if gcs is not None:
            gcs.close()
        for s in servers:
            s.close()
        stub.close()
