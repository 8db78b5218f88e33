"""``python -m mission_server demo``: the whole system on this machine, end to end.

::

    python -m mission_server demo [--speedup X] [--out DIR] [--vehicle quadrotor] [--autopilot px4|ardupilot]

1. starts the stub vehicle (``python -m sitl_stubs.vehicle`` as a subprocess, ``udpin`` on a
   free UDP port of 127.0.0.1, PX4 SITL's Zurich home, ``--speedup X``, ``--autopilot``: a
   PX4 (default) or an ArduCopter, which the server flies in GUIDED);
2. starts the mission server with its mission manager in this process (vehicle link
   ``udpout`` to the stub, ground-station link ``udpin`` on another free port); the manager's
   settings are the demo's (below), with the moving obstacle M1 of ``ws1.plan``'s
   ``mtlObstacles`` extension (MAVLink fence plans cannot carry a moving obstacle);
3. a MAVSDK ground station (the ``mavsdk`` package, MissionRaw) uploads the workspace 1
   mission of ``mission_server/missions/ws1.plan`` (take-off, tasks A, B, C as two
   NAV_WAYPOINTs with a 2 s hold and a NAV_LOITER_TIME of 2 s, RTL), its fence (the inclusion
   polygon of the 10 m workspace, exclusion polygons O1..O3) and the rally point at the
   start, downloads the three plans back and checks them, waits for the server's ``plan
   found`` (or its refusal), starts the mission (``start_mission``: PX4's AUTO.MISSION), and
   prints the server's STATUSTEXTs and the mission progress until the mission is complete;
4. prints a summary (tasks done and when, the smallest distance of the flown
   LOCAL_POSITION_NED to each obstacle and to the inclusion fence, the monitor's verdict on
   the flown samples, how far they were from the plan flown, replans, wall times) and writes
   the plot of the flown trajectory to ``DIR/demo.png``
   (:func:`mission_server.planning.plotting.plot_plan`) and the flight to ``DIR/demo_flight.json``.

Everything started is stopped at the end, on an error and on Ctrl-C (SIGINT / SIGTERM): the
MAVSDK instance is destroyed, the server and the manager stopped (their sockets closed), the
stub process interrupted and, if it does not exit within 3 s, killed.

Demo settings: dt = 1 s (a 1 s planning step keeps the MILP small enough for a first plan
in seconds; the 0.5 s of the paper's scenarios takes minutes here), HiGHS for the initial plan
with ``--time-limit`` (default 20 s), receding-horizon replans with SCIP, flight margins 0.2 m,
the vehicle's velocity and tilt bounds derated to 75 % for planning. Exit status: 0 when the
mission completed and the monitor says the flown samples satisfy the specification, 5 when it
completed but the flight violates it, 3 when the server refused the mission, 1 on any other
failure, 2 bad options.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from encoders.solvers.native_stderr import filtered_native_stderr
from mission_server.commands.common import (
    EXIT_BAD_INPUT,
    EXIT_INFEASIBLE,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_VIOLATED,
    positive_float,
    positive_int,
)
from mission_server.flight import manager as flight_manager
from mission_server.flight.settings import ManagerSettings, ManagerSettingsError
from mission_server.mavlink.server import MissionServer
from mission_server.mavlink.server_config import ServerConfig
from mission_server.missions.mission_file import MissionFileError
from mission_server.missions.plan_file import load_plan_file
from mission_server.planning.plotting import plot_plan
from mission_server.planning.receding import IMPROVEMENTS, describe_improvement, latency_stats

__all__ = ["add_demo_arguments", "run_demo", "DemoError", "demo_config", "free_udp_port"]

EXIT_FAILED = EXIT_INTERNAL  # the demo could not run to the end
EXIT_REFUSED = EXIT_INFEASIBLE  # the server refused the mission
#: a car (the ground robot) is planned as the exact unicycle, car_linearized with the seed
#: paper's linearization (mission_server.missions.spec_settings.VEHICLE_MODELS); the stub
#: vehicle flies both as the exact unicycle
VEHICLES = ("quadrotor", "double_integrator", "car", "unicycle", "car_linearized")


class DemoError(RuntimeError):
    """The demo could not go on (the message says why)."""


def free_udp_port() -> int:
    """A UDP port of 127.0.0.1 that is free now (bound to 0, read back, released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def demo_config(vehicle: str = "quadrotor", time_limit: float = 20.0, ordered: bool = False,
                name: str = "ws1", window: int = 10, window_milp: str = "background") -> dict[str, Any]:
    """The configuration mapping of the demo's server (``mission_spec`` + ``mission_manager``)."""
    return {
        "mission_spec": {"dt": 1.0, "vehicle": vehicle, "ordered": bool(ordered), "name": name},
        "mission_manager": {"backend": "scip", "time_limit": float(time_limit), "margin": 0.2, "derate": 0.75,
                            "replan_backend": "scip", "window": int(window), "window_milp": window_milp,
                            "preplan_delay": 1.0},
    }


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``demo``."""
    p.description = ("Run the stub vehicle and the mission server, upload the workspace 1 mission from a "
                     "MAVSDK ground station, fly it, print the progress and a summary, plot the flight.")
    p.add_argument("--speedup", type=positive_float, default=4.0, metavar="X",
                   help="simulated seconds per wall second of the stub vehicle (default 4)")
    p.add_argument("--out", default="demo-out", metavar="DIR",
                   help="folder for demo.png and demo_flight.json (default ./demo-out)")
    p.add_argument("--vehicle", choices=VEHICLES, default="quadrotor",
                   help="vehicle (default quadrotor; car: the ground robot, planned as the exact unicycle; "
                        "car_linearized: the seed paper's linearized car)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="the autopilot the stub vehicle plays: px4 (default) or ardupilot (ArduCopter, quadrotor only)")
    p.add_argument("--time-limit", type=positive_float, default=20.0, metavar="S",
                   help="seconds for the initial plan (default 20)")
    p.add_argument("--ordered", action="store_true", help="tasks in upload order (A, B, C)")
    p.add_argument("--window", type=positive_int, default=10, metavar="W",
                   help="steps of each in-flight replan window (default 10)")
    p.add_argument("--window-milp", choices=IMPROVEMENTS, default="background",
                   help="where each window's MILP runs: background (after the replan, which flies its warm "
                        "start) or inline (inside the replan); default background")
    p.add_argument("--mission", default=None, metavar="PLAN",
                   help="a QGroundControl .plan file instead of the workspace 1 mission")
    p.add_argument("--timeout", type=positive_float, default=240.0, metavar="S",
                   help="give up after S wall seconds (default 240)")


# ----------------------------------------------------------------------------- pieces


class _Console:
    """Timestamped lines on stdout (wall seconds since the demo started), thread-safe."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self._lock = threading.Lock()

    def __call__(self, text: str) -> None:
        with self._lock:
            print(f"[{time.monotonic() - self.t0:6.1f} s] {text}", flush=True)


class _Stub:
    """The stub vehicle subprocess."""

    def __init__(self, vehicle: str, port: int, home: tuple[float, float, float], speedup: float,
                 autopilot: str = "px4") -> None:
        root = Path(__file__).resolve().parents[2]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(root) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_stubs.vehicle", "--model", "car" if vehicle == "car_linearized" else vehicle,
             "--mavlink", f"udpin:127.0.0.1:{port}",
             "--home", ",".join(repr(float(h)) for h in home), "--speedup", repr(float(speedup)),
             "--autopilot", autopilot],
            cwd=str(root), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=True)  # Ctrl-C in the terminal is ours to handle, not the child's
        self.ready_line = ""

    def wait_ready(self, timeout: float) -> str:
        assert self.proc.stdout is not None
        box: dict[str, str] = {}

        def read() -> None:
            box["line"] = self.proc.stdout.readline()  # type: ignore[union-attr]

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(timeout)
        line = box.get("line", "")
        if not line.startswith("stub vehicle"):
            err = ""
            if self.proc.poll() is not None and self.proc.stderr is not None:
                err = self.proc.stderr.read()[-800:]
            raise DemoError(f"the stub vehicle did not start within {timeout:g} s{': ' + err.strip() if err else ''}")
        self.ready_line = line.strip()
        # drain its output from now on so that it never blocks on a full pipe
        for stream in (self.proc.stdout, self.proc.stderr):
            threading.Thread(target=lambda s=stream: [None for _ in iter(s.readline, "")], daemon=True).start()
        return self.ready_line

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(3)


