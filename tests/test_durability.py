"""Durable plans: the state store (atomic files, corrupt files, numpy values, records,
progress, the lock), the server's storage of every accepted plan before its ACK, and a
``serve`` process killed with SIGKILL and restarted that serves the same plans."""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import os
import random
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mission_server.commands.serve import add_server_arguments, config_from_args, run_server
from mission_server.mavlink.links import extension_fields, mavlink
from mission_server.mavlink.protocol import PlanRejected
from mission_server.mavlink.server import MissionServer
from mission_server.mavlink.server_config import ConfigError, ServerConfig
from mission_server.mavlink.state_store import StateStore, StateStoreError, default_state_dir, to_jsonable
from mission_server.missions.items import MissionResult, MissionType, plan_crc32
from tests.durability_rig import (
    ROOT,
    HeartbeatVehicle,
    ServeProcess,
    download,
    rally_points,
    request_count,
    same_items,
    square_fence,
    survey_mission,
    upload,
    wait_new,
)
from tests.loopback import Gcs, free_udp_port

MISSION, FENCE, RALLY = 0, 1, 2


def tmp_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.rglob("*.tmp"))


# =========================================================================== the store


def test_plans_round_trip_with_nan_and_ids(tmp_path):
    store = StateStore(tmp_path / "s")
    for sub in ("plans", "records", "logs"):
        assert (tmp_path / "s" / sub).is_dir()
    assert store.load_plans() == {}
    plans = {MISSION: survey_mission(), FENCE: square_fence(), RALLY: rally_points()}
    for t, items in plans.items():
        store.save_plan(t, items, plan_crc32(items))
    loaded = StateStore(tmp_path / "s").load_plans()
    assert set(loaded) == {MISSION, FENCE, RALLY}
    for t, items in plans.items():
        got, opaque = loaded[t]
        assert same_items(got, items)
        assert math.isnan(got[0].param4) if t == MISSION else True
        assert opaque == plan_crc32(items) == plan_crc32(got)  # the same id after a restart
    text = (tmp_path / "s" / "plans" / "mission.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert '"param4": null' in text
    store.save_plan(RALLY, (), 0)  # a clear is stored too
    assert set(StateStore(tmp_path / "s").load_plans()) == {MISSION, FENCE}
    assert tmp_files(tmp_path) == []


def test_crash_between_write_and_rename_leaves_the_old_file(tmp_path, monkeypatch):
    store = StateStore(tmp_path)
    old = survey_mission(2)
    store.save_plan(MISSION, old, plan_crc32(old))
    before = (tmp_path / "plans" / "mission.json").read_bytes()

    class Crash(BaseException):
        """The process dies: nothing after this point runs, no clean-up."""

    def crash(*args):
        raise Crash()

    monkeypatch.setattr("mission_server.mavlink.state_store.os.replace", crash)
    new = survey_mission(6)
    with pytest.raises(Crash):
        store.save_plan(MISSION, new, plan_crc32(new))
    monkeypatch.undo()
    assert (tmp_path / "plans" / "mission.json").read_bytes() == before
    assert len(tmp_files(tmp_path)) == 1  # the new content, never renamed into place
    reopened = StateStore(tmp_path)
    items, opaque = reopened.load_plans()[MISSION]
    assert same_items(items, old) and opaque == plan_crc32(old)
    assert len(tmp_files(tmp_path)) == 1  # left alone until the directory is locked
    reopened.acquire_lock()
    reopened.close()
    assert tmp_files(tmp_path) == []  # the leftover is removed by the next server


def test_sigkill_during_writes_never_leaves_a_mixed_plan(tmp_path):
    """A child rewrites the plan in a loop, alternating two plans, and is SIGKILLed at a random
    moment: the file is always one of the two plans, whole."""
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from mission_server.missions.items import plan_crc32
        from mission_server.mavlink.state_store import StateStore
        from tests.durability_rig import survey_mission
        store = StateStore(sys.argv[1])
        plans = [survey_mission(2), survey_mission(60)]
        i = 0
        while True:
            p = plans[i % 2]
            store.save_plan(0, p, plan_crc32(p))
            i += 1
            if i == 2:
                print("running", flush=True)
    """)
    want = {plan_crc32(survey_mission(2)), plan_crc32(survey_mission(60))}
    rng = random.Random(5)
    for round_ in range(4):
        d = tmp_path / f"r{round_}"
        proc = subprocess.Popen([sys.executable, "-c", script, str(d)], stdout=subprocess.PIPE)
        try:
            assert proc.stdout.readline().strip() == b"running"
            time.sleep(rng.uniform(0.01, 0.2))
        finally:
            proc.kill()
            proc.wait(10)
            proc.stdout.close()
        items, opaque = StateStore(d).load_plans()[MISSION]
        assert opaque in want and plan_crc32(items) == opaque and len(items) in (4, 62)


@pytest.mark.parametrize("content, needle", [
    ('{"format": "mtl-mission-server/plan", "version": 1, "mission_t', "not valid JSON"),
    ('[1, 2]', "format"),
    ('{"format": "mtl-mission-server/plan", "version": 9, "mission_type": 0, "opaque_id": 1, '
     '"items": []}', "version 9"),
    ('{"format": "mtl-mission-server/plan", "version": 1, "mission_type": 1, "opaque_id": 1, '
     '"items": []}', "mission_type 1"),
    ('{"format": "mtl-mission-server/plan", "version": 1, "mission_type": 0, "opaque_id": 1, '
     '"items": [{"seq": 0, "frame": 6, "command": "16"}]}', "command = '16'"),
    ('{"format": "mtl-mission-server/plan", "version": 1, "mission_type": 0, "opaque_id": 1, '
     '"items": [{"seq": 0, "frame": 6, "command": 16, "current": 0, "autocontinue": 1, '
     '"param1": -5.0, "param2": 0, "param3": 0, "param4": null, "x": 1, "y": 1, "z": 5, '
     '"mission_type": 0}]}', "not valid"),
])
def test_a_corrupt_plan_file_is_an_error_naming_it(tmp_path, content, needle):
    store = StateStore(tmp_path)
    path = tmp_path / "plans" / "mission.json"
    path.write_text(content)
    with pytest.raises(StateStoreError) as err:
        store.load_plans()
    assert str(path) in str(err.value) and needle in str(err.value)
    assert err.value.path == path
    with pytest.raises(StateStoreError, match="mission.json"):  # the server refuses to start
        MissionServer(ServerConfig(state_dir=str(tmp_path)))


def test_a_failed_write_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    store = StateStore(tmp_path)
    old = rally_points()
    store.save_plan(RALLY, old, plan_crc32(old))

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("mission_server.mavlink.state_store.os.fsync", full)
    with pytest.raises(StateStoreError) as err:
        store.save_plan(RALLY, (), 0)
    assert "rally.json" in str(err.value) and "No space left" in str(err.value)
    with pytest.raises(StateStoreError, match="progress.json"):
        store.save_progress({"cycle": 1})
    monkeypatch.undo()
    assert tmp_files(tmp_path) == []
    assert same_items(StateStore(tmp_path).load_plans()[RALLY][0], old)
    with pytest.raises(ValueError, match="mission_type"):
        store.save_plan(7, (), 0)
    with pytest.raises(ValueError, match="opaque_id"):
        store.save_plan(MISSION, (), -1)
    with pytest.raises(TypeError, match="item 0"):
        store.save_plan(MISSION, [{"seq": 0}], 1)


def test_records_and_progress_with_numpy_values(tmp_path):
    store = StateStore(tmp_path)
    rec = {"cycle": np.int64(3), "cost": np.float32(1.5), "ok": np.bool_(True),
           "positions": np.array([[0.0, 1.0], [2.0, np.nan]]), "clearance": np.inf,
           "tasks": ("A", "B"), "type": MissionType.FENCE, "path": tmp_path / "x",
           "nested": {1: [np.float64(0.25)]}}
    p1 = store.write_record("plan", rec)
    p2 = store.write_record("cycle", {"n": 1})
    p3 = StateStore(tmp_path).write_record("plan", {"n": 2})  # numbering goes on after a restart
    assert p1.name.startswith("plan-") and p2.name.startswith("cycle-") and p1.suffix == ".json"
    assert [p.name for p in store.record_paths()] == [p1.name, p2.name, p3.name]
    first = store.records("plan")[0]
    assert first == {"cycle": 3, "cost": 1.5, "ok": True, "positions": [[0.0, 1.0], [2.0, None]],
                     "clearance": None, "tasks": ["A", "B"], "type": 1, "path": str(tmp_path / "x"),
                     "nested": {"1": [0.25]}}
    assert type(first["cycle"]) is int and type(first["ok"]) is bool
    assert [r.get("n") for r in store.records()] == [None, 1, 2]
    assert [r["n"] for r in store.records("cycle")] == [1]
    json.loads(p1.read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON {c}"))
    with pytest.raises(ValueError, match="record kind"):
        store.write_record("../evil", {})
    with pytest.raises(TypeError, match=r"record\['bad'\]\[0\].*object"):
        store.write_record("plan", {"bad": [object()]})
    with pytest.raises(TypeError, match="key"):
        to_jsonable({(1, 2): 3})

    assert store.load_progress() is None
    store.clear_progress()  # nothing to clear: no error
    store.save_progress({"cycle": np.int32(2), "done": {"A": np.float64(12.5)}, "t0": 1.7e9})
    assert StateStore(tmp_path).load_progress() == {"cycle": 2, "done": {"A": 12.5}, "t0": 1.7e9}
    store.clear_progress()
    assert store.load_progress() is None and not store.progress_path.exists()
    store.progress_path.write_text("{")
    with pytest.raises(StateStoreError, match="progress.json"):
        store.load_progress()
    assert tmp_files(tmp_path) == []


def test_one_server_per_state_directory(tmp_path):
    a, b = StateStore(tmp_path), StateStore(tmp_path)
    a.acquire_lock()
    try:
        with pytest.raises(StateStoreError, match=f"in use.*{os.getpid()}"):
            b.acquire_lock()
    finally:
        a.close()
    b.acquire_lock()
    b.close()


# =========================================================================== configuration


def test_config_keys_and_serve_defaults(tmp_path, monkeypatch):
    assert ServerConfig().state_dir is None and ServerConfig().tlog is None  # library use
    assert ServerConfig(state_dir="none").state_dir is None
    assert ServerConfig(tlog=False).tlog == "none" and ServerConfig(tlog="NONE").tlog == "none"
    assert ServerConfig(state_dir="~/x").state_dir == str(Path.home() / "x")
    for bad in (5, "", True):
        with pytest.raises(ConfigError, match="state_dir"):
            ServerConfig(state_dir=bad)
    with pytest.raises(ConfigError, match="tlog"):
        ServerConfig(tlog=3.5)

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    assert default_state_dir() == tmp_path / "xdg" / "mtl-mission-server"
    assert default_state_dir({"XDG_STATE_HOME": "relative"}) == \
        Path.home() / ".local" / "state" / "mtl-mission-server"
    parser = add_server_arguments(argparse.ArgumentParser())
    assert config_from_args(parser.parse_args([])).state_dir == str(tmp_path / "xdg" / "mtl-mission-server")
    assert config_from_args(parser.parse_args(["--state-dir", "none"])).state_dir is None
    cfg = config_from_args(parser.parse_args(["--state-dir", str(tmp_path / "d"), "--tlog", "none"]))
    assert (cfg.state_dir, cfg.tlog) == (str(tmp_path / "d"), "none")
    off = tmp_path / "off.yaml"
    off.write_text("server:\n  state_dir: none\n")
    assert config_from_args(parser.parse_args(["--config", str(off)])).state_dir is None
    on = tmp_path / "on.yaml"
    on.write_text(f"server:\n  state_dir: {tmp_path / 'file-dir'}\n  tlog: {tmp_path / 'f.tlog'}\n")
    cfg = config_from_args(parser.parse_args(["--config", str(on)]))
    assert (cfg.state_dir, cfg.tlog) == (str(tmp_path / "file-dir"), str(tmp_path / "f.tlog"))
    cfg = config_from_args(parser.parse_args(["--config", str(on), "--state-dir", str(tmp_path / "cli")]))
    assert cfg.state_dir == str(tmp_path / "cli")


def test_serve_refuses_a_corrupt_state_directory(tmp_path, capsys):
    (tmp_path / "plans").mkdir()
    (tmp_path / "plans" / "fence.json").write_text("garbage")
    parser = add_server_arguments(argparse.ArgumentParser())
    args = parser.parse_args(["--state-dir", str(tmp_path), "--gcs", f"udpin:127.0.0.1:{free_udp_port()}",
                              "--vehicle", f"udpout:127.0.0.1:{free_udp_port()}", "--duration", "0"])
    assert run_server(args) == 2
    err = capsys.readouterr().err
    assert "fence.json" in err and "not valid JSON" in err


# =========================================================================== the server


def test_every_accepted_plan_is_stored_before_the_hook_answers(tmp_path, monkeypatch):
    server = MissionServer(ServerConfig(state_dir=str(tmp_path)))
    seen = []

    def hook(t, items):
        seen.append((int(t), len(items)))
        if len(items) == 3:
            raise PlanRejected(MissionResult.DENIED, "flying")

    server.on_plan_changed = hook
    assert server.on_plan_changed is hook  # the manager chains on what it reads here
    a = survey_mission(2)
    server.set_plan(MISSION, a, notify=True)
    assert same_items(StateStore(tmp_path).load_plans()[MISSION][0], a)
    with pytest.raises(PlanRejected):  # vetoed: the disk keeps the old plan, no leftovers
        server.set_plan(MISSION, survey_mission(1), notify=True)
    assert same_items(StateStore(tmp_path).load_plans()[MISSION][0], a) and tmp_files(tmp_path) == []

    def broken(*args):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr("mission_server.mavlink.state_store.os.replace", broken)
    seen.clear()
    with pytest.raises(PlanRejected) as err:  # rename failed after the hook agreed
        server.set_plan(MISSION, survey_mission(5), notify=True)
    assert err.value.result == MissionResult.ERROR
    assert seen == [(MISSION, 7), (MISSION, 4)]  # the hook is told the old plan stays
    assert same_items(server.plan(MISSION), a)
    with pytest.raises(StateStoreError, match="mission.json"):  # notify=False: stored first too
        server.set_plan(MISSION, survey_mission(5))
    monkeypatch.undo()
    assert same_items(StateStore(tmp_path).load_plans()[MISSION][0], a) and tmp_files(tmp_path) == []
    server.set_plan(FENCE, square_fence())  # without notify: stored as well
    restarted = MissionServer(ServerConfig(state_dir=str(tmp_path)))
    assert same_items(restarted.plan(FENCE), square_fence())
    cur = extension_fields(restarted.protocol.mission_current_message())
    assert (cur["mission_id"], cur["fence_id"], cur["rally_points_id"]) == \
        (plan_crc32(a), plan_crc32(square_fence()), 0)
    assert MissionServer(ServerConfig()).state_store is None


@contextlib.contextmanager
def unwritable(directory: Path):
    """Make ``directory`` refuse new files: chmod for a normal user; ``chattr +i`` for root
    (root ignores permissions). Skips the test when neither works here."""
    if os.geteuid() != 0:
        os.chmod(directory, 0o555)
        undo = ["chmod", "755", str(directory)]
    else:
        try:
            r = subprocess.run(["chattr", "+i", str(directory)], capture_output=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            pytest.skip("chattr is not available: cannot make a directory unwritable for root")
        if r.returncode != 0:
            pytest.skip(f"chattr +i failed: {r.stderr.decode(errors='replace').strip()}")
        undo = ["chattr", "-i", str(directory)]
    try:
        try:
            (directory / "probe").touch()
        except OSError:
            pass
        else:
            (directory / "probe").unlink()
            pytest.skip("the directory stays writable here")
        yield
    finally:
        subprocess.run(undo, capture_output=True, timeout=10)


def test_upload_while_the_state_directory_is_unwritable_is_refused(tmp_path):
    vp, gp = free_udp_port(), free_udp_port()
    vehicle = HeartbeatVehicle(vp)
    server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}",
                                        state_dir=str(tmp_path / "state"), tlog="none")).start()
    gcs = Gcs(gp)
    try:
        a, b = survey_mission(2), survey_mission(4)
        assert upload(gcs, a) == (MissionResult.ACCEPTED, plan_crc32(a))
        plans = tmp_path / "state" / "plans"
        on_disk = (plans / "mission.json").read_bytes()
        with unwritable(plans):
            start = len(gcs.msgs)
            result, opaque = upload(gcs, b)
            assert result == MissionResult.ERROR and opaque == 0
            text = wait_new(gcs, start, lambda m: m.get_type() == "STATUSTEXT"
                            and "mission not saved" in m.text, 10)
            assert text is not None and text.severity == 3
            assert "Operation not permitted" in text.text or "Permission denied" in text.text
            items, opaque = download(gcs)
            assert same_items(items, a) and opaque == plan_crc32(a)  # the old plan, in memory
            start = len(gcs.msgs)
            gcs.conn.mav.send(mavlink.MAVLink_mission_clear_all_message(1, 1, MISSION))
            ack = wait_new(gcs, start, lambda m: m.get_type() == "MISSION_ACK", 10)
            assert ack is not None and ack.type == MissionResult.ERROR  # a clear is refused too
            assert same_items(server.plan(MISSION), a)
        assert (plans / "mission.json").read_bytes() == on_disk  # and on disk
        assert tmp_files(tmp_path) == []
        assert upload(gcs, b) == (MissionResult.ACCEPTED, plan_crc32(b))  # writable again
        assert same_items(StateStore(tmp_path / "state").load_plans()[MISSION][0], b)
        with pytest.raises(StateStoreError, match="in use"):  # one server per directory
            MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}",
                                       gcs=f"udpin:127.0.0.1:{free_udp_port()}",
                                       state_dir=str(tmp_path / "state"))).start()
    finally:
        gcs.close()
        server.stop()
        vehicle.close()


# =========================================================================== SIGKILL and restart


def mission_ids(gcs: Gcs, start: int, timeout: float = 10.0):
    m = wait_new(gcs, start, lambda m: m.get_type() == "MISSION_CURRENT", timeout)
    assert m is not None, "no MISSION_CURRENT"
    f = extension_fields(m)
    return f["mission_id"], f["fence_id"], f["rally_points_id"]


def test_sigkilled_server_restarts_with_the_same_plans(tmp_path):
    state = tmp_path / "state"
    vp, gp = free_udp_port(), free_udp_port()
    args = ["--state-dir", str(state), "--no-manager", "--vehicle", f"udpout:127.0.0.1:{vp}",
            "--gcs", f"udpin:127.0.0.1:{gp}", "--duration", "120"]
    vehicle = HeartbeatVehicle(vp)
    gcs = Gcs(gp)
    procs = []
    try:
        procs.append(ServeProcess(args, tmp_path / "serve1.log"))
        assert request_count(gcs, MISSION, 60) is not None, procs[-1].output()
        plans = {MISSION: survey_mission(5), FENCE: square_fence(), RALLY: rally_points()}
        ids = {}
        for t, items in plans.items():
            result, ids[t] = upload(gcs, items, t)
            assert result == MissionResult.ACCEPTED and ids[t] == plan_crc32(items)
        assert mission_ids(gcs, len(gcs.msgs)) == (ids[MISSION], ids[FENCE], ids[RALLY])
        procs[-1].kill()

        t0 = time.monotonic()
        procs.append(ServeProcess(args, tmp_path / "serve2.log"))
        first = request_count(gcs, MISSION, 60)
        restart = time.monotonic() - t0
        assert first is not None, procs[-1].output()
        assert first.count == len(plans[MISSION]) and extension_fields(first)["opaque_id"] == ids[MISSION]
        print(f"\nrestart time (process start to the first plan served): {restart:.2f} s")
        for t, items in plans.items():
            got, opaque = download(gcs, t)
            assert same_items(got, items), MissionType(t).name
            assert opaque == ids[t]
        assert mission_ids(gcs, len(gcs.msgs)) == (ids[MISSION], ids[FENCE], ids[RALLY])

        # a clear and a new mission, then SIGKILL again: both survive
        start = len(gcs.msgs)
        gcs.conn.mav.send(mavlink.MAVLink_mission_clear_all_message(1, 1, RALLY))
        ack = wait_new(gcs, start, lambda m: m.get_type() == "MISSION_ACK" and m.mission_type == RALLY, 10)
        assert ack is not None and ack.type == MissionResult.ACCEPTED
        new_mission = survey_mission(2)
        assert upload(gcs, new_mission)[0] == MissionResult.ACCEPTED
        procs[-1].kill()
        procs.append(ServeProcess(args, tmp_path / "serve3.log"))
        first = request_count(gcs, RALLY, 60)
        assert first is not None and first.count == 0, procs[-1].output()
        got, opaque = download(gcs, MISSION)
        assert same_items(got, new_mission) and opaque == plan_crc32(new_mission)
        got, opaque = download(gcs, FENCE)
        assert same_items(got, plans[FENCE]) and opaque == ids[FENCE]
        assert "restored from" in procs[-1].output()
        assert procs[-1].interrupt() == 0

        logs = sorted((state / "logs").glob("*.tlog"))
        assert len(logs) == 3 and all(p.stat().st_size > 0 for p in logs)  # one per run
    finally:
        for p in procs:
            p.close()
        gcs.close()
        vehicle.close()
