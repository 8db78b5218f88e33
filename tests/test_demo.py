"""End to end on 127.0.0.1: the ``demo`` command (the stub vehicle process, the mission server
with its manager, and the real ``mavsdk`` package as the ground station, MissionRaw), flown
once and checked from its output, from what its MAVSDK ground station got, and from a
pymavlink listener on the ground-station port that records what the vehicle reports
(LOCAL_POSITION_NED, MISSION_ITEM_REACHED, STATUSTEXT); then the command as a process and its
clean-up on Ctrl-C. Free ports, bounded waits, every process stopped at the end.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

mavsdk = pytest.importorskip("mavsdk")  # the demo's ground station

from mission_server.flight.manager import MissionManager  # noqa: E402
from mission_server.missions.geodesy import LocalFrame  # noqa: E402
from mission_server.missions.plan_file import load_plan_file  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PLAN = ROOT / "mission_server" / "missions" / "ws1.plan"
SPEEDUP = 4.0


def f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def assert_same_items(got, sent) -> None:
    assert len(got) == len(sent)
    for g, w in zip(got, sent):
        for name in ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3", "param4",
                     "x", "y", "z", "mission_type"):
            a, b = getattr(g, name), getattr(w, name)
            if isinstance(b, float):
                assert (math.isnan(a) and math.isnan(b)) or a == f32(b), (name, g, w)
            else:
                assert a == b, (name, g, w)


class Listener:
    """pymavlink ground station on the server's GCS port: keeps what the vehicle side sends."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=251, source_component=190)
        self.positions: list[tuple[float, float, float, float]] = []  # (t s, north, east, down)
        self.reached: list[int] = []
        self.texts: list[str] = []
        self.armed: list[tuple[float, bool]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        last = 0.0
        while not self._stop.is_set():
            if time.monotonic() - last > 0.5:
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                last = time.monotonic()
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(0.01)
                continue
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.positions.append((m.time_boot_ms / 1000.0, m.x, m.y, m.z))
            elif kind == "MISSION_ITEM_REACHED":
                self.reached.append(m.seq)
            elif kind == "STATUSTEXT":
                self.texts.append(m.text)
            elif kind == "HEARTBEAT" and m.get_srcComponent() == 1 and m.autopilot != 8:
                self.armed.append((time.monotonic(), bool(m.base_mode & 128)))

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.conn.close()


def local_polygons(fence, frame: LocalFrame):
    """(inclusion polygons, exclusion polygons) in local metres (east, north) from the items."""
    incl, excl, i = [], [], 0
    while i < len(fence):
        n = int(fence[i].param1)
        pts = [frame.to_local(it.x / 1e7, it.y / 1e7) for it in fence[i:i + n]]
        (incl if fence[i].command == 5001 else excl).append(Polygon(pts))
        i += n
    return incl, excl


@pytest.mark.slow
def test_demo_command_mavsdk_uploads_starts_and_follows_the_ws1_mission_to_the_end(tmp_path, monkeypatch, capsys):
    """One flight of the ws1 mission, checked three ways: the ``demo`` command (through the
    command line's ``main`` in this process: exit status, summary, plot, flight log, wall
    time, the stub's port freed), its MAVSDK ground station (the plans it downloaded back,
    field by field, and its mission progress), and a pymavlink listener on the server's
    ground-station port together with the manager's record (geometry of the flown
    LOCAL_POSITION_NED built here from the uploaded items, the moving obstacle)."""
    from mission_server.commands import demo as demo_module
    from mission_server.commands.cli import main
    from mission_server.flight import manager as mm_module

    downloads: list[tuple[list, list]] = []  # (MAVSDK download, what it uploaded), per plan type
    real_same = demo_module._same

    def recording_same(got, sent):
        downloads.append((got, sent))
        return real_same(got, sent)

    seen: dict = {}

    class RecordedManager(MissionManager):
        """The demo's manager, kept; the listener joins the server's ground-station port as
        soon as the server is up (before MAVSDK connects)."""

        def __init__(self, server, settings):
            super().__init__(server, settings)
            seen["manager"] = self
            seen["listener"] = Listener(int(server.config.gcs.rsplit(":", 1)[1]))

    monkeypatch.setattr(demo_module, "_same", recording_same)
    monkeypatch.setattr(mm_module, "MissionManager", RecordedManager)
    out = tmp_path / "demo"
    t0 = time.monotonic()
    try:
        rc = main(["demo", "--speedup", str(SPEEDUP), "--out", str(out), "--timeout", "170"])
    finally:
        if "listener" in seen:
            seen["listener"].close()
    wall = time.monotonic() - t0
    captured = capsys.readouterr()
    text = captured.out
    print(text)  # the demo's own lines and summary, shown when an assertion below fails
    assert rc == 0, text[-3000:] + captured.err[-3000:]

    # the command's output and files
    assert "demo summary" in text and re.search(r"flown spec\s+satisfied", text), text[-2000:]
    for name in ("task T1", "task T2", "task T3", "clearance O1", "clearance M1", "wall time"):
        assert name in text
    assert "NOT done" not in text
    assert wall < 120, f"the demo took {wall:.0f} s"
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    log = json.loads((out / "demo_flight.json").read_text())
    assert log["satisfied"] is True and set(log["tasks_done"]) == {"T1", "T2", "T3"}
    port = int(re.search(r"ready on udpin:127\.0\.0\.1:(\d+)", text).group(1))
    assert _port_free(port), "the stub vehicle still holds its port"

    # MAVSDK: the three plans downloaded back equal the uploaded ones (``current`` included),
    # and its mission progress ended on the last item
    assert len(downloads) == 3 and "downloaded back: mission identical, fence identical, rally identical" in text
    mf = load_plan_file(PLAN)
    for (got, sent), items in zip(downloads, (mf.mission, mf.fence, mf.rally)):
        assert len(sent) == len(items)
        assert_same_items(got, sent)
    progress = [(int(c), int(t)) for c, t in re.findall(r"mission progress: current item (-?\d+) of (-?\d+)", text)]
    assert progress and progress[-1] == (5, 5), progress[-5:]
    assert [c for c, _ in progress].count(5) >= 1 and all(t == 5 for _, t in progress)

    # what the ground station saw
    manager, listener = seen["manager"], seen["listener"]
    assert manager.state == "complete", manager.events
    assert sorted(set(listener.reached) & {1, 2, 3}) == [1, 2, 3] and listener.reached[-1] == 4
    assert any(t.startswith("plan found") for t in listener.texts)
    assert any(t.startswith("mission complete") for t in listener.texts)

    # the flown LOCAL_POSITION_NED, checked on geometry built here from the uploaded items
    frame = LocalFrame(*mf.home)
    incl, excl = local_polygons(mf.fence, frame)
    P = np.array(listener.positions)
    flying = P[P[:, 3] < -0.3]  # above 0.3 m: after take-off, before touch-down
    assert len(flying) > 100
    pts = shapely.points(flying[:, 2], flying[:, 1])  # (east, north)
    closest = [float(shapely.distance(poly, pts).min()) for poly in excl]
    print(f"\nws1 flown in {wall:.0f} s: closest approach to the exclusion fences "
          + ", ".join(f"{d:.3f}" for d in closest) + " m (planned margin 0.2 m)")
    for k, d in enumerate(closest):
        assert d > 0.05, f"flew into exclusion fence {k} ({d:.3f} m)"
    for poly in incl:
        assert np.all(shapely.contains(poly, pts)), "left the inclusion fence"
    for it in mf.mission:
        if it.command not in (16, 19):
            continue
        c = Point(*frame.to_local(it.x / 1e7, it.y / 1e7))
        radius = it.param2 if it.command == 16 else abs(it.param3)
        inside = shapely.distance(c, pts) <= radius
        t = flying[:, 0]
        ok = any(np.all(inside[(t >= s) & (t <= s + it.param1)]) and t[-1] >= s + it.param1 for s in t[inside])
        assert ok, f"item {it.seq}: never {it.param1:g} s inside its {radius:g} m circle"
    # the moving obstacle, in the manager's plan time
    f = manager.flight
    T = np.array(f.telemetry)
    m1 = manager.planned.scenario.regions["M1"]
    assert np.all(m1.signed_distance(T[:, [2, 1]], np.maximum(T[:, 0], 0.0)) < 0)
    assert f.satisfied and f.late <= len(f.replans)


@pytest.mark.slow
def test_demo_car_drives_the_exact_unicycle_plan_it_was_given(tmp_path, capsys):
    """``demo --vehicle car``: the ground robot is planned as the exact unicycle (the route
    driven with turns on the spot, improved over a tube of headings) and the stub's unicycle
    drives it: every task done, the flown samples near the plan flown, the flown
    LOCAL_POSITION_NED inside the inclusion fence and clear of the exclusion fences."""
    from mission_server.commands.cli import main

    out = tmp_path / "car"
    rc = main(["demo", "--vehicle", "car", "--speedup", str(SPEEDUP), "--time-limit", "8", "--out", str(out),
               "--timeout", "150"])
    text = capsys.readouterr().out
    print(text)
    assert rc == 0, text[-3000:]
    assert "NOT done" not in text and re.search(r"flown spec\s+satisfied", text)
    assert re.search(r"inclusion fence\s+stayed inside", text)
    log = json.loads((out / "demo_flight.json").read_text())
    assert log["satisfied"] is True and set(log["tasks_done"]) == {"T1", "T2", "T3"}
    flown, plan = np.array(log["positions"]), np.array(log["flown_plan_positions"])
    n = min(len(flown), len(plan))
    dev = np.linalg.norm(flown[:n] - plan[:n], axis=1)
    print(f"car: flown samples within {dev.max():.3f} m of the plan, {log['late_replans']} late replans "
          f"of {len(log['replans'])}")
    assert dev.max() <= 0.3, f"the unicycle drove {dev.max():.2f} m off its plan"
    assert re.search(rf"tracking\s+flown samples within {dev.max():.2f} m", text)
    mf = load_plan_file(PLAN)
    incl, excl = local_polygons(mf.fence, LocalFrame(*mf.home))
    T = np.array(log["telemetry_ned"])
    pts = shapely.points(T[:, 2], T[:, 1])  # (east, north)
    for k, poly in enumerate(excl):
        assert float(shapely.distance(poly, pts).min()) > 0.05, f"drove into exclusion fence {k}"
    for poly in incl:
        assert np.all(shapely.contains(poly, pts)), "left the inclusion fence"


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def test_demo_cleans_up_on_ctrl_c(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "mission_server", "demo", "--out", str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    port = None
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"ready on udpin:127\.0\.0\.1:(\d+)", line)
            if m:
                port = int(m.group(1))
            if "waiting for the server's plan" in line:
                break
        assert port is not None and any("waiting for the server's plan" in x for x in lines), "".join(lines)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert rc == 130, (rc, proc.stderr.read()[-2000:])
    deadline = time.monotonic() + 5
    while not _port_free(port) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _port_free(port), "the stub vehicle survived Ctrl-C"
