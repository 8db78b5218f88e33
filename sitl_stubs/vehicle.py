"""Command line of the stub vehicle.

    python -m sitl_stubs.vehicle --model quadrotor|car|double_integrator \\
        --mavlink udpin:127.0.0.1:14560 --home LAT,LON,ALT [--speedup X] [--autopilot px4|ardupilot]

runs a MAVLink 2 autopilot (system 1, component 1) that MAVSDK and QGroundControl accept
as a PX4 vehicle, flying the planner's own dynamics (see :mod:`sitl_stubs.autopilot`).
``--autopilot ardupilot`` makes it an ArduCopter instead (quadrotor only: ArduCopter's modes,
GUIDED for setpoints, take-off altitude above home, GUID_TIMEOUT; :mod:`sitl_stubs.ardupilot_modes`).
With ``udpin:`` the stub binds the address and answers every client that has sent it
something: MAVSDK connects with ``udpout://127.0.0.1:14560``, pymavlink with
``udpout:127.0.0.1:14560``, QGroundControl through a UDP comm link with that server
address. ``--mavlink udpout:127.0.0.1:14550`` instead sends to a listening ground station
(QGroundControl's default port).

``--speedup X`` runs simulated time X times faster than wall time; telemetry keeps its wall
clock rates while ``time_boot_ms`` counts simulated time, and the offboard failsafe fires
after ``--offboard-timeout`` (default 1) *simulated* seconds without a setpoint, i.e.
``1 / X`` wall seconds: stream setpoints faster than X per wall second.

The process prints one line ``stub vehicle <model> ready on <url>`` once it listens, and
exits on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence

from sitl_stubs.autopilot import DEFAULT_HOME, StubVehicle
from sitl_stubs.models import MODEL_NAMES


def _triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT (three numbers), got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT (three numbers), got {text!r}") from None
    return lat, lon, alt


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m sitl_stubs.vehicle",
        description="Stub PX4-like MAVLink vehicle flying the planner's vehicle dynamics.")
    ap.add_argument("--model", choices=MODEL_NAMES, default="quadrotor",
                    help="vehicle dynamics (default: quadrotor)")
    ap.add_argument("--mavlink", default="udpin:127.0.0.1:14560", metavar="URL",
                    help="pymavlink connection string (default: udpin:127.0.0.1:14560)")
    ap.add_argument("--home", type=_triple, default=DEFAULT_HOME, metavar="LAT,LON,ALT",
                    help="home / local origin: degrees, degrees, metres AMSL "
                         f"(default: {','.join(str(v) for v in DEFAULT_HOME)})")
    ap.add_argument("--speedup", type=_positive, default=1.0, metavar="X",
                    help="simulated seconds per wall second (default 1)")
    ap.add_argument("--scenario", metavar="YAML",
                    help="take the vehicle parameters from this scenario "
                         "(default: the embedded ws1-<model>-phi1.yaml)")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                    help="the autopilot the stub plays: px4 (default) or ardupilot (ArduCopter)")
    ap.add_argument("--offboard-timeout", type=_positive, default=None, metavar="S",
                    help="simulated seconds without a setpoint before the offboard "
                         "failsafe holds position (default 1, PX4's COM_OF_LOSS_T; "
                         "ardupilot: GUID_TIMEOUT, default 3)")
    ap.add_argument("--physics-rate", type=_positive, default=100.0, metavar="HZ",
                    help="physics steps per simulated second (default 100)")
    ap.add_argument("--heading", type=float, default=90.0, metavar="DEG",
                    help="initial heading, degrees clockwise from north (default 90: east)")
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        stub = StubVehicle(args.model, args.mavlink, args.home, args.speedup,
                           scenario=args.scenario, offboard_timeout=args.offboard_timeout or 1.0,
                           physics_rate=args.physics_rate, heading_deg=args.heading,
                           autopilot=args.autopilot)
        if args.autopilot == "ardupilot" and args.offboard_timeout is not None:
            stub.sim.offboard_timeout = args.offboard_timeout
        stub.start()
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print(f"stub vehicle {args.model} ready on {stub.url} (speedup {args.speedup:g})",
          flush=True)
    try:
        while not done.wait(0.5):
            if not stub.running:
                break
    finally:
        stub.stop()
    if stub.error is not None:
        print(f"error: {stub.error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
