"""Helpers of the failure and soak tests (``tests/test_failures.py``, ``tests/test_soak.py``),
on top of tests/loopback.py, tests/resurvey_rig.py and tests/durability_rig.py.

* :class:`RecordingStub`: the stub vehicle that keeps the wall time at which each
  SET_POSITION_TARGET_LOCAL_NED reached it (the setpoint stream as the vehicle sees it);
* :class:`FailureRig`: that stub, a :class:`~sitl_stubs.lossy_proxy.LossyProxy` on the vehicle
  link (clean until :meth:`FailureRig.cut`), the server with its mission manager, a recording
  ground station, and a log of what the server sent to the vehicle;
* :func:`max_gap`, :func:`proc_rss_kib`, :func:`proc_fds`: the figures the tests assert on.

Every wait is bounded; :meth:`FailureRig.close` stops every thread and socket it started.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from mission_server.flight.manager import MissionManager  # noqa: E402
from mission_server.flight.settings import ManagerSettings  # noqa: E402
from mission_server.mavlink.server import MissionServer  # noqa: E402
from mission_server.mavlink.server_config import ServerConfig  # noqa: E402
from mission_server.missions.items import MissionItem  # noqa: E402
from sitl_stubs import StubVehicle  # noqa: E402
from sitl_stubs.lossy_proxy import LossyProxy  # noqa: E402
from tests.loopback import HOME, on_free_ports  # noqa: E402
from tests.resurvey_rig import TimedGcs  # noqa: E402


class RecordingStub(StubVehicle):
    """The stub vehicle, keeping in ``setpoint_walls`` the monotonic wall time of every
    SET_POSITION_TARGET_LOCAL_NED it received, in ``setpoint_times`` its simulated time then
    (vehicle seconds) and in ``setpoint_modes`` its mode then."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.setpoint_walls: list[float] = []
        self.setpoint_times: list[float] = []
        self.setpoint_modes: list[str] = []

    def _on_set_position_target_local_ned(self, msg: Any) -> None:
        self.setpoint_walls.append(time.monotonic())
        self.setpoint_times.append(self.sim.t)
        self.setpoint_modes.append(self.sim.mode.value)
        super()._on_set_position_target_local_ned(msg)


def max_gap(times: Sequence[float], start: float = -float("inf"), end: float = float("inf")) -> float:
    """Longest interval between consecutive times within [start, end] (0 with fewer than two)."""
    t = [x for x in times if start <= x <= end]
    return max((b - a for a, b in zip(t, t[1:])), default=0.0)


class FailureRig:
    """The recording stub (a thread) behind a lossy proxy, the server and its manager, a
    ground station (:class:`~tests.resurvey_rig.TimedGcs`). ``sent`` holds (monotonic time,
    message type) of everything the server sent to the vehicle on the manager's behalf
    (setpoints, commands); the server's own 1 Hz HEARTBEAT is not in it. ``status_rate_hz``:
    the server's MISSION_CURRENT / HEARTBEAT stream (1 Hz as ``serve`` has it)."""

    def __init__(self, settings: ManagerSettings, speedup: float = 2.0, *, proxy: bool = True,
                 status_rate_hz: float = 1.0) -> None:
        self.sent: list[tuple[float, str]] = []

        def start(vp: int, gp: int) -> tuple[RecordingStub, LossyProxy | None, MissionServer, int]:
            stub = RecordingStub("quadrotor", f"udpin:127.0.0.1:{vp}", HOME, speedup).start()
            lossy = None
            try:
                target = vp
                if proxy:
                    lossy = LossyProxy(0, ("127.0.0.1", vp), drop=0.0, duplicate=0.0, reorder=0.0, seed=1).start()
                    target = lossy.port
                server = MissionServer(ServerConfig(vehicle=f"udpout:127.0.0.1:{target}",
                                                    gcs=f"udpin:127.0.0.1:{gp}", status_rate_hz=status_rate_hz))
                send = server.send_to_vehicle

                def recording_send(msg: Any) -> None:
                    self.sent.append((time.monotonic(), msg.get_type()))
                    send(msg)

                server.send_to_vehicle = recording_send  # type: ignore[method-assign]
                server.start()
            except BaseException:
                if lossy is not None:
                    lossy.stop()
                stub.stop()
                raise
            return stub, lossy, server, gp

        self.stub, self.proxy, self.server, self.gcs_port = on_free_ports(start, 2)
        gp = self.gcs_port
        self.manager = MissionManager(self.server, settings).attach().start()
        self.gcs: TimedGcs | None = None
        try:
            assert self.server.vehicle_seen.wait(15), "no heartbeat from the stub through the server"
            self.gcs = TimedGcs(gp)
            assert self.gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 15) is not None
            deadline = time.monotonic() + 10
            while self.manager.home() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            assert self.manager.home() is not None, "the manager never learnt the home position"
        except BaseException:
            self.close()
            raise

    def upload(self, mission: Sequence[MissionItem], fence: Sequence[MissionItem] = ()) -> None:
        for mt, items in ((0, mission), (1, fence), (2, ())):
            self.server.set_plan(mt, [MissionItem(**{**it.to_dict(), "mission_type": mt}) for it in items],
                                 notify=True)

    def cut(self) -> float:
        """The vehicle link goes silent both ways (100 % loss); returns the monotonic time."""
        assert self.proxy is not None
        self.proxy.set_faults("both", drop=1.0)
        return time.monotonic()

    def restore(self) -> float:
        assert self.proxy is not None
        self.proxy.set_faults("both", drop=0.0)
        return time.monotonic()

    def sent_between(self, start: float, end: float, kinds: Sequence[str]) -> list[tuple[float, str]]:
        return [(t, k) for t, k in list(self.sent) if start <= t <= end and k in kinds]

    def close(self) -> None:
        if self.gcs is not None:
            self.gcs.close()
        self.manager.stop()
        self.server.stop()
        if self.proxy is not None:
            self.proxy.stop()
        self.stub.stop()


class Watch:
    """Samples ``fn()`` every ``period`` wall seconds in a thread into ``values`` as
    (monotonic time, value) until :meth:`close`."""

    def __init__(self, fn: Any, period: float = 0.05) -> None:
        self.values: list[tuple[float, Any]] = []
        self._fn, self._period = fn, period
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            try:
                self.values.append((time.monotonic(), self._fn()))
            except Exception:  # noqa: BLE001 - a failed sample is skipped
                pass

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)


# --------------------------------------------------------------------------- process figures


def proc_rss_kib(pid: int) -> int:
    """Resident set size of a process in KiB (psutil when installed, else /proc/PID/status)."""
    try:
        import psutil  # type: ignore[import-not-found]

        return int(psutil.Process(pid).memory_info().rss // 1024)
    except ImportError:
        pass
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


def proc_fds(pid: int) -> int:
    """Open file descriptors of a process (entries of /proc/PID/fd)."""
    return len(os.listdir(f"/proc/{pid}/fd"))
