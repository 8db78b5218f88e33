"""Air traffic as moving obstacles in flight.

On 127.0.0.1 with free ports and bounded waits: the stub vehicle in a thread, the server with
its manager, a pymavlink ground station that keeps the wall time of every message, and
:class:`sitl_stubs.traffic.TrafficSender` sending ADSB_VEHICLE to the server's ground-station
port. The intruder is scripted to cross the survey path where the vehicle's plan will be ~10 s
later, so the plan in flight conflicts with it; the vehicle must keep clear of its protection
volume (checked from the manager's record and, independently, from the LOCAL_POSITION_NED the
ground station got against the scripted track) and complete the cycle. Also: ADSB_VEHICLE from
the vehicle's link enters the picture, and ``traffic: false`` ignores it.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from mission_server.flight.settings import ManagerSettings  # noqa: E402
from mission_server.flight.traffic import TrafficSettings  # noqa: E402
from sitl_stubs.geo import LocalFrame as StubFrame  # noqa: E402
from sitl_stubs.traffic import ScriptedIntruder, TrafficSender, adsb_message  # noqa: E402
from tests.loopback import HOME, Rig, one_task_mission, quick_flight  # noqa: E402
from tests.resurvey_rig import TimedGcs, texts  # noqa: E402

RADIUS = 1.5


def test_adsb_from_the_vehicle_link_enters_the_picture_and_traffic_false_ignores_it():
    it = ScriptedIntruder(position=(10.0, 0.0, 1.0), velocity=(0.0, 2.0, 0.0), icao=0x4840D6)
    msg = adsb_message(StubFrame(*HOME), it, 0.0)
    for traffic, expect in ((TrafficSettings(radius=RADIUS), True), (False, False)):
        rig = Rig(ManagerSettings(**quick_flight(), traffic=traffic), speedup=2.0)
        try:
            rig.manager._on_vehicle_message(msg)  # the server's hook for what the vehicle link brings
            pic = rig.manager.traffic
            if expect:
                assert pic is not None and [a.icao for a in pic.intruders()] == [0x4840D6]
                a = pic.intruders()[0]
                np.testing.assert_allclose(a.position[:2], (10.0, 0.0), atol=0.05)
                np.testing.assert_allclose(a.velocity[:2], (0.0, 2.0), atol=0.05)
                obs = pic.obstacles(a.t_fix, 1.0)
                assert list(obs) == ["ADSB4840D6"] and obs["ADSB4840D6"].is_moving
            else:
                assert pic is None
        finally:
            rig.close()


@pytest.mark.slow
@pytest.mark.parametrize("speedup, ahead, vehicle", [(4.0, 10.0, "quadrotor"), (2.0, 12.0, "quadrotor"),
                                                     (2.0, 5.0, "car")])
def test_an_intruder_crossing_the_path_is_kept_clear_of_and_the_cycle_completes(speedup, ahead, vehicle):
    """``ahead``: seconds from the start of the traffic to the crossing of the plan. At speedup 4
    there is too little wall time to plan around it before the conflict on this machine (the
    vehicle holds, then goes on); at speedup 2 the manager usually plans around it in flight.
    Both ways the vehicle must keep clear and finish. The car (planned as the exact unicycle,
    driven by the stub's unicycle) stops or waits for it as its route's plans do."""
    flight = quick_flight()
    flight["spec"] = dict(flight["spec"], vehicle=vehicle)
    settings = ManagerSettings(**flight, time_limit=20, preplan_delay=0.2,
                               traffic=TrafficSettings(radius=RADIUS, height=5.0), traffic_replan_time=1.0)
    rig = Rig(settings, speedup=speedup, model=vehicle)
    gcs_port = int(rig.server.config.gcs.rsplit(":", 1)[1])
    rig.gcs.close()
    rig.gcs = TimedGcs(gcs_port)  # the same ground station, with arrival times
    sender = None
    try:
        rig.upload(one_task_mission(6.0, 0.0))
        assert rig.manager.wait_state(["ready", "refused"], 40) and rig.manager.state == "ready", rig.manager.events
        rig.gcs.command(300, 0, 0)
        deadline = time.monotonic() + 60
        while rig.manager.cycle_time() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        now = rig.manager.cycle_time()
        assert now is not None, rig.manager.events
        plan = np.asarray(rig.manager.flight.plan_positions)
        # cross the path where the plan will be `ahead` s from now, heading north at 1.5 m/s
        k = int(math.ceil(now + ahead))
        lead = k - now
        x, y = plan[min(k, len(plan) - 1)]
        v = 1.5
        it = ScriptedIntruder(position=(float(x), float(y) - v * lead, 1.0), velocity=(0.0, v, 0.0), icao=0xABC123)
        sender = TrafficSender(f"udpout:127.0.0.1:{gcs_port}", HOME, [it], rate=2.0, speedup=speedup).start()
        w_ref, s_ref = time.monotonic(), sender.script_time()
        assert rig.manager.wait_state(["complete", "aborted"], 120), rig.manager.events
        f = rig.manager.flight
        assert rig.manager.state == "complete", (f.outcome, f.message, rig.manager.events)
        assert f.satisfied and "T1" in f.tasks_done, (f.message, f.robustness, rig.manager.events[-8:])
        all_texts = texts(rig.gcs)
        assert any(t.startswith("traffic: ADSBABC123 conflicts with the plan") for t in all_texts), all_texts
        assert f.traffic_replans + f.holds >= 1 and "ADSBABC123" in f.traffic_seen
        assert any(t.startswith("traffic: new plan around ADSBABC123") for t in all_texts), all_texts
        cyc = rig.manager.cycles[-1]
        assert cyc.traffic_clearance is not None and cyc.traffic_clearance > 0, cyc.to_json()
        assert cyc.min_clearance_to == "ADSBABC123" and cyc.min_clearance == cyc.traffic_clearance
        # independently: every LOCAL_POSITION_NED against the scripted track at its arrival time
        rows = [(w, m) for w, m in zip(rig.gcs.walls, rig.gcs.msgs) if m.get_type() == "LOCAL_POSITION_NED"]
        W = np.array([w for w, _ in rows])
        P = np.array([[m.y, m.x] for _, m in rows])  # east, north
        S = s_ref + speedup * (W - w_ref)
        on = S >= 0
        C = np.array([x, y - v * lead])[None, :] + S[on, None] * np.array([0.0, v])[None, :]
        d = np.linalg.norm(P[on] - C, axis=1) - RADIUS
        assert on.sum() > 50 and d.min() > 0, d.min()
        # the intruder did reach the path: the first plan flew through its protection volume then
        C_plan = np.array([x, y - v * lead]) + (np.arange(len(plan)) - now)[:, None] * np.array([0.0, v])
        assert np.min(np.linalg.norm(plan - C_plan, axis=1)) < RADIUS
        print(f"speedup {speedup:g}: min clearance {cyc.traffic_clearance:.2f} m (recorded), {d.min():.2f} m (ground "
              f"station telemetry vs script); {f.holds} hold(s), {f.traffic_replans} plan(s) around it; "
              f"cycle {cyc.duration:.0f} s, robustness {cyc.robustness:.2f} m")
    finally:
        if sender is not None:
            sender.stop()
        rig.close()


@pytest.mark.slow
def test_an_intruder_parked_on_the_path_is_flown_around_through_the_passage_it_leaves():
    """Issue 18's case: the workspace-1 survey, an ADS-B intruder that appears 3 s into the
    flight and stays on the planned path (4.5 m east, 0.4 m north: its 1.5 m protection disc
    leaves a 1.1 m passage below O1). The vehicle stops or dodges, goes round through the
    passage, completes the survey with the spec satisfied on the flown samples, and never
    enters the protection disc (the ground station's telemetry against the intruder)."""
    from importlib import resources
    from pathlib import Path

    from mission_server.missions.files import load_mission_file

    mf = load_mission_file(Path(str(resources.files("mission_server") / "missions" / "ws1.plan")))
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2,
                               traffic=TrafficSettings(radius=RADIUS, height=5.0))
    speedup = 2.0
    rig = Rig(settings, speedup=speedup)
    gcs_port = int(rig.server.config.gcs.rsplit(":", 1)[1])
    rig.gcs.close()
    rig.gcs = TimedGcs(gcs_port)
    sender = None
    try:
        rig.upload(mf.mission, mf.fence, mf.rally)
        assert rig.manager.wait_state(["ready", "refused"], 40) and rig.manager.state == "ready", rig.manager.events
        rig.gcs.command(300, 0, 0)
        deadline = time.monotonic() + 60
        while (rig.manager.cycle_time() or -1.0) < 3.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rig.manager.cycle_time() is not None, rig.manager.events
        where = np.array([4.5, 0.4])
        plan = np.asarray(rig.manager.flight.plan_positions)
        assert np.min(np.linalg.norm(plan - where, axis=1)) < RADIUS  # it is on the planned path
        it = ScriptedIntruder(position=(*where, 1.0), velocity=(0.0, 0.0, 0.0), icao=0xABC124)
        sender = TrafficSender(f"udpout:127.0.0.1:{gcs_port}", HOME, [it], rate=2.0, speedup=speedup).start()
        w_first = time.monotonic()
        assert rig.manager.wait_state(["complete", "aborted"], 120), rig.manager.events
        f = rig.manager.flight
        assert rig.manager.state == "complete", (f.outcome, f.message, rig.manager.events)
        assert f.satisfied and set(f.tasks_done) == {"T1", "T2", "T3"}, (f.message, f.tasks_done)
        all_texts = texts(rig.gcs)
        assert any(t.startswith("traffic: new plan around ADSBABC124") for t in all_texts), all_texts
        rows = [m for w, m in zip(rig.gcs.walls, rig.gcs.msgs) if w >= w_first and m.get_type() == "LOCAL_POSITION_NED"]
        P = np.array([[m.y, m.x] for m in rows])  # east, north
        assert len(P) > 50 and float(np.min(np.linalg.norm(P - where, axis=1))) > RADIUS
    finally:
        if sender is not None:
            sender.stop()
        rig.close()
