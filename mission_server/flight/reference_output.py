"""The reference the vehicle follows: :class:`ReferenceOutput` holds the plan being flown (a
:class:`~mission_server.flight.setpoints.PlanReference`) and its time 0, and streams it as
SET_POSITION_TARGET_LOCAL_NED at ``setpoint_rate`` per *vehicle* second (at least 10, at most
250 per wall second) from a thread of its own that never waits for the planner. The flight
loop, the replans and the traffic response replace the reference at once
(:meth:`ReferenceOutput.set`); nothing is sent while the vehicle link is lost."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from mission_server.flight.records import FlightRecord
from mission_server.flight.setpoints import PlanReference, SetpointStreamer, setpoint_message
from mission_server.flight.settings import ManagerSettings

__all__ = ["ReferenceOutput"]


class ReferenceOutput:
    """The reference and its setpoint stream.

    ``send(msg)`` puts a message on the vehicle link (it drops it when the link is lost),
    ``target()`` the vehicle's ids, ``link_lost()`` whether its link is lost, ``record()`` the
    flight record of the cycle flying (its ``stream_max_gap`` is updated when the stream
    stops). ``streamer``: the running :class:`SetpointStreamer`, None when not streaming."""

    def __init__(self, settings: ManagerSettings, telemetry: Any, send: Callable[[Any], None],
                 target: Callable[[], tuple[int, int]], link_lost: Callable[[], bool],
                 record: Callable[[], FlightRecord | None]) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self._send = send
        self._target = target
        self._link_lost = link_lost
        self._record = record
        self._lock = threading.Lock()
        self._reference: PlanReference | None = None
        self._t_start: float | None = None
        self.streamer: SetpointStreamer | None = None

    def set(self, ref: PlanReference | None, t_start: Any = "keep") -> None:
        """Replace the reference the setpoint stream samples (and its time 0, vehicle
        seconds, unless ``keep``) at once."""
        with self._lock:
            self._reference = ref
            if t_start != "keep":
                self._t_start = t_start

    @property
    def t_start(self) -> float | None:
        """The vehicle time of the reference's time 0 (None: plan time 0 until the switch)."""
        with self._lock:
            return self._t_start

    def start_streaming(self) -> None:
        """(Re)start the stream: each tick samples the reference at the vehicle's time now."""
        s, tel = self.settings, self.telemetry
        ts, tc = self._target()

        def make() -> Any:
            with self._lock:
                ref, t_start = self._reference, self._t_start
            now = tel.now()
            if ref is None or now is None or self._link_lost():  # no setpoints into the void
                return None
            t_plan = 0.0 if t_start is None else now - t_start
            return setpoint_message(ref.sample(t_plan), int(now * 1000.0), ts, tc, s.type_mask)

        def rate() -> float:
            return min(max(s.setpoint_rate * tel.speedup, 10.0), 250.0)

        self.stop_streaming()
        self.streamer = SetpointStreamer(self._send, make, rate).start()

    def stop_streaming(self) -> None:
        """Stop the stream (if any); the flight record keeps its longest gap between setpoints."""
        if self.streamer is not None:
            self.streamer.stop()
            rec = self._record()
            if rec is not None:
                rec.stream_max_gap = max(rec.stream_max_gap, self.streamer.max_interval)
            self.streamer = None
