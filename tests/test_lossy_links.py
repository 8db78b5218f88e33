"""Mission transfers through a lossy link: the LossyProxy, and 100-item uploads and
downloads (plus fence and rally) at 20 % loss each way with 5 % duplicates and 5 %
reordering, with a pymavlink ground station that retries like QGroundControl and with
MAVSDK. After every transfer, complete or failed, the server holds the old plan or the new
one, whole (PlanWatch checks every installed plan and samples the stored ones every 10 ms).

Timers: the default run scales the link's timers down to stay short (loopback has no
latency): the server re-requests every 50 ms with 40 retries (2 s of silence), the
pymavlink client retransmits after 60 ms, MAVSDK's timeout is set to 0.2 s for uploads
(4 server intervals) and 0.1 s for downloads. The slow test
runs the spec's 250 ms (20 retries, PX4's 5 s) with MAVSDK's own 0.5 s timeout over
several seeds and prints the success rate of each kind of transfer.

Every socket is on 127.0.0.1, every wait is bounded, every thread is stopped at the end.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sitl_stubs.lossy_proxy import (
    Faults,
    LossyProxy,
    ProxyError,
    mavlink_msgid,
    mavlink_selector,
)
from tests.lossy_rig import (
    FENCE,
    MISSION,
    RALLY,
    LossyRig,
    RetryingGcs,
    TransferFailed,
    fence_plan,
    mavsdk_call,
    mission_plan,
    plan_crc32,
    plan_key,
    rally_plan,
    to_raw,
)

ROOT = Path(__file__).resolve().parents[1]
LOSSY = Faults(drop=0.2, duplicate=0.05, reorder=0.05)
FAST_TIMERS = dict(retry_interval_s=0.05, max_retries=40)


# --------------------------------------------------------------------------- the proxy


class Echo:
    """A UDP server on 127.0.0.1 that answers every datagram with ``b"re:" + datagram``."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.got: list[bytes] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            self.got.append(data)
            self.sock.sendto(b"re:" + data, addr)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.sock.close()


@pytest.fixture
def echo():
    e = Echo()
    yield e
    e.close()


def client_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.3)
    return s


def exchange(port: int, n: int, pause: float = 0.0) -> list[bytes]:
    """Send n numbered datagrams from a fresh client, return what comes back (in order)."""
    c = client_socket()
    try:
        for i in range(n):
            c.sendto(b"%d" % i, ("127.0.0.1", port))
            if pause:
                time.sleep(pause)
        got = []
        while True:
            try:
                got.append(c.recvfrom(2048)[0])
            except TimeoutError:
                return got
    finally:
        c.close()


def test_proxy_forwards_both_ways_and_learns_the_client(echo):
    with LossyProxy(0, ("127.0.0.1", echo.port), drop=0, duplicate=0, reorder=0) as proxy:
        assert proxy.port != 0 and proxy.client is None
        got = exchange(proxy.port, 50, pause=0.001)
        assert got == [b"re:%d" % i for i in range(50)]
        stats = proxy.stats
        assert stats.client is not None and stats.client[0] == "127.0.0.1"
        assert (stats.to_target.received, stats.to_target.sent) == (50, 50)
        assert (stats.to_client.received, stats.to_client.sent) == (50, 50)
        assert stats.to_target.dropped == stats.to_client.dropped == 0
        # a client that comes back from another port is followed
        assert exchange(proxy.port, 3) == [b"re:0", b"re:1", b"re:2"]
    assert not proxy.running


def test_proxy_drops_before_any_client_and_ignores_strangers(echo):
    with LossyProxy(0, ("127.0.0.1", echo.port), drop=0, duplicate=0, reorder=0) as proxy:
        target_side = proxy._target_sock.getsockname()
        echo.sock.sendto(b"early", target_side)  # the target speaks before any client did
        stranger = client_socket()
        try:  # and someone else than the target writes to the proxy's target-side socket
            stranger.sendto(b"hello", target_side)
            deadline = time.monotonic() + 5
            while (proxy.stats.foreign, proxy.stats.to_client.no_client) != (1, 1) \
                    and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            stranger.close()
        stats = proxy.stats
        assert (stats.foreign, stats.to_client.no_client, stats.to_client.sent) == (1, 1, 0)
        assert echo.got == [] and stats.client is None


