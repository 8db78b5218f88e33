"""Loopback rigs shared by the MAVLink tests: free UDP ports on 127.0.0.1, a pymavlink
ground station that records everything, and a stub vehicle + server + mission manager rig.

Every wait is bounded; ``Rig.close()`` stops every thread and socket it started.
"""

from __future__ import annotations

import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mission_server.missions.geodesy import LocalFrame  # noqa: E402
from mission_server.missions.items import MissionItem  # noqa: E402
from mission_server.flight.manager import ManagerSettings, MissionManager  # noqa: E402
from mission_server.mavlink.server import MissionServer, ServerConfig  # noqa: E402

HOME = (47.397742, 8.545594, 488.0)
NAN = float("nan")

def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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

    def wait(self, pred, timeout: float):
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            for m in self.msgs[seen:]:
                if pred(m):
                    return m
            seen = len(self.msgs)
            time.sleep(0.02)
        return None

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
    def __init__(self, settings: ManagerSettings, speedup: float = 4.0) -> None:
        from sitl_stubs import StubVehicle

        vp, gp = free_udp_port(), free_udp_port()
        self.stub = StubVehicle("quadrotor", f"udpin:127.0.0.1:{vp}", HOME, speedup).start()
        self.server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{vp}", gcs=f"udpin:127.0.0.1:{gp}"))
        self.server.start()
        self.manager = MissionManager(self.server, settings).attach().start()
        self.armed_ever = False
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._watch_arm, daemon=True)
        self._watch.start()
        assert self.server.vehicle_seen.wait(10), "no heartbeat from the stub through the server"
        self.gcs = Gcs(gp)
        assert self.gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 10) is not None
        deadline = time.monotonic() + 5  # the manager asks the vehicle for its home
        while self.manager._home() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.manager._home() is not None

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
