"""A loopback UDP proxy that drops, duplicates, reorders and delays datagrams, for tests.

::

    client (udpout) ──► 127.0.0.1:LISTEN ══ proxy ══► TARGET (a server listening, udpin)
                    ◄──────────────────── proxy ◄────────

    proxy = LossyProxy(0, target=("127.0.0.1", 14550), drop=0.2, seed=7).start()
    mavsdk.add_any_connection(f"udpout://127.0.0.1:{proxy.port}")
    ...
    print(proxy.stats)
    proxy.stop()

or as a process::

    python -m sitl_stubs.lossy_proxy --listen 14551 --target 127.0.0.1:14550 \\
        --drop 0.2 --duplicate 0.05 --reorder 0.05 --seed 7 [--to-client drop=0.3]

The client sends first (a MAVLink ground station on ``udpout`` sends heartbeats): the proxy
learns the client's address from the first datagram it receives on the listening port and
sends the target's datagrams there (it follows the client if it later sends from another
address). Datagrams from the target before any client spoke are dropped and counted
(``no_client``). The proxy talks to the target from one socket of its own, so the target (a
``udpin`` server) sees one peer.

Faults, per direction (``to_target``: client -> target, ``to_client``: target -> client)
-------------------------------------------------------------------------------------------
For every datagram, in this order:

* with probability ``drop`` it is lost (nothing else happens to it);
* otherwise it is delivered after ``delay + U(0, jitter)`` seconds;
* with probability ``duplicate`` a second copy is delivered right after it;
* with probability ``reorder`` it is held back and delivered just after the next datagram of
  the same direction (the two swap places), or after ``reorder_hold`` seconds if no other
  datagram comes first.

Each direction draws from its own random generator, seeded from ``(seed, direction)``, and
every datagram consumes the same number of draws whatever happens to it. So the fate of the
k-th datagram of a direction depends only on the seed and k: a run that sends the same
datagrams in the same order meets exactly the same faults (what a closed loop sends still
depends on timing). ``selector(datagram) -> bool`` limits the faults to the datagrams it
selects (the others pass untouched and draw nothing), e.g. :func:`mavlink_selector` to
aim at the mission protocol only. Faults can be changed while the proxy runs
(:meth:`LossyProxy.set_faults`), e.g. to cut a link and bring it back.
"""

from __future__ import annotations

import argparse
import heapq
import math
import random
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace

from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "DIRECTIONS",
    "Faults",
    "DirectionStats",
    "ProxyStats",
    "LossyProxy",
    "ProxyError",
    "mavlink_msgid",
    "mavlink_selector",
    "main",
]

DIRECTIONS = ("to_target", "to_client")
"""``to_target``: datagrams from the client to the target; ``to_client``: the way back."""

DEFAULT_REORDER_HOLD_S = 0.05
_MAX_DATAGRAM = 65535
_TICK_S = 0.02  # longest sleep of the worker: bounds how long stop() waits

Selector = Callable[[bytes], bool]


class ProxyError(ValueError):
    """A proxy setting that cannot be used (the message names it)."""


