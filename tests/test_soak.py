"""Soak: a resurvey loop under repeated uploads, starts and clears, with the
server's memory and open files steady and no accepted plan lost.

Processes on 127.0.0.1 with free ports, every wait bounded, every process stopped at the end:
the stub vehicle (``python -m sitl_stubs.vehicle``, speedup 4), ``python -m mission_server
serve --resurvey --state-dir D`` and a pymavlink ground station (this process). For
``MTL_SOAK_SECONDS`` (default 40) wall seconds, and at least 6 cycles (a slow machine goes on
for up to 120 s more), the ground station: uploads a one-task mission
and starts the loop; at every cycle start uploads another mission (accepted for the next cycle)
and downloads it back (it must equal what was sent, opaque id included), and asks for a start
(refused while flying: TEMPORARILY_REJECTED); every fourth cycle it clears the mission (the loop
ends with that cycle, the vehicle holds) and starts again with a new upload. Every 5 s the
resident memory (psutil if installed, else /proc/PID/status VmRSS), the open file descriptors
(/proc/PID/fd) and the threads of the server process are sampled: after a warm-up (the first
two cycles, and at least 15 s: the server's memory settles within ~10 s) they must stay within
bounds; the figures are printed.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from mission_server.flight.start_gate import REPEAT_WINDOW
from mission_server.mavlink.state_store import StateStore
from mission_server.missions.items import MissionItem, MissionResult
from tests.durability_rig import ServeProcess, download, same_items, upload
from tests.failures_rig import proc_fds, proc_rss_kib
from tests.loopback import Gcs, free_udp_port, one_task_mission
from tests.resurvey_rig import StubProcess

SOAK_SECONDS = float(os.environ.get("MTL_SOAK_SECONDS", "40"))
MIN_CYCLES = 6
EXTRA_SECONDS = 120.0  # at most this much longer than SOAK_SECONDS to reach MIN_CYCLES
WARM_UP_SECONDS = 15.0
RSS_GROWTH_MIB = 25.0   # after the warm-up
FD_GROWTH = 4
THREAD_GROWTH = 4

POINTS = [(2.5, 0.0), (0.0, 2.5), (-2.0, 1.0), (1.5, -2.0), (-1.5, -1.5), (2.0, 2.0)]


def _threads(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    return -1


class _Texts:
    """STATUSTEXTs of a ground station, read incrementally (MAVLink 2 chunks joined)."""

    def __init__(self, gcs: Gcs) -> None:
        self.gcs, self.i, self.pending, self.all = gcs, 0, {}, []
        self.queue: list[str] = []  # read, not yet consumed by :meth:`next`

    def next(self, pred) -> str | None:
        """The first text not consumed yet that satisfies ``pred`` (consumed with the ones
        before it), or None."""
        self.queue.extend(self.poll())
        for i, t in enumerate(self.queue):
            if pred(t):
                del self.queue[: i + 1]
                return t
        self.queue.clear()
        return None

    def poll(self) -> list[str]:
        msgs = self.gcs.msgs
        n = len(msgs)
        new = []
        for m in msgs[self.i:n]:
            if m.get_type() != "STATUSTEXT":
                continue
            sid = int(getattr(m, "id", 0) or 0)
            if not sid:
                new.append(m.text)
                continue
            self.pending.setdefault(sid, []).append(m.text)
            if len(m.text) < 50:
                new.append("".join(self.pending.pop(sid)))
        self.i = n
        self.all.extend(new)
        return new


def _ack(gcs: Gcs, start: int, command: int, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for m in list(gcs.msgs)[start:]:
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return m
        time.sleep(0.02)
    return None


@pytest.mark.slow
def test_soak_resurvey_with_uploads_starts_and_clears_keeps_memory_and_files_steady(tmp_path):
    vp, gp = free_udp_port(), free_udp_port()
    state = tmp_path / "state"
    cfg = tmp_path / "serve.yaml"
    cfg.write_text("mission_spec:\n  dt: 1.0\nmission_manager:\n  preplan_delay: 0.2\n  time_limit: 15\n"
                   "  end_action: hold\n")
    stub = StubProcess(vp, 4.0, tmp_path / "stub.log")
    serve = gcs = None
    samples: list[tuple[float, int, int, int]] = []  # (t, rss KiB, fds, threads)
    uploads = downloads_ok = starts = refused_starts = clears = loops = 0
    try:
        assert stub.wait_ready(30), stub.output()
        serve = ServeProcess(["--vehicle", f"udpout:127.0.0.1:{vp}", "--gcs", f"udpin:127.0.0.1:{gp}",
                              "--state-dir", str(state), "--resurvey", "--config", str(cfg), "--log-level", "WARNING"],
                             tmp_path / "serve.log")
        pid = serve.proc.pid
        gcs = Gcs(gp)
        assert gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 60), serve.output()
        texts = _Texts(gcs)
        t0 = time.monotonic()
        next_sample = t0
        variant = 0

        def put(mission: list[MissionItem]) -> None:
            nonlocal uploads, downloads_ok
            result, opaque = upload(gcs, mission)
            assert result == MissionResult.ACCEPTED, (result, texts.all[-5:])
            uploads += 1
            items, got = download(gcs, 0)
            assert same_items(items, mission) and got == opaque, (len(items), got, opaque)  # nothing lost
            downloads_ok += 1

        def sample() -> None:
            samples.append((time.monotonic() - t0, proc_rss_kib(pid), proc_fds(pid), _threads(pid)))

        def wait_for(pred, timeout: float) -> str:
            nonlocal next_sample
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                t = texts.next(pred)
                if t is not None:
                    return t
                if time.monotonic() >= next_sample:
                    sample()
                    next_sample += 5.0
                assert serve.proc.poll() is None, serve.output()[-3000:]
                time.sleep(0.05)
            raise AssertionError(f"no such STATUSTEXT within {timeout} s; last: {texts.all[-8:]}")

        cycles_done = 0
        warm_until = None  # seconds since t0 when the warm-up is over

        def soaking() -> bool:
            elapsed = time.monotonic() - t0
            return (elapsed < SOAK_SECONDS or cycles_done < MIN_CYCLES) and elapsed < SOAK_SECONDS + EXTRA_SECONDS

        while soaking():
            # a new loop: upload, plan, start
            put(one_task_mission(*POINTS[variant % len(POINTS)]))
            variant += 1
            wait_for(lambda t: t.startswith("plan found"), 60)
            n = len(gcs.msgs)
            gcs.command(300, 0, 0)
            ack = _ack(gcs, n, 300, 10)
            assert ack is not None and ack.result in (0, 5), ack  # ACCEPTED / IN_PROGRESS
            starts += 1
            loops += 1
            in_loop = 0
            while True:
                t = wait_for(lambda t: (t.startswith("cycle ") and " start: " in t) or t.startswith("resurvey ends"),
                             90)
                if t.startswith("resurvey ends"):
                    break
                in_loop += 1
                # a start while flying is refused, the loop goes on; the same start within
                # REPEAT_WINDOW of the flight's start is a retransmission and gets its answer
                # again, so the first cycle's is sent after that window
                if in_loop == 1:
                    time.sleep(REPEAT_WINDOW + 0.3)
                n = len(gcs.msgs)
                gcs.command(300, 0, 0)
                ack = _ack(gcs, n, 300, 10)
                assert ack is not None and ack.result == 1, ack  # TEMPORARILY_REJECTED
                refused_starts += 1
                if in_loop >= 4 or not soaking():
                    n = len(gcs.msgs)
                    gcs.conn.mav.mission_clear_all_send(1, 1, 0)
                    ack = gcs.wait(lambda m: m.get_type() == "MISSION_ACK" and m.mission_type == 0, 10)
                    assert ack is not None and ack.type == 0, ack
                    clears += 1
                    assert download(gcs, 0)[0] == []  # the clear was accepted: the plan is empty
                else:
                    put(one_task_mission(*POINTS[variant % len(POINTS)]))  # for the next cycle
                    variant += 1
                done = wait_for(lambda t: t.startswith("cycle ") and " complete: " in t, 90)
                assert "spec satisfied" in done, done
                cycles_done += 1
                if cycles_done == 2:
                    warm_until = max(WARM_UP_SECONDS, time.monotonic() - t0)
            wait_for(lambda t: t.startswith("holding at the end of the mission"), 30)
        sample()
        duration = time.monotonic() - t0
        assert serve.interrupt(20) == 0, serve.output()[-3000:]
        recs = StateStore(state).records("cycle")
        assert len(recs) == cycles_done and all(r["satisfied"] for r in recs), [r["message"] for r in recs]
        # the figures
        warm = next((i for i, s in enumerate(samples) if warm_until is not None and s[0] >= warm_until), 0)
        base = samples[warm]
        rss_max = max(s[1] for s in samples[warm:])
        fd_max = max(s[2] for s in samples[warm:])
        th_max = max(s[3] for s in samples[warm:])
        first, last = samples[0], samples[-1]
        print(f"soak {duration:.0f} s: {loops} loops, {cycles_done} cycles (all satisfied), {uploads} uploads "
              f"(all downloaded equal), {starts} starts + {refused_starts} refused while flying, {clears} clears; "
              f"server RSS {first[1] / 1024:.1f} MiB at start, {base[1] / 1024:.1f} after warm-up "
              f"({base[0]:.0f} s), max {rss_max / 1024:.1f}, end {last[1] / 1024:.1f}; fds {first[2]} / {base[2]} / "
              f"max {fd_max} / end {last[2]}; threads {first[3]} / {base[3]} / max {th_max} / end {last[3]}; "
              f"{len(samples)} samples")
        print("samples (s, RSS MiB, fds, threads): " + ", ".join(
            f"({t:.0f}, {r / 1024:.1f}, {f}, {th})" for t, r, f, th in samples))
        assert cycles_done >= MIN_CYCLES and uploads >= 6 and clears >= 1, (cycles_done, uploads, clears)
        assert (rss_max - base[1]) / 1024 < RSS_GROWTH_MIB, (rss_max, base)
        assert fd_max - base[2] <= FD_GROWTH and last[2] - base[2] <= FD_GROWTH, samples
        assert th_max - base[3] <= THREAD_GROWTH, samples
    finally:
        if gcs is not None:
            gcs.close()
        if serve is not None:
            serve.close()
        stub.close()