def _raw_items(items, first_current: bool) -> list[Any]:
    from mavsdk.plugins.mission_raw import MissionItem as RawItem

    return [RawItem(it.seq, it.frame, it.command, int(first_current and it.seq == 0), it.autocontinue,
                    it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type)
            for it in items]


def _same(got: list[Any], sent: list[Any]) -> bool:
    """MAVSDK items equal field by field (floats at float32, NaN == NaN; ``current`` is
    transfer state and not compared)."""
    if len(got) != len(sent):
        return False
    for g, w in zip(got, sent):
        for name in ("seq", "frame", "command", "autocontinue", "param1", "param2", "param3", "param4",
                     "x", "y", "z", "mission_type"):
            a, b = getattr(g, name), getattr(w, name)
            if isinstance(b, float):
                b32 = struct.unpack("<f", struct.pack("<f", b))[0]
                if not ((math.isnan(a) and math.isnan(b)) or a == b32):
                    return False
            elif a != b:
                return False
    return True


def _bounded(fn: Callable[..., Any], *args: Any, timeout: float = 20.0) -> Any:
    """A blocking MAVSDK call with a deadline (raises DemoError on timeout)."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        raise DemoError(f"{getattr(fn, '__name__', 'MAVSDK call')} did not return within {timeout:g} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")


def _mavsdk_log_default() -> None:
    from mavsdk.logging import log_unsubscribe

    log_unsubscribe()


# ----------------------------------------------------------------------------- the run


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo (module docstring); returns the exit status."""
    stop = threading.Event()
    previous: dict[int, Any] = {}

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        with filtered_native_stderr():  # gSCIP's harmless callback noise
            return _run(args, stop)
    except KeyboardInterrupt:
        print("interrupted: everything stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    except DemoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    try:  # the ground station: an optional dependency, checked when the demo runs
        import mavsdk  # noqa: F401
    except ImportError:
        print("error: the demo's ground station is the `mavsdk` package: pip install mavsdk", file=sys.stderr)
        return EXIT_BAD_INPUT
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission_raw import MissionRaw
    from mavsdk.plugins.telemetry import Telemetry

    say = _Console()
    wall0 = time.monotonic()
    if args.mission:
        plan_path = Path(args.mission)
    else:
        plan_path = Path(str(resources.files("mission_server") / "missions" / "ws1.plan"))
    try:
        mf = load_plan_file(plan_path)
    except MissionFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    home = mf.home or (47.397742, 8.545594, 488.0)
    try:
        settings = ManagerSettings.from_config(demo_config(args.vehicle, args.time_limit, args.ordered,
                                                           "ws1" if not args.mission else plan_path.stem,
                                                           args.window, args.window_milp))
        settings.moving_obstacles = tuple(mf.moving_obstacles)
        settings.home = tuple(home)  # type: ignore[assignment]
    except ManagerSettingsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"error: {out}: cannot create the folder: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    deadline = wall0 + float(args.timeout)

    stub = server = manager = sdk = None
    progress: dict[str, int] = {"current": -1, "total": -1}
    try:
        vport, gport = free_udp_port(), free_udp_port()
        while gport == vport:
            gport = free_udp_port()
        say(f"mission {plan_path.name}: {len(mf.mission)} mission, {len(mf.fence)} fence, {len(mf.rally)} rally "
            f"items, {len(mf.moving_obstacles)} moving obstacle(s) for the server's config")
        stub = _Stub(args.vehicle, vport, home, args.speedup, args.autopilot)
        say(stub.wait_ready(20.0))
        server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vport}", gcs=f"udpin:127.0.0.1:{gport}"))
        server.start()
        manager = flight_manager.MissionManager(server, settings).attach().start()
        if not server.vehicle_seen.wait(15.0):
            raise DemoError("the mission server heard no heartbeat from the stub vehicle")
        say(f"mission server: vehicle udpout:127.0.0.1:{vport}, ground stations udpin:127.0.0.1:{gport}")

        from mavsdk.logging import LogLevel, log_subscribe

        log_subscribe(lambda level, _msg, _file, _line: level < LogLevel.WARN)  # MAVSDK's own chatter off
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        sdk.add_any_connection(f"udpout://127.0.0.1:{gport}")
        system = _bounded(sdk.first_autopilot, 15.0)
        if system is None:
            raise DemoError("MAVSDK did not discover the vehicle through the server")
        raw, tel = MissionRaw(system), Telemetry(system)
        texts: list[str] = []
        tel.subscribe_status_text(lambda st, _ud: (texts.append(st.text), say(f"STATUSTEXT {st.text}")))

        def on_progress(p: Any, _ud: Any) -> None:
            if (p.current, p.total) != (progress["current"], progress["total"]):
                progress["current"], progress["total"] = p.current, p.total
                say(f"mission progress: current item {p.current} of {p.total}")

        raw.subscribe_mission_progress(on_progress)
        say("MAVSDK ground station connected; uploading mission, fence and rally (MissionRaw)")
        sent = {"mission": _raw_items(mf.mission, True), "fence": _raw_items(mf.fence, False),
                "rally": _raw_items(mf.rally, False)}
        _bounded(raw.upload_mission, sent["mission"])
        _bounded(raw.upload_geofence, sent["fence"])
        _bounded(raw.upload_rally_points, sent["rally"])
        same = {"mission": _same(_bounded(raw.download_mission), sent["mission"]),
                "fence": _same(_bounded(raw.download_geofence), sent["fence"]),
                "rally": _same(_bounded(raw.download_rallypoints), sent["rally"])}
        say("downloaded back: " + ", ".join(f"{k} {'identical' if v else 'DIFFERENT'}" for k, v in same.items()))
        if not all(same.values()):
            raise DemoError("the plans downloaded back differ from the uploaded ones")

        say(f"waiting for the server's plan (time limit {settings.time_limit:g} s) ...")
        t_plan = time.monotonic()
        while manager.state not in ("ready", "refused"):
            if stop.is_set() or time.monotonic() > min(deadline, t_plan + settings.time_limit + 60.0):
                raise DemoError(f"no planning result (manager state {manager.state})")
            time.sleep(0.1)
        plan_wall = time.monotonic() - t_plan
        if manager.state == "refused":
            say(f"the server refused the mission: {manager.planned.message if manager.planned else '?'}")
            return EXIT_REFUSED
        say("starting the mission (MissionRaw.start_mission: " + ("PX4 AUTO.MISSION)" if args.autopilot == "px4"
                                                                  else "ArduCopter AUTO, then MISSION_START)"))
        _bounded(raw.start_mission)
        t_fly = time.monotonic()
        while True:
            if stop.is_set() or time.monotonic() > deadline:
                raise DemoError(f"the mission did not end within {args.timeout:g} s (manager {manager.state})")
            if manager.state in ("complete", "aborted") and manager.flight is not None:
                break
            time.sleep(0.1)
        fly_wall = time.monotonic() - t_fly
        time.sleep(0.5)  # let the last STATUSTEXTs and progress arrive
        return _summary(say, manager, plan_path, out, wall0, plan_wall, fly_wall, progress, args)
    finally:
        for closer in (
            (lambda: sdk.destroy()) if sdk is not None else None,
            _mavsdk_log_default if sdk is not None else None,
            (lambda: manager.stop()) if manager is not None else None,
            (lambda: server.stop()) if server is not None else None,
            (lambda: stub.stop()) if stub is not None else None,
        ):
            if closer is None:
                continue
            try:
                closer()
            except Exception as exc:  # clean up the rest anyway
                print(f"warning: cleanup: {exc}", file=sys.stderr)