def _probability(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ProxyError(f"{name} must be a probability in [0, 1], got {value!r}") from None
    if not 0.0 <= v <= 1.0:  # NaN fails this too
        raise ProxyError(f"{name} must be a probability in [0, 1], got {value!r}")
    return v


def _seconds(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ProxyError(f"{name} must be a number of seconds >= 0, got {value!r}") from None
    if not (v >= 0.0 and math.isfinite(v)):
        raise ProxyError(f"{name} must be a number of seconds >= 0, got {value!r}")
    return v


@dataclass(frozen=True)
class Faults:
    """What happens to the datagrams of one direction (see the module docstring)."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            object.__setattr__(self, name, _probability(name, getattr(self, name)))
        for name in ("delay", "jitter"):
            object.__setattr__(self, name, _seconds(name, getattr(self, name)))

    @classmethod
    def parse(cls, text: str, base: Faults | None = None) -> Faults:
        """``"drop=0.2,duplicate=0.05"`` -> Faults (keys not given are taken from ``base``)."""
        values = asdict(base) if base is not None else {}
        known = [f.name for f in fields(cls)]
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = part.partition("=")
            key = key.strip()
            if not sep or key not in known:
                raise ProxyError(f"bad fault setting {part!r}: expected KEY=VALUE with KEY one of "
                                 f"{', '.join(known)}")
            try:
                values[key] = float(value)
            except ValueError:
                raise ProxyError(f"bad fault setting {part!r}: {value!r} is not a number") from None
        return cls(**values)

    def describe(self) -> str:
        return (f"drop {self.drop:g}, duplicate {self.duplicate:g}, reorder {self.reorder:g}, "
                f"delay {self.delay:g} s, jitter {self.jitter:g} s")


@dataclass
class DirectionStats:
    """Counters of one direction. ``received`` = forwarded datagrams + dropped + no_client
    (+ those still queued); ``sent`` counts copies put on the wire (duplicates included)."""

    received: int = 0
    sent: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    passed_unselected: int = 0
    no_client: int = 0
    send_errors: int = 0
    bytes_received: int = 0

    @property
    def loss_rate(self) -> float:
        """Share of the selected datagrams that were dropped."""
        selected = self.received - self.passed_unselected
        return self.dropped / selected if selected else 0.0


@dataclass
class ProxyStats:
    """A snapshot of the proxy counters; ``str()`` gives a one-line summary per direction."""

    to_target: DirectionStats = field(default_factory=DirectionStats)
    to_client: DirectionStats = field(default_factory=DirectionStats)
    client: tuple[str, int] | None = None
    foreign: int = 0
    """Datagrams that reached the target-side socket from another address than the target."""

    def direction(self, name: str) -> DirectionStats:
        if name not in DIRECTIONS:
            raise ProxyError(f"direction must be one of {DIRECTIONS}, got {name!r}")
        return getattr(self, name)

    def as_dict(self) -> dict:
        return {"to_target": asdict(self.to_target), "to_client": asdict(self.to_client),
                "client": self.client, "foreign": self.foreign}

    def __str__(self) -> str:
        lines = []
        for name in DIRECTIONS:
            s = self.direction(name)
            lines.append(f"{name}: {s.received} received, {s.dropped} dropped "
                         f"({100 * s.loss_rate:.1f}%), {s.duplicated} duplicated, "
                         f"{s.reordered} reordered, {s.sent} sent"
                         + (f", {s.no_client} before any client" if s.no_client else "")
                         + (f", {s.send_errors} send errors" if s.send_errors else ""))
        return "; ".join(lines)


class _Direction:
    """Fault injection state of one direction (used by the worker thread only, except
    ``faults`` which :meth:`LossyProxy.set_faults` replaces under the proxy lock)."""

    def __init__(self, name: str, faults: Faults, seed: object) -> None:
        self.name = name
        self.faults = faults
        self.rng = random.Random(f"{seed}/{name}")
        self.stats = DirectionStats()
        self.held: tuple[bytes, int, float] | None = None  # (datagram, copies, deadline)


class LossyProxy:
    """UDP proxy between a client that sends first and a listening target (module docstring).

    ``listen_port`` 0 picks a free port (read :attr:`port`). ``drop``, ``duplicate``,
    ``reorder``, ``delay``, ``jitter`` apply to both directions unless ``to_target`` /
    ``to_client`` give a :class:`Faults` of their own. Raises :class:`ProxyError` for
    unusable settings; :meth:`start` raises ``OSError`` if the port cannot be bound.
    """

    def __init__(
        self,
        listen_port: int,
        target: tuple[str, int],
        drop: float = 0.2,
        duplicate: float = 0.05,
        reorder: float = 0.05,
        delay: float = 0.0,
        seed: int | str = 0,
        *,
        jitter: float = 0.0,
        to_target: Faults | None = None,
        to_client: Faults | None = None,
        listen_host: str = "127.0.0.1",
        reorder_hold: float = DEFAULT_REORDER_HOLD_S,
        selector: Selector | None = None,
    ) -> None:
        if isinstance(listen_port, bool) or not isinstance(listen_port, int) \
                or not 0 <= listen_port <= 65535:
            raise ProxyError(f"listen_port must be an integer 0..65535 (0: any free port), "
                             f"got {listen_port!r}")
        try:
            host, port = target
        except (TypeError, ValueError):
            raise ProxyError(f"target must be a (host, port) pair, got {target!r}") from None
        if not isinstance(host, str) or not host:
            raise ProxyError(f"target host must be a non-empty string, got {host!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise ProxyError(f"target port must be an integer 1..65535, got {port!r}")
        if not isinstance(seed, (int, str)) or isinstance(seed, bool):
            raise ProxyError(f"seed must be an integer or a string, got {seed!r}")
        both = Faults(drop, duplicate, reorder, delay, jitter)
        for name, given in (("to_target", to_target), ("to_client", to_client)):
            if given is not None and not isinstance(given, Faults):
                raise ProxyError(f"{name} must be a Faults(...), got {given!r}")
        self.listen_host = listen_host
        self.target = (host, port)
        self.seed = seed
        self.reorder_hold = _seconds("reorder_hold", reorder_hold)
        self.selector = selector
        self._dirs = {
            "to_target": _Direction("to_target", to_target or both, seed),
            "to_client": _Direction("to_client", to_client or both, seed),
        }
        self._requested_port = listen_port
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._client_sock: socket.socket | None = None
        self._target_sock: socket.socket | None = None
        self._client: tuple[str, int] | None = None
        self._foreign = 0
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._counter = 0
        self.port: int = listen_port
        """The port clients send to (known once started when ``listen_port`` was 0)."""

    # ------------------------------------------------------------------ life cycle
    def start(self) -> LossyProxy:
        if self._thread is not None:
            raise RuntimeError("the proxy is already running")
        client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        target_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            client_sock.bind((self.listen_host, self._requested_port))
            target_sock.bind((self.listen_host, 0))
        except OSError:
            client_sock.close()
            target_sock.close()
            raise
        for s in (client_sock, target_sock):
            s.setblocking(False)
        self._client_sock, self._target_sock = client_sock, target_sock
        self.port = client_sock.getsockname()[1]
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"lossy-proxy-{self.port}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the worker and close both sockets (idempotent). Queued datagrams are lost."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        for s in (self._client_sock, self._target_sock):
            if s is not None:
                s.close()
        self._client_sock = self._target_sock = None

    def __enter__(self) -> LossyProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ settings and counters
    def faults(self, direction: str) -> Faults:
        return self._direction(direction).faults

    def set_faults(self, direction: str, faults: Faults | None = None, **changes: float) -> Faults:
        """Replace the faults of ``direction`` (``"to_target"``, ``"to_client"`` or ``"both"``),
        by a :class:`Faults` or by keyword changes (``set_faults("both", drop=1.0)`` cuts
        the link). Takes effect from the next datagram. Returns the new faults (of the last
        direction changed)."""
        names = DIRECTIONS if direction == "both" else (direction,)
        new = None
        with self._lock:
            for name in names:
                d = self._direction(name)
                new = faults if faults is not None else replace(d.faults, **changes)
                if not isinstance(new, Faults):
                    raise ProxyError(f"faults must be a Faults(...), got {new!r}")
                d.faults = new
        assert new is not None
        return new

    @property
    def client(self) -> tuple[str, int] | None:
        """Address of the client, once it has sent something."""
        return self._client

    @property
    def stats(self) -> ProxyStats:
        """A consistent snapshot of the counters."""
        with self._lock:
            return ProxyStats(to_target=replace(self._dirs["to_target"].stats),
                              to_client=replace(self._dirs["to_client"].stats),
                              client=self._client, foreign=self._foreign)

    def _direction(self, name: str) -> _Direction:
        try:
            return self._dirs[name]
        except KeyError:
            raise ProxyError(f"direction must be one of {DIRECTIONS} (or 'both'), got {name!r}") from None

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        assert self._client_sock is not None and self._target_sock is not None
        socks = [self._client_sock, self._target_sock]
        while not self._stop.is_set():
            now = time.monotonic()
            wait = _TICK_S
            if self._queue:
                wait = min(wait, max(0.0, self._queue[0][0] - now))
            for d in self._dirs.values():
                if d.held is not None:
                    wait = min(wait, max(0.0, d.held[2] - now))
            try:
                readable, _, _ = select.select(socks, [], [], wait)
            except (OSError, ValueError):  # closed under our feet by stop()
                break
            for sock in readable:
                self._drain(sock)
            self._release_expired(time.monotonic())
            self._deliver_due(time.monotonic())

    def _drain(self, sock: socket.socket) -> None:
        for _ in range(256):  # bounded: a flood cannot starve the delivery of due datagrams
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on a later receive
                return
            now = time.monotonic()
            if sock is self._client_sock:
                with self._lock:
                    self._client = (addr[0], addr[1])
                self._inject("to_target", data, now)
            else:
                if (addr[0], addr[1]) != self._resolved_target():
                    with self._lock:
                        self._foreign += 1
                    continue
                self._inject("to_client", data, now)

    def _resolved_target(self) -> tuple[str, int]:
        host, port = self.target
        if host == "localhost":
            host = "127.0.0.1"
        return host, port

    def _inject(self, name: str, data: bytes, now: float) -> None:
        with self._lock:
            d = self._dirs[name]
            faults = d.faults
            d.stats.received += 1
            d.stats.bytes_received += len(data)
            if name == "to_client" and self._client is None:
                d.stats.no_client += 1
                return
        if self.selector is not None:
            try:
                selected = bool(self.selector(data))
            except Exception:
                selected = True
            if not selected:
                with self._lock:
                    d.stats.passed_unselected += 1
                self._schedule(name, data, now)
                return
        # always five draws per datagram: its fate depends only on (seed, direction, index)
        r_drop, r_dup, r_reorder, r_jitter, r_dup_jitter = (d.rng.random() for _ in range(5))
        if r_drop < faults.drop:
            with self._lock:
                d.stats.dropped += 1
            return
        due = now + faults.delay + faults.jitter * r_jitter
        copies = [due]
        if r_dup < faults.duplicate:
            copies.append(due + faults.jitter * r_dup_jitter * 0.1)
            with self._lock:
                d.stats.duplicated += 1
        if r_reorder < faults.reorder and d.held is None:
            with self._lock:
                d.stats.reordered += 1
            d.held = (data, len(copies), now + faults.delay + max(self.reorder_hold, faults.jitter))
            return
        for t in copies:
            self._schedule(name, data, t)
        if d.held is not None:  # the held datagram (and its copies) go right after this one
            self._release(name, d, max(copies) + 1e-6)

    def _release(self, name: str, d: _Direction, due: float) -> None:
        assert d.held is not None
        held, n, _ = d.held
        d.held = None
        for _ in range(n):
            self._schedule(name, held, due)

    def _release_expired(self, now: float) -> None:
        for name, d in self._dirs.items():
            if d.held is not None and now >= d.held[2]:
                self._release(name, d, now)

    def _schedule(self, name: str, data: bytes, due: float) -> None:
        self._counter += 1
        heapq.heappush(self._queue, (due, self._counter, name, data))

    def _deliver_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, name, data = heapq.heappop(self._queue)
            self._send(name, data)

    def _send(self, name: str, data: bytes) -> None:
        d = self._dirs[name]
        try:
            if name == "to_target":
                assert self._target_sock is not None
                self._target_sock.sendto(data, self.target)
            else:
                client = self._client
                assert self._client_sock is not None and client is not None
                self._client_sock.sendto(data, client)
        except OSError:
            with self._lock:
                d.stats.send_errors += 1
            return
        with self._lock:
            d.stats.sent += 1


# ---------------------------------------------------------------------------
# MAVLink helpers


def mavlink_msgid(datagram: bytes) -> int | None:
    """Message id of the first MAVLink frame in ``datagram`` (v2 ``0xFD`` or v1 ``0xFE``
    start byte), None if it is not MAVLink."""
    if len(datagram) >= 10 and datagram[0] == mavlink.PROTOCOL_MARKER_V2:
        return datagram[7] | (datagram[8] << 8) | (datagram[9] << 16)
    if len(datagram) >= 6 and datagram[0] == mavlink.PROTOCOL_MARKER_V1:
        return datagram[5]
    return None


MISSION_PROTOCOL_MSGIDS = frozenset({
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_PARTIAL_LIST, mavlink.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST,
    mavlink.MAVLINK_MSG_ID_MISSION_ITEM, mavlink.MAVLINK_MSG_ID_MISSION_REQUEST,
    mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_MISSION_COUNT,
    mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, mavlink.MAVLINK_MSG_ID_MISSION_ACK,
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT, mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT})
"""MISSION_REQUEST_PARTIAL_LIST .. MISSION_ITEM_INT: the messages of the mission protocol
(MISSION_CURRENT 42 and MISSION_ITEM_REACHED 46, which are telemetry, excluded)."""


def mavlink_selector(msgids: Iterable[int] = MISSION_PROTOCOL_MSGIDS) -> Selector:
    """A ``selector`` that applies the faults only to MAVLink frames with these ids."""
    wanted = frozenset(int(m) for m in msgids)

    def select_(datagram: bytes) -> bool:
        return mavlink_msgid(datagram) in wanted

    return select_


# ---------------------------------------------------------------------------
# command line


def _address(text: str, default_host: str | None = None) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        if default_host is None:
            raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
        host, port = default_host, text
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be an integer, got {port!r} in {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {p} in {text!r}")
    return host or "127.0.0.1", p


def _listen(text: str) -> tuple[str, int]:
    return _address(text, default_host="127.0.0.1")


def _target(text: str) -> tuple[str, int]:
    host, port = _address(text)
    if port == 0:
        raise argparse.ArgumentTypeError(f"the target port cannot be 0 in {text!r}")
    return host, port


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m sitl_stubs.lossy_proxy",
        description="Loopback UDP proxy that drops, duplicates, reorders and delays datagrams "
                    "between a client that sends first and a listening target.")
    ap.add_argument("--listen", type=_listen, required=True, metavar="[HOST:]PORT",
                    help="address the client sends to (HOST default 127.0.0.1; PORT 0: any)")
    ap.add_argument("--target", type=_target, required=True, metavar="HOST:PORT",
                    help="address of the listening server (e.g. the mission server's --gcs)")
    ap.add_argument("--drop", type=float, default=0.2, metavar="P",
                    help="probability that a datagram is lost (default 0.2)")
    ap.add_argument("--duplicate", type=float, default=0.05, metavar="P",
                    help="probability that a datagram is delivered twice (default 0.05)")
    ap.add_argument("--reorder", type=float, default=0.05, metavar="P",
                    help="probability that a datagram swaps places with the next (default 0.05)")
    ap.add_argument("--delay", type=float, default=0.0, metavar="S",
                    help="fixed latency in seconds (default 0)")
    ap.add_argument("--jitter", type=float, default=0.0, metavar="S",
                    help="extra random latency, uniform in [0, S] (default 0)")
    ap.add_argument("--seed", default="0", help="seed of the fault generators (default 0)")
    ap.add_argument("--to-target", metavar="KEY=V,...", default="",
                    help="override for the client -> target direction, e.g. drop=0.3,delay=0.01")
    ap.add_argument("--to-client", metavar="KEY=V,...", default="",
                    help="override for the target -> client direction")
    ap.add_argument("--only-mission", action="store_true",
                    help="apply the faults to MAVLink mission protocol frames only")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="stop after S seconds (default: run until SIGINT/SIGTERM)")
    ap.add_argument("--stats-every", type=float, default=0.0, metavar="S",
                    help="print the counters every S seconds (default: only at the end)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    seed: int | str = int(args.seed) if args.seed.lstrip("-").isdigit() else args.seed
    try:
        both = Faults(args.drop, args.duplicate, args.reorder, args.delay, args.jitter)
        proxy = LossyProxy(
            args.listen[1], args.target, seed=seed, listen_host=args.listen[0],
            to_target=Faults.parse(args.to_target, both), to_client=Faults.parse(args.to_client, both),
            selector=mavlink_selector() if args.only_mission else None)
        if args.duration is not None:
            _seconds("--duration", args.duration)
        if args.stats_every:
            _seconds("--stats-every", args.stats_every)
    except ProxyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        proxy.start()
    except OSError as exc:
        print(f"error: cannot listen on {args.listen[0]}:{args.listen[1]}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    done = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: done.set())
    print(f"lossy proxy listening on {proxy.listen_host}:{proxy.port} -> "
          f"{proxy.target[0]}:{proxy.target[1]} (seed {seed!r}; to_target: "
          f"{proxy.faults('to_target').describe()}; to_client: {proxy.faults('to_client').describe()})",
          flush=True)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    next_stats = time.monotonic() + args.stats_every if args.stats_every else None
    try:
        while not done.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if next_stats is not None and now >= next_stats:
                print(f"stats: {proxy.stats}", flush=True)
                next_stats = now + args.stats_every
            if not proxy.running:
                print("error: the proxy thread stopped", file=sys.stderr)
                return 1
            done.wait(0.1)
    finally:
        proxy.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"stats: {proxy.stats}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
