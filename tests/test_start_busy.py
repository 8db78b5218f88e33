"""Starts that never look busy, and a ``serve`` that ends cleanly, on 127.0.0.1.

``python -m mission_server serve`` and ``python -m sitl_stubs.vehicle`` run as processes. The
mission manager's first plan is made slow on purpose (the whole MILP, no staged plan, a gap of
0: it plans for its whole time limit of several seconds), longer than the 3 s MAVSDK waits
after an IN_PROGRESS before it sends a command again. Checked: MAVSDK's example flow (upload,
then ``start_mission()`` at once: DO_SET_MODE AUTO.MISSION) succeeds, never BUSY, and the
mission flies; a pymavlink ground station that repeats MISSION_START while the manager plans
gets IN_PROGRESS each time (and every second by itself, with a growing progress) and one final
ACCEPTED; SIGTERM and SIGINT end ``serve`` with exit status 0 and no native abort, during
planning and in flight. Every wait is bounded.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.missions.items import MissionItem  # noqa: E402
from tests.loopback import HOME, deg, free_udp_port  # noqa: E402

mavlink = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[1]
NAN = float("nan")
SPEEDUP = 4.0
#: the slow first plan: the whole MILP for its whole time limit (wall seconds)
PLAN_TIME = 6.0
CONFIG = f"""\
mission_spec:
  dt: 1.0
mission_manager:
  first_plan: milp
  backend: highs
  gap: 0.0
  time_limit: {PLAN_TIME}
  margin: 0.2
  derate: 0.75
  replan_backend: scip
  window: 10
  preplan_delay: 30.0
"""
#: planning ahead (no start): the staged plan, then its improvement with SCIP for up to 20 s
PREPLAN_CONFIG = """\
mission_spec:
  dt: 1.0
mission_manager:
  backend: highs
  gap: 0.0
  time_limit: 30.0
  improve_time: 20.0
  margin: 0.2
  derate: 0.75
  replan_backend: scip
  window: 10
  preplan_delay: 0.3
"""
#: a start before any plan, with the staged plan's improvement allowed 20 s: not waited for
FAST_START_CONFIG = PREPLAN_CONFIG.replace("preplan_delay: 0.3", "preplan_delay: 30.0")


class Processes:
    """The stub vehicle and ``serve`` (its stderr in a file), stopped by :meth:`close`."""

    def __init__(self, tmp: Path, config: str = CONFIG) -> None:
        self.vport, self.gport = free_udp_port(), free_udp_port()
        cfg = tmp / "serve.yaml"
        cfg.write_text(config)
        self.state_dir = tmp / "state"
        self.err_path = tmp / "serve.err"
        self.stub = subprocess.Popen(
            [sys.executable, "-m", "sitl_stubs.vehicle", "--model", "quadrotor", "--mavlink",
             f"udpin:127.0.0.1:{self.vport}", "--home", ",".join(map(str, HOME)), "--speedup", str(SPEEDUP)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open(self.err_path, "wb") as err:
            self.serve = subprocess.Popen(
                [sys.executable, "-m", "mission_server", "serve", "--vehicle", f"udpout:127.0.0.1:{self.vport}",
                 "--gcs", f"udpin:127.0.0.1:{self.gport}", "--config", str(cfg), "--state-dir",
                 str(self.state_dir), "--tlog", "none", "--duration", "120"],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def close(self) -> None:
        for proc in (self.serve, self.stub):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(8)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


@pytest.fixture
def procs(tmp_path):
    p = Processes(tmp_path)
    yield p
    p.close()


class Gcs:
    """A pymavlink ground station (system 250) on ``serve``'s GCS port."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250,
                                               source_component=190)
        self.acks: list = []
        self.texts: list[str] = []
        deadline = time.monotonic() + 20
        seen: set[str] = set()
        while time.monotonic() < deadline:  # the server learns our address; the vehicle's position and
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # home are known (a start without a home is DENIED)
            m = self.recv(["GLOBAL_POSITION_INT", "HOME_POSITION"], 0.3)
            if m is not None:
                seen.add(m.get_type())
            if seen == {"GLOBAL_POSITION_INT", "HOME_POSITION"}:
                return
        raise AssertionError(f"from the vehicle, relayed by the server: only {sorted(seen)}")

    def recv(self, kinds, timeout: float, pred=None):
        kinds = {kinds} if isinstance(kinds, str) else set(kinds)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=min(0.05, max(0.0, deadline - time.monotonic())))
            if m is None:
                continue
            kind = m.get_type()
            if kind == "COMMAND_ACK" and m.target_system in (0, 250):
                self.acks.append((time.monotonic(), m))
            elif kind == "STATUSTEXT":
                self.texts.append(m.text)
            if kind in kinds and (pred is None or pred(m)):
                return m
        return None

    def upload(self, items) -> None:
        self.conn.mav.mission_count_send(1, 1, len(items), 0)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            m = self.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], deadline - time.monotonic())
            if m is None:
                break
            if m.get_type() == "MISSION_ACK":
                assert m.type == mavlink.MAV_MISSION_ACCEPTED, m
                return
            it = items[m.seq]
            self.conn.mav.mission_item_int_send(1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue,
                                                it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)
        raise AssertionError("upload got no MISSION_ACK")

    def mission_start(self) -> None:
        self.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)

    def start_acks(self) -> list:
        return [(t, m) for t, m in self.acks if m.command == mavlink.MAV_CMD_MISSION_START]

    def close(self) -> None:
        self.conn.close()