def _summary(say: _Console, manager: Any, plan_path: Path, out: Path, wall0: float, plan_wall: float,
             fly_wall: float, progress: dict[str, int], args: argparse.Namespace) -> int:
    pm, f = manager.planned, manager.flight
    truth = pm.scenario
    lines: list[tuple[str, str]] = []
    lines.append(("mission", f"{plan_path.name}: {', '.join(f'{n} <- item {q}' for n, q in truth.task_items.items())}"))
    lines.append(("spec", truth.spec_text))
    lines.append(("plan", f"{pm.plan.status} by {pm.plan.backend}, cost {pm.plan.objective:.3g}, "
                          f"{pm.planning.horizon} steps of {truth.dt:g} s, {pm.wall_time:.1f} s to plan, "
                          f"margins {manager.settings.margin:g} m"))
    lines.append(("outcome", f"{f.outcome}: {f.message}"))
    commands = {16: "NAV_WAYPOINT", 19: "NAV_LOITER_TIME"}
    for i, (name, seq) in enumerate(truth.task_items.items()):
        item = pm.items[0][seq]
        what = f"item {seq} {commands.get(item.command, item.command)}"
        if not args.mission and i < 3:
            what += f" (area {'ABC'[i]})"  # ws1.plan lists A, B, C in this order
        if name in f.tasks_done:
            lines.append((f"task {name}", f"{what}: dwell of {truth.task_dwell[name]:g} s done at "
                                           f"t = {f.tasks_done[name][1]:g} s"))
        else:
            lines.append((f"task {name}", f"{what}: NOT done"))
    T = np.array(f.telemetry, dtype=float).reshape(-1, 4)
    obstacles = [n for n in truth.obstacle_items]
    if len(T):
        P = T[:, [2, 1]]  # (east, north)
        t = np.maximum(T[:, 0], 0.0)
        for name in obstacles:
            d = -truth.regions[name].signed_distance(P, t)
            lines.append((f"clearance {name}", f"{d.min():.2f} m (closest at t = {t[int(np.argmin(d))]:.1f} s)"))
        ws = truth.workspace.signed_distance(P, t)
        if ws.min() >= 0:
            lines.append(("inclusion fence", f"stayed inside, {ws.min():.2f} m from it at the closest"))
        else:
            lines.append(("inclusion fence", f"LEFT it by {-ws.min():.2f} m at t = {t[int(np.argmin(ws))]:.1f} s"))
    verdict = ("satisfied" if f.satisfied else "VIOLATED") if f.satisfied is not None else "not checked"
    if f.robustness is not None:
        verdict += f" (robustness {f.robustness:.2f} m)"
    lines.append(("flown spec", f"{verdict}: MTL monitor on the flown LOCAL_POSITION_NED at the {len(f.positions)} "
                                f"samples, true regions"))
    flown_plan = np.asarray(f.plan_positions if f.plan_positions is not None else pm.plan.positions, dtype=float)
    n_common = min(len(f.positions), len(flown_plan))
    if n_common:
        dev = np.linalg.norm(np.asarray(f.positions, dtype=float)[:n_common] - flown_plan[:n_common], axis=1)
        worst = int(np.argmax(dev))
        lines.append(("tracking", f"flown samples within {dev.max():.2f} m of the plan flown (farthest at "
                                  f"t = {worst * truth.dt:g} s, mean {dev.mean():.2f} m)"))
    acc = sum(1 for r in f.replans if r.accepted)
    lat = latency_stats(f.replans)
    ran = any(r.status != "skipped" for r in f.replans)
    pct = f", latency p50 {lat['p50'] * 1e3:.0f} ms p95 {lat['p95'] * 1e3:.0f} ms" if ran else ""
    lines.append(("replans", f"{len(f.replans)} ({acc} accepted, {f.late} late) at speedup {args.speedup:g}, "
                             f"window {args.window}{pct}"))
    if (after := describe_improvement(f.replans)) is not None:
        lines.append(("window MILP", after))
    lines.append(("progress", f"MAVSDK mission progress {progress['current']}/{progress['total']}"))
    png = out / "demo.png"
    flown = f.flown
    if len(flown) >= 1:
        times = np.arange(len(flown)) * truth.dt
        title = f"demo: {truth.name} flown by the stub {manager.settings.spec.vehicle} (x{args.speedup:g})"
        plot_plan(truth, flown, times, png, title=title, obstacles=obstacles)
        lines.append(("plot", str(png)))
    log = {
        "mission": str(plan_path), "spec": truth.spec_text, "dt": truth.dt, "outcome": f.outcome,
        "message": f.message, "satisfied": f.satisfied, "robustness": f.robustness,
        "tasks_done": {n: {"item": q, "time_s": t} for n, (q, t) in f.tasks_done.items()},
        "times": [float(x) for x in np.arange(len(flown)) * truth.dt], "positions": flown.tolist(),
        "telemetry_ned": [list(map(float, row)) for row in f.telemetry],
        "planned_positions": np.asarray(pm.plan.positions).tolist(),
        "flown_plan_positions": flown_plan.tolist(),
        "replans": [r.to_json() for r in f.replans], "late_replans": f.late,
        "wall_time_s": time.monotonic() - wall0, "speedup": args.speedup,
    }
    (out / "demo_flight.json").write_text(json.dumps(log, indent=1), encoding="utf-8")
    lines.append(("flight log", str(out / "demo_flight.json")))
    total = time.monotonic() - wall0
    lines.append(("wall time", f"{total:.1f} s (planning {plan_wall:.1f} s, flight {fly_wall:.1f} s, "
                               f"flight plan time {len(flown) and (len(flown) - 1) * truth.dt:g} s)"))
    width = max(len(k) for k, _ in lines)
    print("\n" + "=" * 24 + " demo summary " + "=" * 24)
    for k, v in lines:
        print(f"{k:<{width}}  {v}")
    print("=" * 62, flush=True)
    if f.outcome != "complete":
        return EXIT_FAILED
    return EXIT_OK if f.satisfied else EXIT_VIOLATED