def test_proxy_faults_are_set_per_direction_and_can_change(echo):
    cut_back = Faults(drop=1.0)
    with LossyProxy(0, ("127.0.0.1", echo.port), drop=0, duplicate=0, reorder=0,
                    to_client=cut_back) as proxy:
        assert exchange(proxy.port, 20) == []  # answers all lost on the way back...
        deadline = time.monotonic() + 5
        while len(echo.got) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(echo.got) == 20  # ...but every request reached the target
        assert proxy.stats.to_client.dropped == 20 and proxy.stats.to_target.dropped == 0
        proxy.set_faults("to_client", drop=0.0)
        assert len(exchange(proxy.port, 10)) == 10
        proxy.set_faults("both", drop=1.0)
        assert exchange(proxy.port, 5) == [] and len(echo.got) == 30
        assert proxy.faults("to_target") == Faults(drop=1.0)


def test_proxy_fates_repeat_with_the_seed(echo):
    def arrivals(seed):
        with LossyProxy(0, ("127.0.0.1", echo.port), drop=0.3, duplicate=0.0, reorder=0.0,
                        seed=seed, to_client=Faults()) as proxy:
            got = exchange(proxy.port, 200, pause=0.0005)
            return sorted(int(g[3:]) for g in got), proxy.stats

    first, stats = arrivals(5)
    again, _ = arrivals(5)
    other, _ = arrivals(6)
    assert first == again, "the same seed must drop the same datagrams"
    assert first != other
    assert 0.2 < stats.to_target.loss_rate < 0.4 and stats.to_client.dropped == 0
    assert len(first) == 200 - stats.to_target.dropped


def test_proxy_duplicates_reorders_and_delays(echo):
    with LossyProxy(0, ("127.0.0.1", echo.port), drop=0, duplicate=1.0, reorder=0,
                    to_client=Faults()) as proxy:
        got = exchange(proxy.port, 10, pause=0.002)
        assert sorted(got) == sorted([b"re:%d" % i for i in range(10)] * 2)
        assert proxy.stats.to_target.duplicated == 10
    with LossyProxy(0, ("127.0.0.1", echo.port), drop=0, duplicate=0, reorder=0.5, seed=3,
                    to_client=Faults(), reorder_hold=0.2) as proxy:
        got = [int(g[3:]) for g in exchange(proxy.port, 100)]
        assert sorted(got) == list(range(100))  # nothing lost...
        inversions = sum(1 for a, b in zip(got, got[1:]) if b < a)
        assert inversions >= 10 and proxy.stats.to_target.reordered >= 10  # ...but swapped
    with LossyProxy(0, ("127.0.0.1", echo.port), drop=0, duplicate=0, reorder=0, delay=0.15,
                    to_client=Faults()) as proxy:
        c = client_socket()
        try:
            t0 = time.monotonic()
            c.sendto(b"x", ("127.0.0.1", proxy.port))
            assert c.recvfrom(100)[0] == b"re:x"
            assert time.monotonic() - t0 >= 0.15
        finally:
            c.close()


def test_proxy_selector_limits_the_faults_to_mavlink_mission_frames(echo):
    from mission_server.mavlink.links import encode, mavlink

    heartbeat = encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 250, 190)
    count = encode(mavlink.MAVLink_mission_count_message(1, 1, 3, 0), 250, 190)
    assert (mavlink_msgid(heartbeat), mavlink_msgid(count), mavlink_msgid(b"junk")) == (0, 44, None)
    with LossyProxy(0, ("127.0.0.1", echo.port), drop=1.0, duplicate=0, reorder=0,
                    selector=mavlink_selector()) as proxy:
        c = client_socket()
        try:
            for _ in range(5):
                c.sendto(heartbeat, ("127.0.0.1", proxy.port))
                c.sendto(count, ("127.0.0.1", proxy.port))
            deadline = time.monotonic() + 5
            while len(echo.got) < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.05)
        finally:
            c.close()
        assert echo.got == [heartbeat] * 5
        assert proxy.stats.to_target.dropped == 5 and proxy.stats.to_target.passed_unselected == 5


