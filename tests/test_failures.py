"""Failures while flying: the solver, the vehicle link, the ground station.

Over MAVLink on 127.0.0.1 (tests/failures_rig.py: the stub vehicle in a thread, recording the
wall time each setpoint reaches it; a lossy proxy on the vehicle link; the server with its
manager; a pymavlink ground station), every wait bounded:

* solver: replans that raise and one that hangs far past its deadline; the first plan of a
  resurvey cycle that raises, then hangs, then succeeds; a cycle that can never be planned.
  The vehicle keeps a setpoint stream from the last verified plan (max gap measured at the
  vehicle < 0.5 s), STATUSTEXT says what happened, the mission goes on, or the vehicle holds
  at home and the loop ends with the reason; no unverified plan is flown.
* vehicle link: 100 % loss both ways for a few seconds mid-cycle (declared lost after
  ``vehicle_link_timeout``: setpoints and commands stop, STATUSTEXT, MISSION_CURRENT paused;
  the stub's offboard failsafe holds), then back: the rest of the cycle is planned from where
  the vehicle holds, OFFBOARD again, MISSION_CURRENT active on the right item, the loop goes
  on; and a silence too short to be a loss that still trips the failsafe.
* ground station: it goes away mid-loop, the loop completes with its spec; a ground station
  that comes back gets MISSION_CURRENT at once and a STATUSTEXT of where things stand.

Unit parts: the new settings, guarded numbers, the traffic clearance fix, serve's config errors.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import pytest

from mission_server.commands.serve import run_serve
from mission_server.flight.cycles import traffic_clearance
from mission_server.flight.manager import MissionManager
from mission_server.flight.settings import ManagerSettings, ManagerSettingsError, finite_number
from mission_server.planning.receding import RecedingHorizonPlanner
from tests.failures_rig import FailureRig, Watch, max_gap
from tests.loopback import one_task_mission, quick_flight
from tests.resurvey_rig import (
    TimedGcs,
    offboard_shown,
    statustexts,
    task_mission,
    texts,
    vehicle_heartbeats,
    wait_text,
)

MAX_GAP = 0.5  # vehicle (simulated) seconds between two setpoints at the vehicle (PX4 needs > 2 Hz)
OFFBOARD_LOSS_TIME = 1.0  # vehicle seconds without a setpoint before the stub's (and PX4's) failsafe


# ----------------------------------------------------------------------------- unit parts


def test_failure_settings_are_checked_and_name_the_key():
    s = ManagerSettings()
    assert (s.vehicle_link_timeout, s.vehicle_link_wait, s.gcs_link_timeout) == (3.0, 60.0, 5.0)
    assert (s.solver_grace, s.cycle_plan_tries, s.cycle_retry_wait) == (5.0, 3, 2.0)
    s = ManagerSettings.from_config({"mission_manager": {"vehicle_link_timeout": 1.5, "cycle_plan_tries": 5}})
    assert s.vehicle_link_timeout == 1.5 and s.cycle_plan_tries == 5
    for key, bad in (("vehicle_link_timeout", 0), ("vehicle_link_wait", -1.0), ("gcs_link_timeout", math.nan),
                     ("solver_grace", math.inf), ("cycle_retry_wait", "2"), ("cycle_plan_tries", 0),
                     ("cycle_plan_tries", 2.5), ("vehicle_link_timeout", 10 ** 400)):
        with pytest.raises(ManagerSettingsError, match=key) as err:
            ManagerSettings.from_config({"mission_manager": {key: bad}})
        assert len(str(err.value)) < 200  # a 400-digit number is not printed whole
    with pytest.raises(ManagerSettingsError, match="home"):
        ManagerSettings(home=5)
    with pytest.raises(ManagerSettingsError, match="home"):
        ManagerSettings(home=[47.0, 8.0, 10 ** 400])


def test_finite_is_guarded_against_huge_ints_and_bools():
    assert finite_number(1) and finite_number(2.5) and not finite_number(True) and not finite_number("1")
    assert not finite_number(10 ** 400) and not finite_number(math.inf) and not finite_number(math.nan)


class _Aircraft:
    def __init__(self, p, v):
        self.icao, self.p, self.v = 7, np.asarray(p, float), np.asarray(v, float)

    def predict(self, t):
        t = np.asarray(t, float).reshape(-1)
        return self.p[None, :] + t[:, None] * self.v[None, :]


def test_traffic_clearance_counts_an_unknown_altitude_at_every_height():
    P, T = np.array([[3.0, 0.0], [3.0, 0.0]]), np.array([0.0, 2.0])
    for up in (math.nan, math.inf):  # no valid altitude in the reports
        c, who = traffic_clearance([_Aircraft((0.0, -10.0, up), (0.0, 10.0, 0.0))], 2.0, [5.0], P, T, 300.0)
        assert who == 7 and c == pytest.approx(1.0)
    # a known altitude far away does not count; per-aircraft half heights
    far = _Aircraft((0.0, -10.0, 100.0), (0.0, 10.0, 0.0))
    assert traffic_clearance([far], 2.0, [5.0], P, T, 1.0)[0] == math.inf
    assert traffic_clearance([far], 2.0, [100.0], P, T, 1.0)[0] == pytest.approx(1.0)


def test_serve_reports_a_bad_config_with_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("mission_manager:\n  time_limit: 5\n  time_limit: 6\n")  # a duplicate key
    args = argparse.Namespace(config=str(bad), no_manager=False, ordered=False, time_limit=None, resurvey=None)
    assert run_serve(args) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "time_limit" in err, err
    (tmp_path / "huge.yaml").write_text("mission_manager:\n  vehicle_link_timeout: " + "9" * 400 + "\n")
    args.config = str(tmp_path / "huge.yaml")
    assert run_serve(args) == 2
    err = capsys.readouterr().err
    assert "vehicle_link_timeout" in err and len(err) < 400, err
    args.config = str(tmp_path / "missing.yaml")
    assert run_serve(args) == 2 and "missing.yaml" in capsys.readouterr().err


# ----------------------------------------------------------------------------- helpers


def _fly(rig: FailureRig, mission, start_timeout: float = 60.0) -> None:
    rig.upload(mission)
    assert rig.manager.wait_state(["ready", "refused"], start_timeout) and rig.manager.state == "ready", \
        rig.manager.events
    rig.gcs.command(300, 0, 0)


def _stream_gap(rig: FailureRig, start: float = -math.inf, end: float = math.inf) -> float:
    """Longest interval of vehicle (simulated) time between two setpoints at the vehicle whose
    wall times lie in [start, end] (all by default): the stub's clock is the one its failsafe and
    a real autopilot's rate check count in, and it slows down with the machine when the machine
    is loaded. The longest wall interval is printed beside it."""
    walls, times = list(rig.stub.setpoint_walls), list(rig.stub.setpoint_times)
    kept = [t for w, t in zip(walls, times, strict=False) if start <= w <= end]  # (one may be a sample ahead)
    print(f"longest setpoint interval at the vehicle: {max_gap(kept) * 1000:.0f} ms vehicle time, "
          f"{max_gap(walls, start, end) * 1000:.0f} ms wall")
    return max_gap(kept)


def _assert_no_abort(rig: FailureRig) -> None:
    assert not any(t.startswith("mission aborted") for t in rig.manager.events), rig.manager.events


# ----------------------------------------------------------------------------- solver


@pytest.mark.slow
@pytest.mark.solo  # the setpoint stream's gap is wall-clock: no second worker's load
def test_replans_that_crash_or_hang_leave_the_stream_on_the_last_verified_plan(monkeypatch):
    real = RecedingHorizonPlanner.make_step
    calls = {"n": 0, "crash": 0, "hang": 0}

    def faulty(self, k, x, history):
        calls["n"] += 1
        if calls["n"] in (2, 6):
            calls["crash"] += 1
            raise RuntimeError("injected solver crash")
        if calls["n"] == 3:
            calls["hang"] += 1
            time.sleep(3.0)  # far past its deadline (a fraction of a second), past "stuck" (2 s)
        return real(self, k, x, history)

    monkeypatch.setattr(RecedingHorizonPlanner, "make_step", faulty)
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, window=4, late_report_period=0.0)
    rig = FailureRig(settings, speedup=4.0, proxy=False)
    try:
        _fly(rig, task_mission([(3.0, 0.0), (3.0, 3.0)]))
        assert rig.manager.wait_state(["complete", "aborted"], 120), rig.manager.events
        events = rig.manager.events
        assert rig.manager.state == "complete", events
        _assert_no_abort(rig)
        assert calls["crash"] == 2 and calls["hang"] == 1 and calls["n"] >= 5, calls
        assert any(t.startswith("manager error (replan): RuntimeError: injected solver crash") for t in events), events
        assert any(t.startswith("replan late: not ready after") for t in events), events
        assert any(t.startswith("replanner stuck: running for") for t in events), events
        assert any(t.startswith("replanner back after") for t in events), events
        # the GCS heard it too (chunks joined)
        assert any("injected solver crash" in t for t in texts(rig.gcs)), texts(rig.gcs)
        c = rig.manager.cycles[0]
        assert c.satisfied and c.robustness > 0 and c.late >= 1, c.to_json()
        # replans went on after the hung one returned (the 4th call on), each with its record
        # (on the plan they find no better one: a tracking error is the controller's)
        assert c.replans >= calls["n"] - calls["crash"] - 1 >= 2, (c.replans, calls)
        gap = _stream_gap(rig)
        n_sp = len(rig.stub.setpoint_walls)
        print(f"replans: {calls['n']} calls, {calls['crash']} crashed, {calls['hang']} hung 3 s; "
              f"{c.replans} recorded ({c.accepted} accepted, {c.late} late); setpoints at the vehicle {n_sp}, "
              f"max gap {gap * 1000:.0f} ms; robustness {c.robustness:.3f} m")
        assert n_sp > 100 and gap < MAX_GAP, gap
    finally:
        rig.close()


def _faulty_first_plans(monkeypatch, manager: MissionManager, faults: dict[int, str], hang: float):
    """The mission planner of ``manager`` fails on the calls listed (1 = the first plan before
    the start): ``crash`` raises, ``hang`` sleeps ``hang`` s first (then plans)."""
    real = manager.plans.planner.plan
    calls = {"n": 0}

    def faulty(*a, **kw):
        calls["n"] += 1
        what = faults.get(calls["n"], faults.get(0) if calls["n"] > 1 else None)
        if what == "crash":
            raise RuntimeError(f"injected planner crash #{calls['n']}")
        if what == "hang":
            time.sleep(hang)
        return real(*a, **kw)

    monkeypatch.setattr(manager.plans.planner, "plan", faulty)
    return calls


@pytest.mark.slow
@pytest.mark.solo  # the setpoint stream's gap is wall-clock: no second worker's load
def test_the_first_plan_of_a_cycle_crashes_then_hangs_the_vehicle_holds_then_flies_it(monkeypatch):
    # (time limit 4 s, hang 6.5 s and speedup 4 aborted once in CI: kept at the timings of before)
    settings = ManagerSettings(**quick_flight(), time_limit=6, solver_grace=1.0, preplan_delay=0.2, resurvey=2,
                               cycle_plan_tries=3, cycle_retry_wait=1.0, end_action="land")
    rig = FailureRig(settings, speedup=2.0, proxy=False)
    watch = Watch(lambda: (rig.stub.mode, *rig.stub.position_ned), 0.05)
    try:
        calls = _faulty_first_plans(monkeypatch, rig.manager, {2: "crash", 3: "hang"}, hang=9.0)  # > 6 + 1 s
        _fly(rig, one_task_mission(2.5, 0.0))
        assert rig.manager.wait_state(["complete", "aborted"], 150), rig.manager.events
        events = rig.manager.events
        assert rig.manager.state == "complete", events
        _assert_no_abort(rig)
        assert calls["n"] >= 4
        i_crash = next(i for i, t in enumerate(events) if t.startswith("no plan: internal error: RuntimeError: "
                                                                        "injected planner crash #2"))
        i_retry = next(i for i, t in enumerate(events) if t.startswith("cycle 2: no plan yet (the planner failed); "
                                                                        "holding, trying again in 1 s (2/3)"))
        i_hung = next(i for i, t in enumerate(events) if t.startswith("cycle 2: no plan yet (the planner hung); "
                                                                       "holding, trying again in 1 s (3/3)"))
        i_plan = next(i for i, t in enumerate(events) if t.startswith("cycle 2 plan: cost"))
        assert i_crash < i_retry < i_hung < i_plan, events
        assert sum(t.startswith("cycle 2 plan: cost") for t in events) == 1, events  # the hung one said nothing
        cycles = rig.manager.cycles
        assert [c.cycle for c in cycles] == [1, 2] and all(c.satisfied for c in cycles), [c.to_json() for c in cycles]
        # while cycle 2 had no plan the vehicle hovered at home, in OFFBOARD, on the last setpoint
        t_end1 = _event_time(rig, "cycle 1/2 complete")
        t_start2 = _event_time(rig, "cycle 2/2 start")
        hover = [v for t, v in watch.values if t_end1 + 1.0 <= t <= t_start2]
        assert len(hover) > 50, (t_end1, t_start2)
        assert all(m == "OFFBOARD" for m, *_ in hover)
        dist = max(math.hypot(n, e) for _, n, e, _ in hover)
        assert dist < 0.6, dist
        gap = _stream_gap(rig)
        print(f"cycle 2 first plan: crash, hang ({settings.time_limit + settings.solver_grace:g} s limit), then "
              f"planned; hover {t_start2 - t_end1:.1f} s at {dist:.2f} m from home; max setpoint gap "
              f"{gap * 1000:.0f} ms")
        assert gap < MAX_GAP, gap
    finally:
        watch.close()
        rig.close()


@pytest.mark.slow
@pytest.mark.solo  # the setpoint stream's gap is wall-clock: no second worker's load
def test_a_cycle_that_can_never_be_planned_holds_at_home_then_the_loop_ends(monkeypatch):
    settings = ManagerSettings(**quick_flight(), time_limit=6, preplan_delay=0.2, resurvey=3, cycle_plan_tries=2,
                               cycle_retry_wait=0.5, end_action="land")
    rig = FailureRig(settings, speedup=4.0, proxy=False)
    try:
        _faulty_first_plans(monkeypatch, rig.manager, {0: "crash"}, hang=0.0)  # every plan after the first
        _fly(rig, one_task_mission(2.0, 1.0))
        assert rig.manager.wait_state(["complete", "aborted"], 120), rig.manager.events
        events = rig.manager.events
        assert [c.cycle for c in rig.manager.cycles] == [1] and rig.manager.cycles[0].satisfied
        end = next(t for t in events if t.startswith("resurvey ends after cycle 1: cycle 2 has no plan"))
        assert "injected planner crash" in end and end.endswith("after 2 tries"), end
        assert not any(t.startswith("cycle 2/3 start") for t in events)
        assert any(t == "landing at the end of the mission" for t in events), events
        deadline = time.monotonic() + 30
        while rig.stub.armed and time.monotonic() < deadline:
            time.sleep(0.05)
        n, e, _ = rig.stub.position_ned
        assert not rig.stub.armed and math.hypot(n, e) < 0.6, (rig.stub.armed, n, e)  # landed at home
        gap = _stream_gap(rig)
        print(f"cycle 2 never planned (2 crashes): landed {math.hypot(n, e):.2f} m from home; max setpoint gap "
              f"{gap * 1000:.0f} ms")
        assert gap < MAX_GAP
    finally:
        rig.close()


def _event_time(rig: FailureRig, prefix: str, start: int = 0) -> float:
    """Wall time at which the ground station got the STATUSTEXT starting with ``prefix``."""
    i, text = wait_text(rig.gcs, lambda t: t.startswith(prefix), 1.0, start)
    assert i >= 0, (prefix, texts(rig.gcs))
    return rig.gcs.walls[i]


# ----------------------------------------------------------------------------- vehicle link


def _mission_current(rig: FailureRig, start: int = 0) -> list[tuple[float, int, int]]:
    return [(rig.gcs.walls[i], m.seq, m.mission_state) for i, m in enumerate(list(rig.gcs.msgs))
            if i >= start and m.get_type() == "MISSION_CURRENT"]


@pytest.mark.slow
def test_vehicle_link_lost_mid_cycle_stops_commanding_then_the_rest_is_replanned():
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, resurvey=2,
                               vehicle_link_timeout=1.5, vehicle_link_wait=30, end_action="land")
    rig = FailureRig(settings, speedup=4.0)
    try:
        _fly(rig, task_mission([(3.0, 0.0), (3.0, 3.0)]))
        i, text = wait_text(rig.gcs, lambda t: t.startswith("task T"), 90)
        assert i >= 0, texts(rig.gcs)
        first = text.split()[1]
        second = {"T1": "T2", "T2": "T1"}[first]
        second_seq = {"T1": 1, "T2": 2}[second]
        time.sleep(0.25)  # 1 s of vehicle time on the way to the second task (~6 s away)
        t_cut = rig.cut()  # (only the vehicle link: the ground station hears what the server says)
        lost = None
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and lost is None:
            lost = next(((t, silence) for kind, t, silence in rig.manager.link_events if kind == "lost"), None)
            time.sleep(0.02)
        assert lost is not None, rig.manager.events
        lost_at, silence = lost
        detect = lost_at - t_cut  # (the last HEARTBEAT came up to 1 s before the cut)
        j, lost = wait_text(rig.gcs, lambda t: t.startswith("vehicle link lost: no HEARTBEAT for"), 5, i)
        assert j >= 0 and "setpoints and commands stopped" in lost, texts(rig.gcs)
        time.sleep(3.0)  # the link stays down: the stub's failsafe holds it
        assert rig.stub.armed and rig.stub.mode == "HOLD" and rig.stub.failsafe
        t_back = rig.restore()
        k, back = wait_text(rig.gcs, lambda t: t.startswith("vehicle link back after"), 15, j)
        assert k >= 0, texts(rig.gcs)[-8:]
        # nothing was commanded into the void between the detection and the return
        silent = rig.sent_between(lost_at + 0.05, rig.gcs.walls[k] - 0.2,
                                  ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"))
        assert silent == [], silent[:5]
        assert len(rig.sent_between(t_cut - 2, t_cut, ("SET_POSITION_TARGET_LOCAL_NED",))) > 20  # before: streaming
        # MISSION_CURRENT: paused during the outage (state 4)
        assert any(st == 4 for t, _, st in _mission_current(rig, j)), _mission_current(rig, j)[:5]
        r, resuming = wait_text(rig.gcs, lambda t: t.startswith("resuming cycle 1/2 after the link outage"), 20, k)
        assert r >= 0 and resuming.endswith(f"tasks done {first}; planning the rest from here"), resuming
        o, _ = _wait_offboard(rig, r, 30)
        assert o >= 0, texts(rig.gcs)[-8:]
        t_offboard = rig.gcs.walls[o]
        # MISSION_CURRENT active again on the task left
        g, _ = wait_text(rig.gcs, lambda t: t.startswith("cycle 1/2 goes on: 1 task left"), 5, r)
        assert g >= 0, texts(rig.gcs)[-8:]
        deadline = time.monotonic() + 3
        while not _mission_current(rig, g) and time.monotonic() < deadline:
            time.sleep(0.05)  # (streamed at 1 Hz)
        mc = [(seq, st) for t, seq, st in _mission_current(rig, g)][:3]
        assert mc and mc[0] == (second_seq, 3), mc
        assert wait_text(rig.gcs, lambda t: t.startswith(f"task {second} "), 60, r)[0] >= 0, texts(rig.gcs)[-8:]
        c1, done1 = wait_text(rig.gcs, lambda t: t.startswith("cycle 1/2 complete"), 60, r)
        assert c1 >= 0 and "spec satisfied" in done1 and "1 link outage" in done1, done1
        assert rig.manager.wait_state(["complete", "aborted"], 120), rig.manager.events
        assert rig.manager.state == "complete", rig.manager.events
        cycles = rig.manager.cycles
        assert [c.cycle for c in cycles] == [1, 2] and all(c.satisfied for c in cycles), [c.to_json() for c in cycles]
        assert cycles[0].link_losses == 1 and cycles[0].tasks_before_outage == [first]
        assert set(cycles[0].tasks_done) == {"T1", "T2"} and cycles[1].link_losses == 0
        # the stream before the cut and after the return: no gap while flying in OFFBOARD
        gap = max(_stream_gap(rig, end=t_cut), _stream_gap(rig, t_offboard, rig.gcs.walls[c1]))
        print(f"link cut {rig.gcs.walls[k] - t_cut:.1f} s: detected {detect:.2f} s after the cut, "
              f"{silence:.2f} s after the last HEARTBEAT (timeout {settings.vehicle_link_timeout:g} s); "
              f"restore -> 'link back' {rig.gcs.walls[k] - t_back:.2f} s, "
              f"-> resuming {rig.gcs.walls[r] - t_back:.2f} s, -> OFFBOARD {t_offboard - t_back:.2f} s; "
              f"max setpoint gap before and after {gap * 1000:.0f} ms; outage recorded {cycles[0].outage:.1f} s")
        assert settings.vehicle_link_timeout <= silence < settings.vehicle_link_timeout + 1.0, silence
        assert detect < settings.vehicle_link_timeout + 1.0, detect
        # in flight the vehicle's limit is its offboard-loss time (PX4 COM_OF_LOSS_T, the stub's
        # failsafe), not the 2 Hz it asks before entering OFFBOARD: this rig runs the vehicle,
        # the manager and its replans in one process at speedup 4, where a 0.15 s stall of the
        # process is 0.6 s of vehicle time
        assert gap < OFFBOARD_LOSS_TIME, gap
    finally:
        rig.close()


def test_vehicle_link_lost_while_idle_refuses_a_start_and_sends_nothing():
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, vehicle_link_timeout=2.0)
    rig = FailureRig(settings, speedup=2.0)
    try:
        rig.upload(one_task_mission(2.0, 0.0))
        assert rig.manager.wait_state(["ready", "refused"], 60) and rig.manager.state == "ready", rig.manager.events
        t_cut = rig.cut()
        i, lost = wait_text(rig.gcs, lambda t: t.startswith("vehicle link lost"), 10)
        assert i >= 0 and lost.endswith("setpoints and commands stopped"), lost  # (no flight: no failsafe)
        assert rig.manager.vehicle_link_lost
        n = len(rig.gcs.msgs)
        rig.gcs.command(300, 0, 0)
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 300, 5)
        assert ack is not None and ack.result == 1, ack  # TEMPORARILY_REJECTED
        assert wait_text(rig.gcs, lambda t: t == "mission start refused: the vehicle link is lost", 5, n)[0] >= 0
        time.sleep(1.0)
        t_back = rig.restore()
        k, _ = wait_text(rig.gcs, lambda t: t.startswith("vehicle link back after"), 10, i)
        assert k >= 0 and not rig.manager.vehicle_link_lost
        assert rig.sent_between(rig.gcs.walls[i], t_back, ("COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED")) == []
        assert not rig.stub.armed  # nothing happened to the vehicle
        assert [e[0] for e in rig.manager.link_events] == ["lost", "back"]
        print(f"idle: lost declared {rig.manager.link_events[0][1] - t_cut:.2f} s after the cut, back "
              f"{rig.gcs.walls[k] - t_back:.2f} s after the restore")
    finally:
        rig.close()


@pytest.mark.slow
def test_a_vehicle_link_that_stays_away_aborts_the_mission_and_the_vehicle_is_not_taken_back():
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, vehicle_link_timeout=2.0,
                               vehicle_link_wait=3.0)
    rig = FailureRig(settings, speedup=4.0)
    try:
        _fly(rig, task_mission([(3.0, 0.0), (3.0, 3.0)]))
        i, _ = wait_text(rig.gcs, lambda t: t.startswith("task T"), 90)
        assert i >= 0, texts(rig.gcs)
        rig.cut()
        a, text = wait_text(rig.gcs, lambda t: t.startswith("mission aborted"), 20, i)
        assert text == "mission aborted: vehicle link lost for 3 s; the vehicle's own failsafe has it", text
        assert rig.manager.wait_state(["aborted"], 5)
        rig.restore()
        assert wait_text(rig.gcs, lambda t: t.startswith("vehicle link back after"), 10, a)[0] >= 0
        time.sleep(2.0)
        assert rig.stub.mode == "HOLD" and rig.stub.armed and rig.manager.state == "aborted"  # left to its hold
        assert not any(t.startswith("resuming") for t in rig.manager.events), rig.manager.events
        rec = rig.manager.cycles[-1]
        assert rec.outcome == "aborted" and "vehicle link lost" in rec.message
    finally:
        rig.close()


def _wait_offboard(rig: FailureRig, start: int, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for i, hb in vehicle_heartbeats(list(rig.gcs.msgs)):
            if i >= start and offboard_shown(hb):
                return i, hb
        time.sleep(0.05)
    return -1, None


@pytest.mark.slow
def test_a_link_silence_too_short_to_be_a_loss_that_trips_the_failsafe_is_recovered():
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, vehicle_link_timeout=3.0,
                               end_action="land")
    rig = FailureRig(settings, speedup=4.0)
    try:
        _fly(rig, task_mission([(3.0, 0.0), (3.0, 3.0)]))
        i, _ = wait_text(rig.gcs, lambda t: t.startswith("task T"), 90)
        assert i >= 0, texts(rig.gcs)
        rig.cut()
        time.sleep(1.2)  # > the stub's 0.25 s wall failsafe (1 s at speedup 4), < the 3 s link timeout
        rig.restore()
        assert rig.manager.wait_state(["complete", "aborted"], 120), rig.manager.events
        events = rig.manager.events
        assert rig.manager.state == "complete", events
        assert not any(t.startswith("vehicle link lost") for t in events), events  # too short for that
        assert any(t.startswith("resuming the mission after the link outage") for t in events), events
        c = rig.manager.cycles[0]
        assert c.satisfied and c.link_losses == 1 and set(c.tasks_done) == {"T1", "T2"}, c.to_json()
        _, silence = rig.manager.telemetry.last_gap
        print(f"silence of {silence:.2f} s (link timeout {settings.vehicle_link_timeout:g} s) tripped the stub's "
              f"failsafe; taken back after {c.outage:.1f} s, spec satisfied (robustness {c.robustness:.2f} m)")
    finally:
        rig.close()


# ----------------------------------------------------------------------------- ground station


@pytest.mark.slow
def test_ground_station_lost_the_loop_goes_on_and_a_returning_one_gets_mission_current():
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, resurvey=2, gcs_link_timeout=2.0,
                               end_action="hold")
    rig = FailureRig(settings, speedup=3.0, proxy=False)
    gcs2 = None
    # what the manager set as the current item (monotonic time, seq), and the MISSION_CURRENT it
    # sent itself (the 1 Hz stream and the announcements of a new current item go another way)
    progress: list[tuple[float, int]] = []
    at_once: list[tuple[float, object]] = []
    set_progress, send_to_gcs = rig.server.set_progress, rig.server.send_to_gcs

    def recording_progress(seq=None, *args, **kw):
        set_progress(seq, *args, **kw)
        if seq is not None:
            progress.append((time.monotonic(), int(seq)))

    def recording_send(msg) -> None:
        if msg.get_type() == "MISSION_CURRENT":
            at_once.append((time.monotonic(), msg))
        send_to_gcs(msg)

    rig.server.set_progress = recording_progress
    rig.server.send_to_gcs = recording_send
    try:
        _fly(rig, one_task_mission(2.5, 1.0))
        assert wait_text(rig.gcs, lambda t: t.startswith("cycle 1/2 start"), 60)[0] >= 0, texts(rig.gcs)
        rig.gcs.close()  # the ground station goes away
        rig.gcs = None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not any(e.startswith("cycle 2/2 start") for e in rig.manager.events):
            time.sleep(0.05)
        events = rig.manager.events
        assert any(e.startswith("ground station lost: no HEARTBEAT for") and e.endswith("the mission goes on")
                   for e in events), events
        assert rig.manager.state == "flying" and any(e.startswith("cycle 2/2 start") for e in events), events
        t_new = time.monotonic()
        gcs2 = TimedGcs(rig.gcs_port)  # another one (a new port), while cycle 2 flies
        m = gcs2.wait(lambda m: m.get_type() == "MISSION_CURRENT", 5)
        assert m is not None
        back = gcs2.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("ground station back"), 5)
        assert back is not None, gcs2.texts()
        # "at once": the manager sent one MISSION_CURRENT of its own when it heard the station ...
        sent = [(t, mc) for t, mc in at_once if t >= t_new]
        assert len(sent) == 1, sent
        t_sent, mc = sent[0]
        t_mc = t_sent - t_new
        # ... on the item it had made current last (exactly), flying (MISSION_STATE_ACTIVE) ...
        current = [seq for t, seq in progress if t <= t_sent]
        assert current and mc.seq == current[-1] and mc.mission_state == 3, (mc, progress[-5:])
        # ... and it reached the station, before the 1 Hz stream could bring it a second one
        walls, msgs = list(gcs2.walls), list(gcs2.msgs)
        got = [i for i, x in enumerate(msgs) if x.get_type() == "MISSION_CURRENT" and walls[i] >= t_sent
               and x.seq == mc.seq and x.mission_state == 3]
        assert got, [(walls[i] - t_new, x) for i, x in enumerate(msgs) if x.get_type() == "MISSION_CURRENT"]
        streamed_first = [i for i, x in enumerate(msgs) if x.get_type() == "MISSION_CURRENT" and walls[i] < t_sent]
        assert len(streamed_first) <= 1, [walls[i] - t_new for i in streamed_first]
        assert back is not None and "cycle 2/2 flying" in "".join(
            t for _, t in statustexts(gcs2.msgs) if t.startswith("ground station back")), gcs2.texts()
        assert rig.manager.wait_state(["complete", "aborted"], 90), rig.manager.events
        cycles = rig.manager.cycles
        assert rig.manager.state == "complete" and [c.cycle for c in cycles] == [1, 2], rig.manager.events
        assert all(c.satisfied and c.robustness > 0 for c in cycles), [c.to_json() for c in cycles]
        assert gcs2.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.mission_state == 5, 10) is not None
        print(f"ground station away for cycle 1; the returning one was sent MISSION_CURRENT (item {mc.seq}) "
              f"{t_mc:.2f} s after it started, {len(streamed_first)} streamed before; cycles satisfied with "
              f"robustness {', '.join(f'{c.robustness:.2f}' for c in cycles)} m")
        assert t_mc < 1.5  # a guard: the manager's link watch runs at 10 Hz
    finally:
        if gcs2 is not None:
            gcs2.close()
        rig.close()


def test_a_server_stopped_in_flight_leaves_the_vehicle_in_its_own_hold():
    """serve stopped (SIGTERM / Ctrl-C stop the manager) while it flies: the vehicle is asked
    to hold (AUTO.LOITER) at once, not left in OFFBOARD to its offboard-loss failsafe."""
    from tests.loopback import Rig

    rig = Rig(ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2), speedup=4.0)
    try:
        rig.upload(task_mission([(3.0, 0.0), (3.0, 3.0)]))
        assert rig.manager.wait_state(["ready", "refused"], 40) and rig.manager.state == "ready", rig.manager.events
        rig.gcs.command(300, 0, 0)
        deadline = time.monotonic() + 30
        while not (rig.stub.mode == "OFFBOARD" and (rig.manager.cycle_time() or 0) > 1.0) \
                and time.monotonic() < deadline:
            time.sleep(0.02)
        assert rig.stub.mode == "OFFBOARD", rig.manager.events
        t0 = time.monotonic()
        rig.manager.stop()
        assert time.monotonic() - t0 < 5.0
        assert rig.stub.mode == "HOLD" and not rig.stub.failsafe, (rig.stub.mode, rig.manager.events)
        assert any(t.startswith("mission aborted: the mission server stops") for t in rig.manager.events)
    finally:
        rig.close()
