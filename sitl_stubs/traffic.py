"""Scripted air traffic: ADSB_VEHICLE reports for constant-velocity intruders.

    python -m sitl_stubs.traffic --mavlink udpout:127.0.0.1:14550 --home LAT,LON,ALT \\
        --intruder "east,north,up,v_east,v_north[,v_up][,start_s]" [--intruder ...] \\
        [--config intruders.yaml] [--rate HZ] [--speedup X] [--duration S]

stands in for an ADS-B receiver (MAVLink component MAV_COMP_ID_ADSB = 156, system
``--source-system``, default 1, as a receiver on board the vehicle): it sends one HEARTBEAT
(MAV_TYPE_ADSB) per wall second and, for every intruder, ADSB_VEHICLE reports at ``--rate``
reports per *scripted* second.

Script
------
An intruder is at (east, north, up) metres in the local frame around ``--home`` (x east,
y north, up = altitude above home; the same azimuthal equidistant projection as the stub
vehicle and the mission server) at script time ``start_s`` (default 0) and flies at the
constant velocity (v_east, v_north, v_up) m/s from then on:

    p(s) = p_start + v (s - start_s)      for start_s <= s (<= end_s, YAML only).

It is silent before ``start_s`` (not yet in range) and after ``end_s``. Script time runs
``--speedup`` times faster than wall time, ``s = speedup * (wall - wall_start)``, while the
reports keep the scripted velocities (as the stub vehicle's ``--speedup``); so the wall
rate of the reports is ``rate * speedup``. ``--duration`` is in script seconds; without it
the sender runs until SIGINT / SIGTERM.

Reports
-------
lat / lon (degE7, rounded) and altitude (mm AMSL = home altitude + up) of p(s) at the time
of sending; the course over ground is the azimuth of the geodesic leaving the position in
the direction of the local velocity (pyproj ``Geod``), in cdeg; hor_velocity and
ver_velocity in cm/s; tslc as scripted (default 0); callsign space padded to 8 characters
as real feeds do. Flags: VALID_COORDS, VALID_ALTITUDE, VALID_VELOCITY,
VERTICAL_VELOCITY_VALID, VALID_CALLSIGN, VALID_SQUAWK, SIMULATED, and VALID_HEADING when the
intruder moves horizontally (a still aircraft has no course).

YAML (``--config``)::

    intruders:
      - position: [east, north, up]       # m, at `start`
        velocity: [v_east, v_north]        # or [v_east, v_north, v_up], m/s
        start: 0                           # s of script time (default 0)
        end: 40                            # optional: silent afterwards (tests staleness)
        icao: 0xABC123                     # 24-bit address, int or hex string (default AA0001 + index)
        callsign: TEST1                    # up to 8 of A-Z 0-9 and space (default TRF001 + index)
        emitter_type: 1                    # ADSB_EMITTER_TYPE (default 1, light)
        altitude_type: geometric           # or pressure (ADSB_ALTITUDE_TYPE), default geometric
        squawk: 1200
        tslc: 0                            # s, the "time since last communication" reported

The process prints ``traffic sender ready on <url>: <n> intruder(s) ...`` once sending,
exits 0 after ``--duration``, 2 on bad arguments (the message names the flag or key) and
1 when the connection fails.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its dialect

import numpy as np
import yaml
from pymavlink import mavutil
from pyproj import Geod

from sitl_stubs.autopilot import DEFAULT_HOME
from sitl_stubs.geo import LocalFrame

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pymavlink was imported before us
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink
log = logging.getLogger("sitl_stubs.traffic")

__all__ = ["ScriptedIntruder", "TrafficSender", "adsb_message", "load_intruders", "main", "parse_intruder"]

MAV_COMP_ID_ADSB = mavlink.MAV_COMP_ID_ADSB  # 156
_GEOD = Geod(ellps="WGS84")
_STEP = 10.0  # m along the local velocity to find the course
_FLAGS = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE | mavlink.ADSB_FLAGS_VALID_VELOCITY
          | mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID | mavlink.ADSB_FLAGS_VALID_CALLSIGN
          | mavlink.ADSB_FLAGS_VALID_SQUAWK | mavlink.ADSB_FLAGS_SIMULATED)
_CALLSIGN_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ")
_ALTITUDE_TYPES = {"geometric": mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC,
                   "pressure": mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH,
                   "pressure_qnh": mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH}
DEFAULT_ICAO = 0xAA0001


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class ScriptedIntruder:
    """A constant-velocity intruder: at ``position`` (east, north, up) m at script time ``start``."""

    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    start: float = 0.0
    end: float | None = None
    icao: int = DEFAULT_ICAO
    callsign: str = "TRF001"
    emitter_type: int = mavlink.ADSB_EMITTER_TYPE_LIGHT
    altitude_type: int = mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC
    squawk: int = 1200
    tslc: int = 0

    def __post_init__(self) -> None:
        p, v = tuple(self.position), tuple(self.velocity)
        if len(p) != 3 or not all(_finite_number(c) for c in p):
            raise ValueError(f"position must be three finite numbers [east, north, up] m, got {self.position!r}")
        if len(v) == 2:
            v = (*v, 0.0)
        if len(v) != 3 or not all(_finite_number(c) for c in v):
            raise ValueError(f"velocity must be [v_east, v_north] or [v_east, v_north, v_up] finite m/s, "
                             f"got {self.velocity!r}")
        if math.hypot(v[0], v[1]) > 655.0 or abs(v[2]) > 327.0:
            raise ValueError(f"velocity {v!r} does not fit ADSB_VEHICLE (horizontal <= 655 m/s, vertical <= 327 m/s)")
        if not _finite_number(self.start) or self.start < 0:
            raise ValueError(f"start must be a number of seconds >= 0, got {self.start!r}")
        if self.end is not None and not (_finite_number(self.end) and self.end >= self.start):
            raise ValueError(f"end must be a number of seconds >= start ({self.start}), got {self.end!r}")
        if isinstance(self.icao, bool) or not isinstance(self.icao, int) or not 0 <= self.icao <= 0xFFFFFF:
            raise ValueError(f"icao must be a 24-bit address (0 to 0xFFFFFF), got {self.icao!r}")
        cs = str(self.callsign).upper()
        if len(cs) > 8 or not set(cs) <= _CALLSIGN_CHARS:
            raise ValueError(f"callsign must be up to 8 of A-Z, 0-9 and space, got {self.callsign!r}")
        for name, hi in (("emitter_type", 255), ("altitude_type", 1), ("squawk", 0xFFFF), ("tslc", 255)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or not 0 <= val <= hi:
                raise ValueError(f"{name} must be an integer from 0 to {hi}, got {val!r}")
        object.__setattr__(self, "position", tuple(float(c) for c in p))
        object.__setattr__(self, "velocity", tuple(float(c) for c in v))
        object.__setattr__(self, "start", float(self.start))
        object.__setattr__(self, "end", None if self.end is None else float(self.end))
        object.__setattr__(self, "callsign", cs)

    def active(self, s: float) -> bool:
        """Whether the intruder transmits at script time ``s``."""
        return self.start <= s and (self.end is None or s <= self.end)

    def state(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (east, north, up) and velocity at script time ``s``."""
        v = np.asarray(self.velocity)
        return np.asarray(self.position) + v * (s - self.start), v

    @classmethod
    def from_mapping(cls, data: Any, index: int = 0) -> ScriptedIntruder:
        """From a YAML entry; ValueError naming ``intruders[index].key``."""
        where = f"intruders[{index}]"
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: expected a mapping with position and velocity, got {type(data).__name__}")
        known = {"position", "velocity", "start", "end", "icao", "callsign", "emitter_type", "altitude_type",
                 "squawk", "tslc"}
        for key in data:
            if key not in known:
                raise ValueError(f"{where}.{key}: unknown key; known: {', '.join(sorted(known))}")
        for key in ("position", "velocity"):
            if key not in data:
                raise ValueError(f"{where}.{key}: missing")
        kw: dict[str, Any] = {"icao": DEFAULT_ICAO + index, "callsign": f"TRF{index + 1:03d}"}
        for key, value in data.items():
            if key in ("position", "velocity"):
                if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
                    raise ValueError(f"{where}.{key}: expected a list of numbers, got {value!r}")
                value = tuple(value)
            elif key == "icao" and isinstance(value, str):
                try:
                    value = int(value, 16)
                except ValueError:
                    raise ValueError(f"{where}.icao: expected a 24-bit address (int or hex), got {value!r}") from None
            elif key == "altitude_type" and isinstance(value, str):
                if value.lower() not in _ALTITUDE_TYPES:
                    raise ValueError(f"{where}.altitude_type: expected geometric or pressure, got {value!r}")
                value = _ALTITUDE_TYPES[value.lower()]
            elif key == "callsign":
                value = str(value)
            kw[key] = value
        try:
            return cls(**kw)
        except ValueError as exc:
            text = str(exc)
            key = text.split(" ", 1)[0]
            raise ValueError(f"{where}.{key}: {text}" if key in known else f"{where}: {text}") from None


