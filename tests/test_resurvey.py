"""The resurvey loop (``serve --resurvey [CYCLES]``, ``mission_manager.resurvey``).

Unit parts (no sockets): the setting, the clearance measurements of :mod:`mission_server.flight.cycles`
(on samples and between them), the rest-of-cycle specification, traffic added to a scenario,
braking, progress records. Over MAVLink on 127.0.0.1 (the stub vehicle in a thread, the server
with its manager, a pymavlink ground station; every wait bounded): three cycles flown without
landing, each satisfying the spec, with MISSION_ITEM_REACHED and MISSION_CURRENT restarting and
a record per cycle in the state store; an upload during a cycle changes the next cycle and a
MISSION_CLEAR_ALL ends the loop; a single mission still refuses uploads while it flies.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import pytest
from shapely.geometry import box

from encoders.mtl import parse
from encoders.regions import Region
from mission_server.commands.serve import add_serve_arguments
from mission_server.flight.cycles import (
    CycleRecord,
    ResurveyError,
    braking_states,
    check_progress,
    first_conflict,
    make_progress,
    parse_resurvey,
    region_clearance,
    rest_spec,
    shift_moving,
    traffic_clearance,
    with_avoided,
)
from mission_server.flight.settings import ManagerSettings, ManagerSettingsError
from mission_server.mavlink.state_store import StateStore
from mission_server.missions.items import MissionResult, plan_crc32
from mission_server.missions.spec_settings import MissionSpecSettings
from mission_server.missions.translation import mission_to_scenario
from tests.durability_rig import upload
from tests.loopback import HOME, Rig, one_task_mission, quick_flight
from tests.resurvey_rig import exclusion_square, offboard_shown, task_mission, texts, vehicle_heartbeats, wait_text
from vehicles import build_model

# ----------------------------------------------------------------------------- settings


def test_resurvey_setting_and_command_line():
    assert parse_resurvey(None) is None and parse_resurvey(False) is None and parse_resurvey(0) is None
    assert parse_resurvey(True) == -1 and parse_resurvey(3) == 3
    for bad in (-1, 2.5, "3", [3]):
        with pytest.raises(ResurveyError, match="mission_manager.resurvey"):
            parse_resurvey(bad)
    assert ManagerSettings(resurvey=True).cycles == -1 and ManagerSettings().cycles is None
    s = ManagerSettings.from_config({"mission_manager": {"resurvey": 4}})
    assert s.cycles == 4
    with pytest.raises(ManagerSettingsError, match="resurvey"):
        ManagerSettings.from_config({"mission_manager": {"resurvey": "often"}})
    assert ManagerSettings.from_config({"mission_manager": {"resurvey": 4}}, resurvey=2).cycles == 2
    # the traffic section
    t = ManagerSettings.from_config({"traffic": {"radius": 3.0, "height": 4.0}}).traffic
    assert (t.radius, t.height) == (3.0, 4.0)
    assert ManagerSettings.from_config({"traffic": False}).traffic is False
    with pytest.raises(ManagerSettingsError, match=r"traffic\.radiuss"):
        ManagerSettings.from_config({"traffic": {"radiuss": 3.0}})
    with pytest.raises(ManagerSettingsError, match="unknown setting"):
        ManagerSettings.from_config({"mission_manager": {"traffic": {}}})  # a section of its own
    with pytest.raises(ManagerSettingsError, match="traffic_replan_time"):
        ManagerSettings(traffic_replan_time=0)
    # serve --resurvey [CYCLES]
    ap = add_serve_arguments(argparse.ArgumentParser())
    assert ap.parse_args(["--resurvey"]).resurvey is True
    assert ap.parse_args(["--resurvey", "3"]).resurvey == 3
    assert ap.parse_args([]).resurvey is None
    with pytest.raises(SystemExit):
        ap.parse_args(["--resurvey", "0"])


# ----------------------------------------------------------------------------- clearance


def test_region_clearance_on_samples_and_between_them():
    square = Region("O1", box(-1.0, -1.0, 1.0, 1.0))
    # two samples 3 m from the square, the segment between them passes 0.5 m from it
    P = np.array([[-3.0, 1.5], [3.0, 1.5]])
    c, where = region_clearance({"O1": square}, ["O1"], P, np.array([0.0, 1.0]))
    assert where == "O1" and c == pytest.approx(0.5)
    # the segment crosses the square: negative, as deep as the middle point (1 m from the boundary)
    P = np.array([[-3.0, 0.0], [3.0, 0.0]])
    c, _ = region_clearance({"O1": square}, ["O1"], P, np.array([0.0, 1.0]))
    assert c == pytest.approx(-1.0, abs=0.08)
    # a moving square: in its frame the vehicle standing at (3, 0) sweeps through it
    moving = Region("M1", box(-1.0, -1.0, 1.0, 1.0), velocity=(3.0, 0.0))
    P = np.array([[3.0, 0.0], [3.0, 0.0]])
    c, _ = region_clearance({"M1": moving}, ["M1"], P, np.array([0.0, 2.0]))
    assert c < 0  # at t = 1 s the square is at x = 2..4 around the vehicle
    assert region_clearance({"M1": moving}, ["M1"], P, np.array([0.0, 0.1]))[0] == pytest.approx(1.7)
    assert region_clearance({}, [], P, np.array([0.0, 2.0])) == (math.inf, None)


class _Aircraft:
    def __init__(self, icao, p, v):
        self.icao, self.p, self.v = icao, np.asarray(p, float), np.asarray(v, float)

    def predict(self, t):
        t = np.asarray(t, float)
        return self.p[None, :] + t.reshape(-1)[:, None] * self.v[None, :]


def test_traffic_clearance_sees_the_closest_approach_between_samples():
    ac = _Aircraft(0xABC123, (0.0, -10.0, 1.0), (0.0, 10.0, 0.0))  # north at 10 m/s through (0, 0) at t = 1
    # the vehicle stands at (3, 0): 3 m at t = 1, but the samples at t = 0 and 2 are ~10.4 m away
    P = np.array([[3.0, 0.0], [3.0, 0.0]])
    c, who = traffic_clearance([ac], 2.0, 5.0, P, np.array([0.0, 2.0]), np.array([1.0, 1.0]))
    assert who == 0xABC123 and c == pytest.approx(1.0)
    # vertically separated: it does not count; an unknown altitude (NaN) counts at every height
    assert traffic_clearance([ac], 2.0, 5.0, P, np.array([0.0, 2.0]), 20.0)[0] == math.inf
    unknown = _Aircraft(1, (0.0, -10.0, math.nan), (0.0, 10.0, 0.0))
    assert traffic_clearance([unknown], 2.0, 5.0, P, np.array([0.0, 2.0]), 20.0)[0] == pytest.approx(1.0)
    assert traffic_clearance([], 2.0, 5.0, P, np.array([0.0, 2.0]), 1.0) == (math.inf, None)


def test_first_conflict_names_the_sample_and_the_region():
    moving = Region("ADSB1", box(-1.0, -1.0, 1.0, 1.0), velocity=(1.0, 0.0))
    P = np.array([[5.0, 0.0]] * 8)  # standing at x = 5: the square's right edge touches it at t = 4
    assert first_conflict(P, {"ADSB1": moving}, 1.0, 0) == (5, "ADSB1")  # touching is not closer than 0 m
    assert first_conflict(P, {"ADSB1": moving}, 1.0, 0, margin=0.5) == (4, "ADSB1")  # at 3: 1 m clear
    assert first_conflict(P, {"ADSB1": moving}, 1.0, 0, margin=1.5) == (3, "ADSB1")
    assert first_conflict(P[:4], {"ADSB1": moving}, 1.0, 0) is None
    assert first_conflict(P, {}, 1.0, 0) is None


# ----------------------------------------------------------------------------- specifications


def _scenario():
    from tests.loopback import deg

    mission = task_mission([(3.0, 0.0), (0.0, 3.0)])
    fence = exclusion_square(1.5, 1.5, 0.3)
    sc = mission_to_scenario(mission, fence, (), HOME, MissionSpecSettings(vehicle="double_integrator", dt=1.0,
                                                                           ordered=True))
    assert deg(0, 0)  # the frame helper is the one the missions use
    return sc


def test_rest_spec_drops_what_is_done_and_keeps_the_rest():
    sc = _scenario()
    assert str(sc.spec) == "F G[0,2] T1 & F G[0,2] T2 & G !O1 & F G HOME & !T2 U T1"
    rest = rest_spec(sc.spec, {"T1": (1, 5.0)}, sc.task_dwell)
    assert str(rest) == "F G[0,2] T2 & G !O1 & F G HOME"  # T1 and the order T1 before T2 are settled
    assert rest_spec(sc.spec, [], sc.task_dwell) == sc.spec
    assert str(rest_spec(parse("F T1"), ["T1"], {"T1": 0.0})) == "true"


def test_with_avoided_and_shift_moving():
    sc = _scenario()
    ac = Region("ADSBABC123", box(-1.0, -1.0, 1.0, 1.0), velocity=(0.5, 0.0))
    sc2 = with_avoided(sc, {"ADSBABC123": ac}, from_time=3.0)
    assert str(sc2.spec).endswith("G[3,inf] !ADSBABC123") and "ADSBABC123" in sc2.regions
    assert sc2.spec_text == str(sc2.spec) and "ADSBABC123" not in sc.regions
    assert with_avoided(sc, {}) is sc
    with pytest.raises(ValueError, match="already used"):
        with_avoided(sc2, {"ADSBABC123": ac})
    moved = shift_moving(sc2, 4.0)
    np.testing.assert_allclose(moved.regions["ADSBABC123"].polygon.bounds, (1.0, -1.0, 3.0, 1.0))
    assert moved.regions["O1"] is sc2.regions["O1"]  # static regions stay


def test_braking_states_stop_on_a_straight_line():
    model = build_model("double_integrator", {"bounds": {"velocity": 3.0, "acceleration": 2.0}}, 0.5)
    X, U = braking_states(model, np.array([1.0, 2.0, 1.2, 0.0]), 0.5, deceleration=1.0)
    assert X.shape == (4, 4) and U.shape == (3, 2)  # 1.2 m/s at 1 m/s^2: 1.2 s, 3 steps of 0.5 s
    np.testing.assert_allclose(X[0], [1.0, 2.0, 1.2, 0.0])
    np.testing.assert_allclose(X[-1, 2:], 0.0)
    assert X[-1, 0] == pytest.approx(1.0 + 1.2 * 1.5 / 2)  # v T / 2 with T = 1.5 s
    assert np.all(np.diff(X[:, 0]) >= 0) and np.all(X[:, 1] == 2.0)


def test_progress_round_trip_and_bad_progress():
    p = make_progress(phase="cycle", cycle=2, cycles=-1, plan_key=[1, 2, 3], home=HOME,
                      tasks_done={"T1": (1, 4.0)}, cycle_wall_start=1.0, vehicle_epoch=12.5, altitude=1.0)
    q = check_progress(p)
    assert q["cycles"] == -1 and q["tasks_done"] == {"T1": (1, 4.0)} and q["phase"] == "cycle"
    for key, value, what in (("version", 9, "version"), ("phase", "landed", "phase"), ("cycle", 0, "cycle"),
                             ("plan_key", [1], "plan_key"), ("tasks_done", {"T1": 3}, "tasks_done.T1")):
        with pytest.raises(ResurveyError, match=what):
            check_progress({**p, key: value})
    with pytest.raises(ValueError, match="phase"):
        make_progress(phase="x", cycle=1, cycles=None, plan_key=[0, 0, 0], home=HOME, tasks_done={},
                      cycle_wall_start=0.0, vehicle_epoch=None, altitude=0.0)


def test_cycle_record_summary_and_json():
    c = CycleRecord(cycle=2, cycles=3, wall_start=0.0, satisfied=True, robustness=0.31, min_clearance=1.2,
                    outcome="complete")
    assert c.summary() == "cycle 2/3 complete: spec satisfied (margin 0.31 m), min clearance 1.20 m"
    j = c.to_json()
    assert j["min_clearance_m"] == 1.2 and j["traffic_clearance_m"] is None and j["cycle"] == 2
    assert CycleRecord(cycle=4, cycles=None, wall_start=0.0, satisfied=False, robustness=-0.5,
                       outcome="complete").summary() == "cycle 4 complete: spec VIOLATED (by 0.50 m), no obstacles"


# ----------------------------------------------------------------------------- over MAVLink


def _crc(items, mission_type=0):
    from mission_server.missions.items import MissionItem

    return plan_crc32(tuple(MissionItem(**{**it.to_dict(), "mission_type": mission_type}) for it in items))


@pytest.mark.slow
def test_three_resurvey_cycles_each_satisfy_the_spec(tmp_path):
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, resurvey=3)
    rig = Rig(settings, speedup=4.0)
    store = StateStore(tmp_path / "state")
    rig.server.state_store = store  # as serve --state-dir gives it
    try:
        mission, fence = task_mission([(3.0, 0.0)]), exclusion_square(1.5, 0.0, 0.4)  # in the way
        rig.upload(mission, fence)
        assert rig.manager.wait_state(["ready", "refused"], 40) and rig.manager.state == "ready", rig.manager.events
        rig.gcs.command(300, 0, 0)
        assert rig.manager.wait_state(["complete", "aborted"], 180), rig.manager.events
        assert rig.manager.state == "complete", rig.manager.events
        cycles = rig.manager.cycles
        assert [c.cycle for c in cycles] == [1, 2, 3]
        for c in cycles:
            assert c.outcome == "complete" and c.satisfied and c.robustness > 0, c.to_json()
            assert c.min_clearance_to == "O1" and 0 < c.min_clearance < 5, c.to_json()
            assert c.tasks_done["T1"][0] == 1 and c.plan_cost > 0 and c.replans >= 1
            print(f"cycle {c.cycle}: {c.duration:.0f} s, robustness {c.robustness:.3f} m, "
                  f"min clearance {c.min_clearance:.3f} m, replans {c.replans} ({c.late} late)")
        all_texts = texts(rig.gcs)
        for k in (1, 2, 3):
            assert any(t.startswith(f"cycle {k}/3 complete: spec satisfied") for t in all_texts), all_texts
        assert any(t.startswith("mission complete: 3 cycles, 3 satisfied") for t in all_texts), all_texts
        planned = [t for t in all_texts if t.startswith("cycle ") and " plan: cost" in t]
        assert len(planned) == 2, all_texts  # cycles 2 and 3 were planned in flight
        msgs = list(rig.gcs.msgs)
        reached = [m.seq for m in msgs if m.get_type() == "MISSION_ITEM_REACHED"]
        assert reached.count(1) == 3 and reached.count(2) == 3, reached  # the task, the last item: once a cycle
        current = [(m.seq, m.mission_state) for m in msgs if m.get_type() == "MISSION_CURRENT"]
        restarts = sum(1 for a, b in zip(current, current[1:]) if b[0] < a[0] and b[1] == 3)
        assert restarts >= 2, current  # back to the first item (MISSION_STATE_ACTIVE) at cycles 2 and 3
        assert current[-1] == (3, 5) or (3, 5) in current[-3:]  # seq = total, complete
        # no landing between cycles: OFFBOARD and in the air from the first OFFBOARD to the end
        hbs = vehicle_heartbeats(msgs)
        first = next(i for i, hb in hbs if offboard_shown(hb))
        end, _ = wait_text(rig.gcs, lambda t: t.startswith("mission complete"), 1)
        flying = [hb for i, hb in hbs if first <= i < end]
        assert flying and all(offboard_shown(hb) and hb.base_mode & 128 for hb in flying)
        heights = [-m.z for m in msgs[first:end] if m.get_type() == "LOCAL_POSITION_NED"]
        assert min(heights) > 0.5, min(heights)
        # one record per cycle (and per plan) in the state store; nothing left to resume
        recs = store.records("cycle")
        assert [r["cycle"] for r in recs] == [1, 2, 3] and all(r["satisfied"] for r in recs)
        assert all(r["min_clearance_m"] > 0 and r["plan_key"][0] == _crc(mission) for r in recs)
        assert len(store.records("plan")) >= 3 and store.load_progress() is None
        deadline = time.monotonic() + 20
        while rig.stub.armed and time.monotonic() < deadline:  # land at the end
            time.sleep(0.05)
        assert not rig.stub.armed
    finally:
        rig.close()


@pytest.mark.slow
def test_an_upload_during_a_cycle_changes_the_next_and_a_clear_ends_the_loop():
    settings = ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2, resurvey=True, end_action="hold")
    rig = Rig(settings, speedup=4.0)
    try:
        a, b = one_task_mission(2.5, 1.0), one_task_mission(-2.0, 2.0)
        rig.upload(a)
        assert rig.manager.wait_state(["ready", "refused"], 40) and rig.manager.state == "ready", rig.manager.events
        rig.gcs.command(300, 0, 0)
        i, _ = wait_text(rig.gcs, lambda t: t.startswith("cycle 1 start"), 60)
        assert i >= 0, texts(rig.gcs)
        result, opaque = upload(rig.gcs, b)  # a ground station's upload, while cycle 1 flies
        assert result == MissionResult.ACCEPTED and opaque == _crc(b)
        assert wait_text(rig.gcs, lambda t: t.startswith("mission plan accepted: it takes effect at the next"), 5)[1]
        j, _ = wait_text(rig.gcs, lambda t: t.startswith("cycle 2 start"), 90, i)
        assert j > i, texts(rig.gcs)
        assert rig.manager.state == "flying"
        n = len(rig.gcs.msgs)
        rig.gcs.conn.mav.mission_clear_all_send(1, 1, 0)
        ack = rig.gcs.wait(lambda m: m.get_type() == "MISSION_ACK" and m.mission_type == 0, 5)
        assert ack is not None and ack.type == 0  # accepted: the loop ends with this cycle
        assert wait_text(rig.gcs, lambda t: t.startswith("mission cleared: the resurvey ends"), 5, n)[1]
        assert rig.manager.wait_state(["complete", "aborted"], 90), rig.manager.events
        assert rig.manager.state == "complete", rig.manager.events
        cycles = rig.manager.cycles
        assert [c.cycle for c in cycles] == [1, 2] and all(c.satisfied for c in cycles)
        assert cycles[0].plan_key[0] == _crc(a) and cycles[1].plan_key[0] == _crc(b)
        flown = rig.manager.flight.flown  # cycle 2 went to b's task, not a's
        assert np.min(np.linalg.norm(flown - [-2.0, 2.0], axis=1)) < 0.75
        assert np.min(np.linalg.norm(flown - [2.5, 1.0], axis=1)) > 1.5
        all_texts = texts(rig.gcs)
        assert any(t.startswith("resurvey ends after cycle 2: the mission was cleared") for t in all_texts), all_texts
        assert any(t == "holding at the end of the mission" for t in all_texts), all_texts
        assert rig.stub.armed and rig.stub.mode == "HOLD"  # end_action hold: it stays up
    finally:
        rig.close()


def test_a_single_mission_still_refuses_uploads_while_it_flies():
    rig = Rig(ManagerSettings(**quick_flight(), time_limit=20, preplan_delay=0.2), speedup=4.0)
    try:
        a = one_task_mission(2.5, 1.0)
        rig.upload(a)
        assert rig.manager.wait_state(["ready", "refused"], 40) and rig.manager.state == "ready"
        rig.gcs.command(300, 0, 0)
        assert wait_text(rig.gcs, lambda t: t.startswith("mission start"), 30)[1] is not None
        result, _ = upload(rig.gcs, one_task_mission(-2.0, 2.0))
        assert result == MissionResult.DENIED
        assert rig.manager.wait_state(["complete", "aborted"], 60) and rig.manager.state == "complete"
        assert rig.server.plan(0) and plan_crc32(rig.server.plan(0)) == _crc(a)
        assert len(rig.manager.cycles) == 1 and rig.manager.cycles[0].cycles == 1
    finally:
        rig.close()