def mission() -> list[MissionItem]:
    """Take-off, three loiter tasks a few metres from home, return: the whole MILP takes its
    whole time limit, its plan (about 45 steps of 1 s) flies in about 12 wall seconds."""
    hx, hy = deg(0.0, 0.0)
    items = [MissionItem(0, 6, mavlink.MAV_CMD_NAV_TAKEOFF, param4=NAN, x=hx, y=hy, z=1.0)]
    for seq, (x, y) in enumerate([(6.0, 4.0), (-5.0, 6.0), (4.0, -6.0)], start=1):
        tx, ty = deg(x, y)
        items.append(MissionItem(seq, 6, mavlink.MAV_CMD_NAV_LOITER_TIME, param1=2.0, param3=0.75, param4=NAN,
                                 x=tx, y=ty, z=1.0))
    items.append(MissionItem(len(items), 2, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH))
    return items


def wait_for(pred, timeout: float, step: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def assert_clean_exit(procs: Processes, sig: int) -> None:
    procs.serve.send_signal(sig)
    code = procs.serve.wait(15)
    err = procs.stderr()
    assert code == 0, err[-3000:]
    assert "terminate called" not in err and "Segmentation" not in err and "Traceback" not in err, err[-3000:]


# --------------------------------------------------------------------------- tests


@pytest.mark.slow
def test_repeated_mission_start_while_planning_is_the_same_request(procs):
    gcs = Gcs(procs.gport)
    try:
        gcs.upload(mission())
        t0 = time.monotonic()
        gcs.mission_start()
        first = gcs.recv("COMMAND_ACK", 3, lambda m: m.command == mavlink.MAV_CMD_MISSION_START)
        assert first is not None and first.result == mavlink.MAV_RESULT_IN_PROGRESS, (first, gcs.texts)
        repeats = 0
        final = None
        while final is None and time.monotonic() - t0 < PLAN_TIME + 20:
            if time.monotonic() - t0 > 1.5 * (repeats + 1):  # as a client that gave up waiting would
                gcs.mission_start()
                repeats += 1
            m = gcs.recv("COMMAND_ACK", 0.2, lambda m: m.command == mavlink.MAV_CMD_MISSION_START)
            if m is not None and m.result != mavlink.MAV_RESULT_IN_PROGRESS:
                final = m
        assert final is not None and final.result == mavlink.MAV_RESULT_ACCEPTED, (final, gcs.texts)
        assert repeats >= 3  # the planning took long enough for the repeats to count
        acks = gcs.start_acks()
        assert [m.result for _, m in acks[:-1]] == [mavlink.MAV_RESULT_IN_PROGRESS] * (len(acks) - 1), acks
        # one answer per repeat and one every second by itself, with a progress that grows
        assert len(acks) - 1 >= repeats + 1 + int(PLAN_TIME) - 2, acks
        progress = [m.progress for _, m in acks[:-1] if m.progress != 0]
        assert progress and all(0 < p <= 99 for p in progress) and progress == sorted(progress), progress
        assert not any("refused" in t for t in gcs.texts), gcs.texts
        # nothing but the final answer after it
        gcs.recv("COMMAND_ACK", 2.0, lambda m: False)
        assert gcs.start_acks()[-1][1].result == mavlink.MAV_RESULT_ACCEPTED
        assert len(gcs.start_acks()) == len(acks)
        # it flies: SIGTERM in flight ends serve cleanly, the progress kept for a restart
        assert gcs.recv("STATUSTEXT", 30, lambda m: "OFFBOARD" in m.text or "reached" in m.text.lower()
                        or "task" in m.text.lower()) is not None, gcs.texts
        assert_clean_exit(procs, signal.SIGTERM)
        assert (procs.state_dir / "progress.json").exists(), sorted(p.name for p in procs.state_dir.rglob("*"))
    finally:
        gcs.close()


def test_a_waiting_start_flies_the_staged_plan_without_its_improvement(tmp_path):
    """The start waits for the planning: the verified staged plan is flown within a few
    seconds (the receding horizon improves it in flight), not after 20 s of improvement."""
    procs = Processes(tmp_path, FAST_START_CONFIG)
    try:
        gcs = Gcs(procs.gport)
        try:
            gcs.upload(mission())
            t0 = time.monotonic()
            gcs.mission_start()
            final = gcs.recv("COMMAND_ACK", 15, lambda m: m.command == mavlink.MAV_CMD_MISSION_START
                             and m.result != mavlink.MAV_RESULT_IN_PROGRESS)
            assert final is not None and final.result == mavlink.MAV_RESULT_ACCEPTED, (final, gcs.texts)
            assert time.monotonic() - t0 < 5.0
            assert gcs.recv("STATUSTEXT", 10, lambda m: m.text.startswith("mission start: 3 tasks")) is not None, \
                gcs.texts
            assert_clean_exit(procs, signal.SIGTERM)  # while it takes off
        finally:
            gcs.close()
    finally:
        procs.close()


@pytest.mark.slow
def test_mavsdk_start_at_once_is_never_busy_and_flies(procs):
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.mission_raw import MissionItem as RawItem  # noqa: PLC0415 - optional package
    from mavsdk.plugins.mission_raw import MissionRaw, MissionRawResult  # noqa: PLC0415 - as above

    items = [RawItem(it.seq, it.frame, it.command, int(it.seq == 0), 1, it.param1, it.param2, it.param3,
                     it.param4, it.x, it.y, it.z, 0) for it in mission()]
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    try:
        sdk.add_any_connection(f"udpout://127.0.0.1:{procs.gport}")
        system = sdk.first_autopilot(15.0)
        assert system is not None
        raw = MissionRaw(system)
        assert pool.submit(raw.upload_mission, items).result(timeout=15) == MissionRawResult.SUCCESS
        t0 = time.monotonic()
        result = pool.submit(raw.start_mission).result(timeout=PLAN_TIME + 30)
        took = time.monotonic() - t0
        assert result == MissionRawResult.SUCCESS, result
        assert took < PLAN_TIME / 2  # the mode change is taken at once, the planning goes on
        # the flight's cycle record (the state store) says it flew to the end, the spec satisfied
        records = procs.state_dir / "records"
        assert wait_for(lambda: any(records.glob("cycle-*.json")), PLAN_TIME + 50, 0.5), procs.stderr()[-2000:]
        record = json.loads(next(records.glob("cycle-*.json")).read_text())
        record = record.get("record", record)
        assert record["outcome"] == "complete" and record["satisfied"], record
        assert procs.serve.poll() is None
    finally:
        pool.shutdown(wait=False)
        sdk.destroy()


@pytest.mark.slow
def test_sigterm_and_sigint_during_planning_end_serve_cleanly(tmp_path):
    """SIGTERM while the manager plans ahead (the staged plan's improvement, SCIP, 20 s) and
    SIGINT while a start waits for its planning (HiGHS): both exit 0 within a few seconds, no
    native abort, the accepted plan still on disk."""
    for sig, config, start in ((signal.SIGTERM, PREPLAN_CONFIG, False), (signal.SIGINT, CONFIG, True)):
        where = tmp_path / signal.Signals(sig).name
        where.mkdir()
        procs = Processes(where, config)
        try:
            gcs = Gcs(procs.gport)
            try:
                gcs.upload(mission())
                if start:
                    gcs.mission_start()
                    assert gcs.recv("COMMAND_ACK", 5, lambda m: m.command == mavlink.MAV_CMD_MISSION_START)
                    time.sleep(2.0)  # inside the solver
                    assert gcs.start_acks()[-1][1].result == mavlink.MAV_RESULT_IN_PROGRESS
                else:  # planning ahead: the staged plan found, its improvement under way
                    assert wait_for(lambda: "staged first plan: found" in procs.stderr(), 15), procs.stderr()
                    time.sleep(6.0)  # past the task bound (5 s at most), inside SCIP
                    assert "plan found" not in procs.stderr()
                t0 = time.monotonic()
                assert_clean_exit(procs, sig)
                assert time.monotonic() - t0 < 8.0
                assert (procs.state_dir / "plans" / "mission.json").exists()  # the accepted plan kept
            finally:
                gcs.close()
        finally:
            procs.close()