def parse_intruder(text: str, index: int = 0) -> ScriptedIntruder:
    """``"east,north,up,v_east,v_north[,v_up][,start_s]"`` -> ScriptedIntruder (ValueError)."""
    parts = [p.strip() for p in str(text).split(",")]
    if not 5 <= len(parts) <= 7:
        raise ValueError(f"expected east,north,up,v_east,v_north[,v_up][,start_s] (5 to 7 numbers), got {text!r}")
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"expected numbers in east,north,up,v_east,v_north[,v_up][,start_s], got {text!r}") from None
    if not all(math.isfinite(n) for n in nums):
        raise ValueError(f"numbers must be finite, got {text!r}")
    vu = nums[5] if len(nums) > 5 else 0.0
    start = nums[6] if len(nums) > 6 else 0.0
    return ScriptedIntruder(tuple(nums[:3]), (nums[3], nums[4], vu), start=start,
                            icao=DEFAULT_ICAO + index, callsign=f"TRF{index + 1:03d}")


def load_intruders(path: str | Path, first_index: int = 0) -> list[ScriptedIntruder]:
    """Intruders of a YAML file (``intruders:`` list, or a bare list). ValueError naming the key."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise ValueError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"{p}: not valid YAML ({exc})") from None
    if isinstance(data, Mapping):
        unknown = set(data) - {"intruders"}
        if unknown:
            raise ValueError(f"{p}: {sorted(unknown)[0]}: unknown key; the file holds `intruders:`")
        data = data.get("intruders")
    if not isinstance(data, list) or not data:
        raise ValueError(f"{p}: intruders: expected a non-empty list of intruders")
    try:
        return [ScriptedIntruder.from_mapping(d, first_index + i) for i, d in enumerate(data)]
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


def adsb_message(frame: LocalFrame, intruder: ScriptedIntruder, s: float) -> Any:
    """The ADSB_VEHICLE report of ``intruder`` at script time ``s`` (see the module docstring)."""
    (e, n, u), v = intruder.state(s)
    lat, lon, alt = frame.to_global(n, e, -u)
    vh = math.hypot(v[0], v[1])
    flags = _FLAGS
    heading_cdeg = 0
    speed = 0.0
    if vh > 0.0:
        step = _STEP / vh
        lat2, lon2, _ = frame.to_global(n + v[1] * step, e + v[0] * step, -u)
        az, _, dist = _GEOD.inv(lon, lat, lon2, lat2)
        heading_cdeg = int(round((az % 360.0) * 100.0)) % 36000
        speed = vh * dist / _STEP      # true ground speed of the projected velocity
        flags |= mavlink.ADSB_FLAGS_VALID_HEADING
    return mavlink.MAVLink_adsb_vehicle_message(
        intruder.icao, int(round(lat * 1e7)), int(round(lon * 1e7)), intruder.altitude_type,
        int(round(alt * 1000.0)), heading_cdeg, min(int(round(speed * 100.0)), 0xFFFF),
        max(-0x8000, min(int(round(v[2] * 100.0)), 0x7FFF)), intruder.callsign.ljust(8).encode("ascii"),
        intruder.emitter_type, intruder.tslc, flags, intruder.squawk)


class TrafficSender:
    """Sends ADSB_VEHICLE reports of scripted intruders from a thread (``start`` / ``stop``).

    ``intruders``: ScriptedIntruder objects or ``"east,north,up,v_east,v_north[,v_up][,start_s]"``
    strings; ``rate`` reports per script second per intruder; ``speedup`` script seconds per
    wall second; ``duration`` script seconds (None: until ``stop``).
    """

    def __init__(self, url: str, home: Sequence[float], intruders: Sequence[ScriptedIntruder | str],
                 rate: float = 1.0, speedup: float = 1.0, *, duration: float | None = None,
                 source_system: int = 1) -> None:
        if len(home) != 3:
            raise ValueError(f"home must be (lat, lon, alt), got {home!r}")
        self.frame = LocalFrame(float(home[0]), float(home[1]), float(home[2]))
        items = [parse_intruder(it, i) if isinstance(it, str) else it for i, it in enumerate(intruders)]
        if not items:
            raise ValueError("no intruders to send")
        if not all(isinstance(it, ScriptedIntruder) for it in items):
            raise ValueError("intruders must be ScriptedIntruder objects or intruder strings")
        icaos = [it.icao for it in items]
        if len(set(icaos)) != len(icaos):
            dup = next(f"{i:06X}" for i in icaos if icaos.count(i) > 1)
            raise ValueError(f"two intruders have the ICAO address {dup}")
        for name, value in (("rate", rate), ("speedup", speedup)):
            if not (_finite_number(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if duration is not None and not (_finite_number(duration) and duration > 0):
            raise ValueError(f"duration must be a positive number of script seconds, got {duration!r}")
        if isinstance(source_system, bool) or not isinstance(source_system, int) or not 1 <= source_system <= 255:
            raise ValueError(f"source_system must be an integer from 1 to 255, got {source_system!r}")
        self.url = url
        self.intruders: tuple[ScriptedIntruder, ...] = tuple(items)
        self.rate = float(rate)
        self.speedup = float(speedup)
        self.duration = None if duration is None else float(duration)
        self.source_system = source_system
        self.sent: dict[int, int] = {it.icao: 0 for it in items}
        self.error: BaseException | None = None
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self._wall0 = 0.0

    def start(self) -> TrafficSender:
        """Open the connection and start sending (script time 0 is now). Raises OSError."""
        if self._thread is not None:
            raise RuntimeError("the traffic sender is already running")
        self._conn = mavutil.mavlink_connection(self.url, source_system=self.source_system,
                                                source_component=MAV_COMP_ID_ADSB)
        self._stop.clear()
        self.done.clear()
        self._wall0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="traffic-sender", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop sending and close the connection (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> TrafficSender:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def script_time(self) -> float:
        """Script seconds since ``start``."""
        return (time.monotonic() - self._wall0) * self.speedup

    def _run(self) -> None:
        period = 1.0 / self.rate
        next_send = [it.start for it in self.intruders]
        next_beat = 0.0
        try:
            while not self._stop.is_set():
                wall = time.monotonic()
                s = (wall - self._wall0) * self.speedup
                if self.duration is not None and s >= self.duration:
                    break
                if wall >= next_beat:
                    self._conn.mav.heartbeat_send(mavlink.MAV_TYPE_ADSB, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                  mavlink.MAV_STATE_ACTIVE)
                    next_beat = wall + 1.0
                for i, it in enumerate(self.intruders):
                    if s >= next_send[i]:
                        if it.active(s):
                            self._send(adsb_message(self.frame, it, s))
                            self.sent[it.icao] += 1
                        next_send[i] += period
                        if next_send[i] <= s:      # fell behind (loaded machine): no burst
                            next_send[i] = s + period
                while self._conn.recv_msg() is not None:  # drain whatever the peer sends
                    pass
                due = min([next_beat] + [self._wall0 + t / self.speedup for t in next_send])
                if self.duration is not None:
                    due = min(due, self._wall0 + self.duration / self.speedup)
                self._stop.wait(min(max(due - time.monotonic(), 0.0), 0.1))
        except Exception as exc:  # reported by the CLI / the caller
            log.exception("traffic sender failed")
            self.error = exc
        finally:
            self.done.set()

    def _send(self, msg: Any) -> None:
        try:
            self._conn.mav.send(msg)
        except OSError as exc:  # e.g. nobody listening yet on a connected UDP socket
            log.debug("traffic sender: send failed (%s)", exc)


# ----------------------------------------------------------------------------- CLI
def _triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT (three numbers), got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"expected LAT in [-90, 90], LON in [-180, 180], finite ALT, got {text!r}")
    return lat, lon, alt


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _intruder_text(text: str) -> str:
    try:
        parse_intruder(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sitl_stubs.traffic",
                                 description="Send ADSB_VEHICLE reports for scripted constant-velocity intruders.")
    ap.add_argument("--mavlink", default="udpout:127.0.0.1:14550", metavar="URL",
                    help="pymavlink connection string (default udpout:127.0.0.1:14550)")
    ap.add_argument("--home", type=_triple, default=DEFAULT_HOME, metavar="LAT,LON,ALT",
                    help="origin of the local frame: degrees, degrees, metres AMSL (default: the stub vehicle's)")
    ap.add_argument("--intruder", type=_intruder_text, action="append", default=[],
                    metavar="E,N,U,VE,VN[,VU][,START]",
                    help="an intruder at (E, N, U) m at script time START s (default 0), flying at "
                         "(VE, VN, VU) m/s; repeatable")
    ap.add_argument("--config", metavar="YAML", help="more intruders from a YAML file (see the module docstring)")
    ap.add_argument("--rate", type=_positive, default=1.0, metavar="HZ",
                    help="reports per script second per intruder (default 1)")
    ap.add_argument("--speedup", type=_positive, default=1.0, metavar="X",
                    help="script seconds per wall second (default 1)")
    ap.add_argument("--duration", type=_positive, default=None, metavar="S",
                    help="stop after S script seconds (default: run until interrupted)")
    ap.add_argument("--source-system", type=int, default=1, metavar="ID",
                    help="MAVLink system id of the reports (default 1, a receiver on the vehicle)")
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    return ap


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """``--intruder -100,5,...`` -> ``--intruder=-100,5,...``: argparse takes a value starting
    with '-' for an option unless it is a plain negative number."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in ("--intruder", "--home"):
            nxt = next(it, None)
            if nxt is not None and nxt.startswith("-") and len(nxt) > 1 and (nxt[1].isdigit() or nxt[1] == "."):
                out.append(f"{a}={nxt}")
                continue
            out.append(a)
            if nxt is not None:
                out.append(nxt)
            continue
        out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    intruders = [parse_intruder(text, i) for i, text in enumerate(args.intruder)]
    if args.config:
        try:
            intruders += load_intruders(args.config, first_index=len(intruders))
        except ValueError as exc:
            ap.error(f"argument --config: {exc}")
    if not intruders:
        ap.error("no intruders: give --intruder or --config")
    if not 1 <= args.source_system <= 255:
        ap.error(f"argument --source-system: expected 1 to 255, got {args.source_system}")
    try:
        sender = TrafficSender(args.mavlink, args.home, intruders, args.rate, args.speedup,
                               duration=args.duration, source_system=args.source_system)
    except ValueError as exc:
        ap.error(str(exc))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        sender.start()
    except (OSError, ValueError) as exc:
        print(f"error: cannot open {args.mavlink}: {exc}", file=sys.stderr)
        return 1
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: sender._stop.set())
    names = ", ".join(f"{it.icao:06X} {it.callsign}" for it in sender.intruders)
    print(f"traffic sender ready on {args.mavlink}: {len(intruders)} intruder(s) ({names}), "
          f"rate {args.rate:g} Hz, speedup {args.speedup:g}", flush=True)
    try:
        while not sender.done.wait(0.2):
            pass
    finally:
        sender.stop()
    if sender.error is not None:
        print(f"error: {sender.error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
