"""Loopback rigs shared by the MAVLink tests: free UDP ports on 127.0.0.1, a pymavlink
ground station that records everything, and a stub vehicle + server + mission manager rig.

Every wait is bounded; ``Rig.close()`` stops every thread and socket it started.
"""

from __future__ import annotations

import errno
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import TypeVar

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.flight.manager import MissionManager  # noqa: E402
from mission_server.flight.settings import ManagerSettings  # noqa: E402
from mission_server.mavlink.server import MissionServer  # noqa: E402
from mission_server.mavlink.server_config import ServerConfig  # noqa: E402
from mission_server.missions.geodesy import LocalFrame  # noqa: E402
from mission_server.missions.items import MissionItem  # noqa: E402

HOME = (47.397742, 8.545594, 488.0)
NAN = float("nan")

_HANDED_OUT: set[int] = set()
T = TypeVar("T")


def free_udp_port() -> int:
    """A UDP port of 127.0.0.1 that the kernel gave to a socket bound to port 0 a moment ago
    (the socket is closed again), never one this process handed out before: two calls in a row
    give two ports. Another process may still take it before it is bound again: start the
    sockets through :func:`on_free_ports`, which tries again with new ports when that happens."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port
    raise RuntimeError("no fresh UDP port on 127.0.0.1 after 100 tries")


def address_in_use(exc: BaseException) -> bool:
    """True if ``exc`` (or an exception it was raised from) says a port is already bound."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno == errno.EADDRINUSE:
            return True
        if "Address already in use" in str(seen):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def on_free_ports(start: Callable[..., T], count: int = 1, tries: int = 5) -> T:
    """``start(port_1, ..., port_count)`` with fresh ports from :func:`free_udp_port`; when a
    bind fails because another process took one of the ports since, ``start`` (which must
    close what it opened before raising) is called again with new ports, up to ``tries`` times."""
    for attempt in range(tries):
        ports = [free_udp_port() for _ in range(count)]
        try:
            return start(*ports)
        except Exception as exc:
            if attempt == tries - 1 or not address_in_use(exc):
                raise
    raise AssertionError("unreachable")


def start_stub_and_server(model: str = "quadrotor", speedup: float = 4.0, autopilot: str | None = None):
    """A stub vehicle (``sitl_stubs.StubVehicle``, looked up at the call: tests patch it; its own
    default dialect unless ``autopilot``) and a mission server in front of it on free loopback
    ports: (stub, server, the server's ground-station port, udpin: a ground station speaks first)."""
    import sitl_stubs

    dialect = {} if autopilot is None else {"autopilot": autopilot}

    def start(vp: int, gp: int):
        stub = sitl_stubs.StubVehicle(model, f"udpin:127.0.0.1:{vp}", HOME, speedup, **dialect).start()
        try:
            server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}"))
            server.start()
        except BaseException:
            stub.stop()
            raise
        return stub, server, gp

    return on_free_ports(start, 2)


FRAME = LocalFrame(*HOME)


def deg(x: float, y: float) -> tuple[int, int]:
    lat, lon, _ = FRAME.to_global(x, y)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def one_task_mission(x: float, y: float) -> list[MissionItem]:
    hx, hy = deg(0.0, 0.0)
    tx, ty = deg(x, y)
    return [MissionItem(0, 6, 22, param4=NAN, x=hx, y=hy, z=1.0),
            MissionItem(1, 6, 19, param1=2.0, param3=0.75, param4=NAN, x=tx, y=ty, z=1.0),
            MissionItem(2, 2, 20)]


class Gcs:
    """A pymavlink ground station on the server's GCS port that keeps everything it gets."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250, source_component=190)
        self.msgs: list = []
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
            elif m.get_type() != "BAD_DATA":
                self._keep(m)

    def _keep(self, m) -> None:
        """Keep one received message (subclasses record more about it)."""
        self.msgs.append(m)

    def wait(self, pred, timeout: float, start: int = 0):
        """The first message at index >= ``start`` that satisfies ``pred``, waiting up to
        ``timeout`` s for it (None when none came). Each pass reads the list's length first and
        checks only up to it, then goes on from there: a message appended while a pass runs
        is checked by the next one."""
        deadline = time.monotonic() + timeout
        seen = start
        while True:
            end = len(self.msgs)
            for i in range(seen, end):
                if pred(self.msgs[i]):
                    return self.msgs[i]
            seen = end
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def texts(self) -> list[str]:
        return [m.text for m in self.msgs if m.get_type() == "STATUSTEXT"]

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.conn.close()


class Rig:
    def __init__(self, settings: ManagerSettings, speedup: float = 4.0, model: str = "quadrotor") -> None:
        self.stub, self.server, gp = start_stub_and_server(model, speedup)
        self.manager = MissionManager(self.server, settings).attach().start()
        self.armed_ever = False
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._watch_arm, daemon=True)
        self._watch.start()
        assert self.server.vehicle_seen.wait(10), "no heartbeat from the stub through the server"
        self.gcs = Gcs(gp)
        assert self.gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 10) is not None
        deadline = time.monotonic() + 5  # the manager asks the vehicle for its home
        while self.manager.home() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.manager.home() is not None

    def _watch_arm(self) -> None:
        while not self._stop.is_set():
            self.armed_ever |= self.stub.armed
            time.sleep(0.02)

    def upload(self, mission, fence=(), rally=()) -> None:
        for mt, items in ((0, mission), (1, fence), (2, rally)):
            self.server.set_plan(mt, [MissionItem(**{**it.to_dict(), "mission_type": mt}) for it in items],
                                 notify=True)

    def close(self) -> None:
        self._stop.set()
        self.gcs.close()
        self.manager.stop()
        self.server.stop()
        self.stub.stop()


def quick_flight() -> dict:
    """The flight tests' ManagerSettings keys: steps of 1 s, and 2 s of improvement of the staged
    first plan (the manager's default is 15 s): they check the flight and its failures, not the
    plan's cost."""
    return {"spec": {"dt": 1.0}, "improve_time": 2.0}