@pytest.mark.parametrize("kwargs, match", [
    (dict(drop=1.5), "drop must be a probability"),
    (dict(duplicate=-0.1), "duplicate must be a probability"),
    (dict(reorder=float("nan")), "reorder must be a probability"),
    (dict(delay=-1), "delay must be a number of seconds"),
    (dict(seed=1.5), "seed must be"),
    (dict(to_client=0.2), "to_client must be a Faults"),
])
def test_proxy_settings_are_validated(kwargs, match):
    with pytest.raises(ProxyError, match=match):
        LossyProxy(0, ("127.0.0.1", 9), **kwargs)


def test_proxy_addresses_and_fault_strings_are_validated():
    with pytest.raises(ProxyError, match="target port"):
        LossyProxy(0, ("127.0.0.1", 0))
    with pytest.raises(ProxyError, match="listen_port"):
        LossyProxy(70000, ("127.0.0.1", 9))
    with pytest.raises(ProxyError, match="KEY=VALUE"):
        Faults.parse("dorp=0.2")
    assert Faults.parse("drop=0.3, delay=0.01", Faults(duplicate=0.1)) == Faults(0.3, 0.1, 0.0, 0.01)


def test_proxy_command_line(echo):
    py = [sys.executable, "-m", "sitl_stubs.lossy_proxy"]
    bad = subprocess.run(py + ["--listen", "0", "--target", "127.0.0.1:1", "--drop", "2"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "drop must be a probability" in bad.stderr
    bad = subprocess.run(py + ["--listen", "0", "--target", "127.0.0.1:5", "--to-client", "lag=1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "KEY=VALUE" in bad.stderr
    bad = subprocess.run(py + ["--listen", "0", "--target", "nowhere"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "HOST:PORT" in bad.stderr
    proc = subprocess.Popen(py + ["--listen", "127.0.0.1:0", "--target", f"127.0.0.1:{echo.port}",
                                  "--drop", "0", "--duplicate", "0", "--reorder", "0",
                                  "--to-client", "drop=0", "--duration", "20"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("lossy proxy listening on 127.0.0.1:"), line
        port = int(line.split()[4].rsplit(":", 1)[1])
        assert exchange(port, 3) == [b"re:0", b"re:1", b"re:2"]
        proc.send_signal(2)  # SIGINT
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "to_target: 3 received, 0 dropped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


# --------------------------------------------------------------------------- transfers


@pytest.fixture(scope="module")
def rig():
    r = LossyRig(LOSSY, seed=11, **FAST_TIMERS)
    yield r
    r.close()


def _assert_no_half_plans(rig: LossyRig) -> None:
    assert rig.watch is not None
    assert rig.watch.violations == [], rig.watch.violations[:3]


@pytest.mark.slow
def test_pymavlink_uploads_and_downloads_at_20_percent_loss(rig):
    gcs = RetryingGcs(rig.port, sysid=250, timeout=0.06)
    figures = []
    try:
        for mt, plan in ((MISSION, mission_plan(100)), (FENCE, fence_plan()), (RALLY, rally_plan())):
            rig.watch.allow(mt, plan)
            result, opaque, up = gcs.upload(plan, mt)
            assert result.name == "ACCEPTED" and opaque == plan_crc32(plan)
            assert rig.stored(mt) == plan_key(plan)
            items, count_id, down = gcs.download(mt)
            assert plan_key(items) == plan_key(plan) and count_id == opaque
            figures.append(f"type {mt}: {len(plan)} items up in {up.seconds:.1f} s "
                           f"({up.retransmitted} retransmitted), down in {down.seconds:.1f} s "
                           f"({down.retransmitted} requests repeated)")
    finally:
        gcs.close()
    stats = rig.proxy.stats
    print("\n" + "\n".join(figures) + f"\nproxy: {stats}")
    assert stats.to_target.dropped > 20 and stats.to_client.dropped > 20  # the link was lossy
    assert 0.12 < stats.to_client.loss_rate < 0.28
    _assert_no_half_plans(rig)


def test_link_lost_in_the_middle_of_an_upload_keeps_the_old_plan(rig):
    gcs = RetryingGcs(rig.port, sysid=251, timeout=0.06, retries=5)
    try:
        old = mission_plan(30, variant=2)
        rig.watch.allow(MISSION, old)
        assert gcs.upload(old)[0].name == "ACCEPTED"
        new = mission_plan(30, variant=3)
        rig.watch.allow(MISSION, new)
        failure: list[BaseException] = []

        def run() -> None:
            try:
                gcs.upload(new, deadline_s=30)
            except TransferFailed as exc:
                failure.append(exc)

        sent_before = rig.proxy.stats.to_target.received
        t = threading.Thread(target=run, daemon=True)
        t.start()
        deadline = time.monotonic() + 20
        while rig.proxy.stats.to_target.received < sent_before + 12 and time.monotonic() < deadline:
            time.sleep(0.005)
        rig.proxy.set_faults("both", drop=1.0)  # the radio link is gone
        cut_at = time.monotonic()
        assert rig.server.protocol.upload_in_progress
        t.join(30)
        assert not t.is_alive() and failure, "the client must give up"
        deadline = time.monotonic() + 20
        while rig.server.protocol.upload_in_progress and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not rig.server.protocol.upload_in_progress
        timeout = rig.server.protocol.upload_timeout_s
        assert time.monotonic() - cut_at >= timeout - 0.2  # it waited its retries out
        assert rig.stored(MISSION) == plan_key(old)
        # the server's step that ended the upload sent its OPERATION_CANCELLED into the cut link
        # holding the server's lock: send_to_gcs takes the lock, so that frame has been written
        # when it returns; but the proxy may read it only after the link is back (a loaded
        # machine), and the client would take that late ACK for the answer to its next upload
        rig.server.send_to_gcs(rig.server.protocol.mission_current_message())
        # the link comes back: the client drops what comes in for a moment, then the same
        # upload goes through
        rig.proxy.set_faults("both", LOSSY)
        gcs.discard(0.5, frames=10)
        assert gcs.upload(new)[0].name == "ACCEPTED"
        assert rig.stored(MISSION) == plan_key(new)
    finally:
        rig.proxy.set_faults("both", LOSSY)
        gcs.close()
    _assert_no_half_plans(rig)


def _mavsdk_attempts(rig, gcs, kind, mt, plan, old, attempts, timeout=120.0, mavsdk_timeout=None):
    """Run a MAVSDK transfer until it succeeds (at most ``attempts`` times); after every
    attempt the server must hold the old or the new plan whole. Returns (value, tries,
    failures).

    After a failed upload the next attempt waits for the vehicle's upload timeout: until
    then the vehicle still re-requests items of the abandoned upload, and MAVSDK 4.1 lets
    such a late request switch its new upload from "send MISSION_COUNT" to "send items"
    (UploadWorkItem::process_mission_request_int sets the step before checking the seq),
    after which it never re-sends a lost MISSION_COUNT and times out. PX4, which re-requests
    for 5 s, meets the same."""
    from mavsdk.plugins.mission_raw import MissionRawError

    failures = []
    if mavsdk_timeout is not None:
        gcs.set_timeout(mavsdk_timeout)
    for k in range(1, attempts + 1):
        try:
            value = mavsdk_call(gcs, kind, mt, to_raw(plan) if kind == "upload" else (),
                                timeout=timeout)
            ok = True
            if kind == "download":  # a download reported whole must be the server's plan
                assert plan_key(value) == plan_key(plan), (
                    f"attempt {k}: MAVSDK downloaded {len(value)} items that are not the plan")
        except MissionRawError as exc:
            failures.append(exc.result.name)
            ok = False
        stored = rig.stored(mt)
        assert stored in (plan_key(old), plan_key(plan)), f"attempt {k}: a half plan"
        if ok:
            return value, k, failures
        if kind == "upload":
            time.sleep(rig.server.protocol.upload_timeout_s)
    pytest.fail(f"MAVSDK {kind} of type {mt} failed {attempts} times: {failures}")


@pytest.mark.slow
def test_mavsdk_uploads_and_downloads_at_20_percent_loss(rig):
    from tests.lossy_rig import MavsdkGcs

    gcs = MavsdkGcs(rig.port)
    # MAVSDK's timeout (its retry count, 5, is fixed): downloads 0.1 s (loopback, as MAVSDK's
    # docs suggest on one host); uploads 4 re-request intervals of the server, so that two
    # or three lost requests in a row do not eat MAVSDK's 5 tries of an item
    up_timeout = 4 * rig.server.protocol.retry_interval_s
    lines = []
    try:
        for mt, plan in ((MISSION, mission_plan(100, variant=1)), (FENCE, fence_plan(1)),
                         (RALLY, rally_plan(5, 1))):
            rig.watch.allow(mt, plan)
            old = rig.server.plan(mt)
            _, up_tries, up_fail = _mavsdk_attempts(rig, gcs, "upload", mt, plan, old, 8,
                                                    mavsdk_timeout=up_timeout)
            assert rig.stored(mt) == plan_key(plan)
            # MAVSDK asks for an item at most 5 times: at 20 % loss each way a 100-item
            # download fails about every other attempt (0.36^5 per item), hence 12 attempts
            items, down_tries, down_fail = _mavsdk_attempts(rig, gcs, "download", mt, plan, plan,
                                                            12, mavsdk_timeout=0.1)
            assert plan_key(items) == plan_key(plan), "MAVSDK got another plan than the server's"
            lines.append(f"type {mt} ({len(plan)} items): upload in {up_tries} attempt(s) "
                         f"{up_fail}, download in {down_tries} attempt(s) {down_fail}")
    finally:
        gcs.close()
    print("\nMAVSDK at 20 % loss each way:\n" + "\n".join(lines))
    _assert_no_half_plans(rig)


# --------------------------------------------------------------------------- success rates


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("MTL_MEASURE_LOSSY"),
                    reason="a measurement (about 2 min per seed), not a check: MTL_MEASURE_LOSSY=1 runs it; "
                           "the transfers at 20% loss are checked by the tests above")
def test_success_rates_over_seeds_at_spec_timing():
    """Spec timers: the server re-requests every 250 ms with 20 retries (PX4's 5 s),
    MAVSDK keeps its default 0.5 s timeout, the pymavlink client retransmits after 0.25 s.
    A 100-item mission up and down with each client, for a few seeds. Prints how many
    attempts each transfer took; each must succeed within a few attempts, and no plan may
    be half applied, whatever the attempts gave."""
    from tests.lossy_rig import MavsdkGcs

    seeds = (101,)  # more seeds make it a measurement (2 seeds: about 4 min)
    tally: dict[str, list[int]] = {k: [] for k in ("pymavlink upload", "pymavlink download",
                                                   "MAVSDK upload", "MAVSDK download")}
    for seed in seeds:
        rig = LossyRig(LOSSY, seed=seed, retry_interval_s=0.25, max_retries=20)
        try:
            plans = [mission_plan(100, variant=v) for v in (4, 5)]
            for p in plans:
                rig.watch.allow(MISSION, p)

            def attempts(kind, run, check):
                for k in range(1, 5):
                    try:
                        ok = check(run())
                    except TransferFailed:
                        ok = False
                    assert rig.stored(MISSION) in allowed, f"{kind}: a half plan"
                    if ok:
                        return k
                return 0

            g = RetryingGcs(rig.port, sysid=250, timeout=0.25)
            try:
                allowed = ((), plan_key(plans[0]))
                tally["pymavlink upload"].append(attempts(
                    "upload", lambda: g.upload(plans[0]), lambda r: r[0].name == "ACCEPTED"))

                def whole(r):  # a download that completes must be the server's plan
                    assert plan_key(r[0]) == plan_key(plans[0]), "downloaded another plan"
                    return True

                tally["pymavlink download"].append(attempts("download", lambda: g.download(), whole))
            finally:
                g.close()
            m = MavsdkGcs(rig.port)
            try:
                _, k, _ = _mavsdk_attempts(rig, m, "upload", MISSION, plans[1], plans[0], 8, 180)
                tally["MAVSDK upload"].append(k)
                _, k, _ = _mavsdk_attempts(rig, m, "download", MISSION, plans[1], plans[1], 10, 180)
                tally["MAVSDK download"].append(k)
            finally:
                m.close()
            assert rig.watch.violations == []
        finally:
            rig.close()
    print(f"\nattempts per transfer over seeds {seeds}, 20 % loss, 5 % duplicates, 5 % reordering,"
          f" spec timers:")
    for name, tries in tally.items():
        print(f"  {name}: {tries}")
    for name, tries in tally.items():
        assert all(t > 0 for t in tries), f"{name} failed every attempt in a run: {tries}"
