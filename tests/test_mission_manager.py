"""The mission manager and the setpoint stream.

Unit parts (no sockets): the plan -> setpoint reference (Hermite interpolation, ENU -> NED,
type_mask), the streamer's rate, telemetry -> planner state, STATUSTEXT chunks, settings.
MAVLink parts on 127.0.0.1 with free ports, every wait bounded: the stub vehicle in a thread
(:class:`sitl_stubs.StubVehicle`), a :class:`MissionServer` with the manager attached, and a
pymavlink ground station: an infeasible mission is refused with COMMAND_ACK DENIED and a
STATUSTEXT and the vehicle never arms; a one-task mission is flown to the end (arm, take-off,
offboard, MISSION_ITEM_REACHED, MISSION_CURRENT seq = total with MISSION_STATE_COMPLETE,
landed).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from encoders.heuristics.staged import rest_at_end, staged_plan  # noqa: E402
from mission_server.flight.checks import dwell_done  # noqa: E402
from mission_server.flight.margins import derate_bounds  # noqa: E402
from mission_server.flight.setpoints import (  # noqa: E402
    TYPE_MASK_POSITION,
    TYPE_MASK_POSITION_VELOCITY,
    TYPE_MASK_POSITION_VELOCITY_ACCELERATION,
    PlanReference,
    Setpoint,
    SetpointStreamer,
    plan_motion,
    setpoint_message,
)
from mission_server.flight.settings import ManagerSettings, ManagerSettingsError  # noqa: E402
from mission_server.flight.telemetry import VehicleTelemetry, planner_state  # noqa: E402
from mission_server.mavlink.links import mavlink  # noqa: E402
from mission_server.mavlink.statustext import statustext_messages  # noqa: E402
from mission_server.missions.items import MissionItem  # noqa: E402
from tests.loopback import HOME, Rig, deg, one_task_mission, quick_flight  # noqa: E402
from vehicles import build_model  # noqa: E402


def received(msg, src=(1, 1)):
    """``msg`` as a receiver sees it (packed and parsed: header, source ids)."""
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mav.decode(bytearray(msg.pack(mav)))


# ----------------------------------------------------------------------------- setpoints


def di_plan(n=12, dt=0.5, seed=1):
    model = build_model("double_integrator", {"bounds": {"velocity": 5.0, "acceleration": 2.0}}, dt)
    rng = np.random.default_rng(seed)
    U = rng.uniform(-1.5, 1.5, size=(n, 2))
    X = np.zeros((n + 1, 4))
    X[0] = [1.0, -2.0, 0.3, 0.1]
    for k in range(n):
        X[k + 1] = model.step(X[k], U[k])
    return model, X, U


def test_hermite_reference_reproduces_the_double_integrator_between_samples():
    model, X, U = di_plan()
    ref = PlanReference.from_plan(model, X, altitude=2.0)
    dt = model.dt
    for k in (0, 3, 7, 11):
        for s in (0.0, 0.25, 0.5, 0.9):
            tau = s * dt
            p = X[k, :2] + X[k, 2:] * tau + 0.5 * U[k] * tau**2
            v = X[k, 2:] + U[k] * tau
            sp = ref.sample(k * dt + tau)
            np.testing.assert_allclose(sp.position[:2], p, atol=1e-9)
            np.testing.assert_allclose(sp.velocity[:2], v, atol=1e-9)
            np.testing.assert_allclose(sp.acceleration[:2], U[k], atol=1e-9)
            assert sp.position[2] == 2.0 and sp.velocity[2] == 0.0
    # before the start: the first point, at rest; after the end: hold the last one
    assert np.allclose(ref.sample(-1.0).position[:2], X[0, :2]) and not ref.sample(-1.0).velocity.any()
    end = ref.sample(100.0)
    assert np.allclose(end.position[:2], X[-1, :2]) and not end.velocity.any() and not end.acceleration.any()


def test_reference_without_velocity_states_is_linear_with_chord_velocity():
    model = build_model("car", {"headings": 8, "nominal_speed": 1.0, "bounds": {"speed": [0, 3], "turn_rate": 1.5}},
                        1.0)
    X = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 1.5]])
    P, V, hermite = plan_motion(model, X, altitude=0.0)
    assert not hermite
    ref = PlanReference.from_plan(model, X)
    sp = ref.sample(1.5)
    np.testing.assert_allclose(sp.position, [1.0, 1.0, 0.0])
    np.testing.assert_allclose(sp.velocity, [0.0, 2.0, 0.0])


def test_setpoint_message_converts_enu_to_ned_and_sets_the_type_mask():
    sp = Setpoint(1.0, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]), np.array([0.01, 0.02, 0.03]))
    m = received(setpoint_message(sp, 1234, 1, 1))
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert m.coordinate_frame == 1 and m.type_mask == TYPE_MASK_POSITION_VELOCITY == 3520
    assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -3.0))       # north, east, down
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.2, 0.1, -0.3))
    assert (m.afx, m.afy, m.afz) == (0.0, 0.0, 0.0)
    assert m.time_boot_ms == 1234 and (m.target_system, m.target_component) == (1, 1)
    a = received(setpoint_message(sp, 0, type_mask=TYPE_MASK_POSITION_VELOCITY_ACCELERATION))
    assert a.type_mask == 3072 and (a.afx, a.afy, a.afz) == pytest.approx((0.02, 0.01, -0.03))
    p = received(setpoint_message(sp, 0, type_mask=TYPE_MASK_POSITION))
    assert p.type_mask == 3576 and (p.vx, p.vy, p.vz) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="type_mask"):
        setpoint_message(sp, 0, type_mask=0)


def test_streamer_keeps_its_rate_and_survives_errors():
    sent: list[float] = []
    calls = {"n": 0}

    def make():
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("boom")
        return "msg"

    rate = {"hz": 50.0}
    s = SetpointStreamer(lambda m: sent.append(time.monotonic()), make, lambda: rate["hz"]).start()
    try:
        time.sleep(0.6)
        n1 = len(sent)
        rate["hz"] = 100.0
        time.sleep(0.4)
    finally:
        s.stop()
    assert s.errors == 1 and not s.running
    assert 20 <= n1 <= 32, n1                      # 50 Hz for 0.6 s
    assert 30 <= len(sent) - n1 <= 44, len(sent) - n1  # then 100 Hz for 0.4 s
    assert max(np.diff(sent)) < 0.25  # a loaded machine may stall a thread for a while


# ----------------------------------------------------------------------------- telemetry


def quad():
    return build_model("quadrotor", {"mass": 1.0, "inertia": [0.01, 0.01, 0.02],
                                     "bounds": {"velocity": 2.0, "angle": 0.3, "angular_rate": 2.0}}, 0.5)


def test_planner_state_from_telemetry_enu_and_attitude():
    model = quad()
    ref = np.arange(10, dtype=float) * 0.01
    pos, vel = np.array([1.0, 2.0, 1.5]), np.array([0.5, -0.25, 0.1])
    # facing east (NED yaw pi/2 = ENU yaw 0): roll = phi, pitch_ned = -theta
    x = planner_state(model, ref, pos, vel, (0.1, -0.2, math.pi / 2, 0.3, -0.4, 0.0))
    names = model.state_names
    got = dict(zip(names, x))
    assert (got["x"], got["y"], got["z"]) == (1.0, 2.0, 1.5)
    assert (got["vx"], got["vy"], got["vz"]) == (0.5, -0.25, 0.1)
    assert got["phi"] == pytest.approx(0.1) and got["theta"] == pytest.approx(0.2)
    assert got["p"] == pytest.approx(0.3) and got["q"] == pytest.approx(0.4)
    # facing north (ENU yaw pi/2): pitching forward accelerates north = the world's -phi
    y = dict(zip(names, planner_state(model, ref, pos, vel, (0.0, -0.1, 0.0, 0.0, 0.0, 0.0))))
    assert y["theta"] == pytest.approx(0.0, abs=1e-12) and y["phi"] == pytest.approx(-0.1)
    # clipped to the model's bounds
    z = dict(zip(names, planner_state(model, ref, pos, np.array([3.0, 0, 0]), None)))
    assert z["vx"] == 2.0 and z["phi"] == ref[names.index("phi")]


def test_telemetry_clock_interpolation_and_speedup():
    tel = VehicleTelemetry((1, 191))
    t0 = time.monotonic()
    for i in range(60):  # 4 vehicle seconds per wall second, messages every 10 ms
        m = received(mavlink.MAVLink_local_position_ned_message(int(1000 + i * 40), 2.0 * i * 0.04, 1.0, -1.5,
                                                                2.0, 0.0, 0.0))
        tel.update(m)
        time.sleep(max(0.0, t0 + (i + 1) * 0.01 - time.monotonic()))
    assert tel.speedup == pytest.approx(4.0, rel=0.25)
    pos, vel = tel.state_at(1.02)  # between the messages at 1.00 and 1.04 s
    np.testing.assert_allclose(pos, [1.0, 0.04, 1.5], atol=1e-9)  # ENU: east = y, north = x, up = -z
    np.testing.assert_allclose(vel, [0.0, 2.0, 0.0])
    hb = received(mavlink.MAVLink_heartbeat_message(2, 12, 1 | 128, 6 << 16, 4, 3))
    tel.update(hb)
    assert tel.armed and tel.in_offboard()
    ack = received(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 1, 191))
    tel.update(ack)
    assert tel.wait_ack(400, 0.1) == 0 and tel.wait_ack(400, 0.05) is None


def test_statustext_chunks():
    text = "mission infeasible: " + "x" * 100
    msgs = statustext_messages(3, text)
    assert len(msgs) == 3 and len({m.id for m in msgs}) == 1 and msgs[0].id > 0
    assert [m.chunk_seq for m in msgs] == [0, 1, 2]
    joined = b"".join(m.text if isinstance(m.text, bytes) else m.text.encode() for m in msgs)
    assert joined.decode() == text
    assert len(statustext_messages(6, "plan found")) == 1


def test_settings_and_small_pieces():
    s = ManagerSettings.from_config({"mission_spec": {"dt": 1.0}, "mission_manager": {"window": 5}}, ordered=True)
    assert s.spec.ordered and s.spec.dt == 1.0 and s.window == 5
    with pytest.raises(ManagerSettingsError, match="unknown setting"):
        ManagerSettings.from_config({"mission_manager": {"windw": 5}})
    with pytest.raises(ManagerSettingsError, match="type_mask"):
        ManagerSettings(type_mask=7)
    with pytest.raises(ManagerSettingsError, match="derate"):
        ManagerSettings(derate=0.0)
    d = derate_bounds({"bounds": {"velocity": 2.0, "angle": 0.3, "z": [0.5, 3.0], "speed": [0.0, 3.0]}}, 0.5)
    assert d["bounds"] == {"velocity": 1.0, "angle": 0.15, "z": [0.5, 3.0], "speed": [0.0, 1.5]}
    assert dwell_done(np.array([0, 1, 1, 0, 1, 1, 1, 1], bool), 2) == 6
    assert dwell_done(np.array([1, 1], bool), 2) is None


def test_staged_plan_does_the_tasks_one_by_one_and_stops_in_the_end_region():
    from encoders.encoding.problem import EncoderOptions
    from encoders.mtl import holds
    from encoders.regions import labels
    from mission_server.missions.spec_settings import MissionSpecSettings
    from mission_server.missions.translation import mission_to_scenario

    hx, hy = deg(0.0, 0.0)
    mission = [MissionItem(0, 6, 16, param1=2.0, param2=0.75, x=deg(3.0, 0.0)[0], y=deg(3.0, 0.0)[1], z=1.0),
               MissionItem(1, 6, 19, param1=1.0, param3=0.75, x=deg(3.0, 3.0)[0], y=deg(3.0, 3.0)[1], z=1.0)]
    fence = [MissionItem(i, 5, 5002, param1=4.0, x=deg(*v)[0], y=deg(*v)[1], mission_type=1)
             for i, v in enumerate([(1.0, 1.0), (2.0, 1.0), (2.0, 2.0), (1.0, 2.0)])]
    sc = mission_to_scenario(mission, fence, (), HOME, MissionSpecSettings(vehicle="double_integrator", dt=1.0))
    opts = EncoderOptions(inset=0.1, clearance=0.1)
    rest = rest_at_end(sc.vehicle, sc.regions, sc.end_region, 0.0)
    X, U = staged_plan(sc.problem(), opts, "highs", stage_time=3.0, rest=rest)
    P = X[:, list(sc.vehicle.position_index)]
    assert holds(sc.spec, labels(sc.regions, P, sc.dt), sc.dt)
    np.testing.assert_allclose(X[-1], rest(P[-1]), atol=1e-5)  # at rest at HOME's centre
    for k in range(len(U)):  # the model's own dynamics
        np.testing.assert_allclose(sc.vehicle.step(X[k], U[k]), X[k + 1], atol=1e-6)
    assert staged_plan(sc.problem(), opts, "highs", stage_time=3.0, rest=rest, max_horizon=4) is None  # too short


# ----------------------------------------------------------------------------- over MAVLink


def test_infeasible_mission_is_refused_and_the_vehicle_never_arms():
    settings = ManagerSettings(spec={"dt": 1.0, "horizon": 8}, time_limit=10, preplan_delay=0.2)
    rig = Rig(settings)
    try:
        rig.upload(one_task_mission(30.0, 0.0))  # 30 m away, 8 s to get there and stay 2 s
        assert rig.manager.wait_state(["refused", "ready"], 30) and rig.manager.state == "refused"
        rig.gcs.command(300, 0, 0)  # MAV_CMD_MISSION_START
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 300, 5)
        assert ack is not None and ack.result == 2  # DENIED
        assert rig.gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("mission infeasible"), 3)
        rig.gcs.command(176, 1, 4, 4)  # DO_SET_MODE AUTO.MISSION (MAVSDK's start_mission)
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 176, 5)
        assert ack is not None and ack.result == 2
        time.sleep(0.5)
        assert not rig.armed_ever and not rig.stub.armed and rig.stub.mode == "HOLD"
        assert not any(t.startswith("Armed") for t in rig.gcs.texts())
    finally:
        rig.close()


def test_mission_the_translation_rejects_is_refused():
    rig = Rig(ManagerSettings(**quick_flight(), time_limit=10, preplan_delay=0.2))
    try:
        hx, hy = deg(0.0, 0.0)
        fence = [MissionItem(i, 5, 5002, param1=4.0, x=deg(*v)[0], y=deg(*v)[1], mission_type=1)
                 for i, v in enumerate([(1.0, -1.0), (4.0, -1.0), (4.0, 3.0), (1.0, 3.0)])]
        rig.upload(one_task_mission(2.5, 1.0), fence)  # the task point lies in the exclusion fence
        assert rig.manager.wait_state(["refused", "ready"], 30) and rig.manager.state == "refused"
        rig.gcs.command(300, 0, 0)
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 300, 5)
        assert ack is not None and ack.result == 2
        text = rig.gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("mission refused"), 3)
        assert text is not None and "O1" in "".join(rig.gcs.texts())
        assert not rig.armed_ever
    finally:
        rig.close()


def test_one_task_mission_is_flown_to_the_end():
    # a long preplan delay: the start arrives before any plan, gets IN_PROGRESS, then ACCEPTED
    settings = ManagerSettings(spec={"dt": 1.0}, time_limit=15, preplan_delay=60, speedup=None)
    rig = Rig(settings, speedup=4.0)
    # every setpoint as the vehicle gets it: (vehicle time, mode, frame, x, y, z)
    setpoints: list[tuple[float, str, int, float, float, float]] = []
    handle = rig.stub._on_set_position_target_local_ned

    def recording(msg) -> None:
        setpoints.append((rig.stub.sim.t, rig.stub.sim.mode.value, msg.coordinate_frame, msg.x, msg.y, msg.z))
        handle(msg)

    rig.stub._on_set_position_target_local_ned = recording
    try:
        rig.upload(one_task_mission(2.5, 1.0))
        rig.gcs.command(300, 0, 0)
        ack = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 300, 5)
        assert ack is not None and ack.result == 5  # IN_PROGRESS
        final = rig.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 300 and m.result != 5, 40)
        assert final is not None and final.result == 0 and final.target_system == 250, rig.manager.events
        assert any(t.startswith("plan found") for t in rig.gcs.texts())
        assert rig.manager.wait_state(["complete", "aborted"], 60), rig.manager.events
        f = rig.manager.flight
        assert rig.manager.state == "complete", (f.outcome, f.message, rig.manager.events)
        assert f.satisfied and "T1" in f.tasks_done
        reached = rig.gcs.wait(lambda m: m.get_type() == "MISSION_ITEM_REACHED" and m.seq == 1, 2)
        assert reached is not None
        done = rig.gcs.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.mission_state == 5, 3)
        assert done is not None and done.seq == done.total == 3
        texts = rig.gcs.texts()
        assert any(t.startswith("mission complete") for t in texts)
        # the flown LOCAL_POSITION_NED stayed in the task circle for 2 s
        T = np.array(f.telemetry)
        center = np.array([1.0, 2.5])  # north, east
        inside = np.linalg.norm(T[:, 1:3] - center, axis=1) <= 0.75
        t_in = T[inside, 0]
        assert t_in.size and any(np.all(inside[(T[:, 0] >= s) & (T[:, 0] <= s + 2.0)]) for s in t_in)
        # setpoints: at least 10 Hz of vehicle time, ENU -> NED (the stub flew to the task)
        assert rig.stub.sim.failsafe is False
        flown = [sp for sp in list(setpoints) if sp[1] == "OFFBOARD"]
        assert len(flown) > 20, len(setpoints)
        t_sp = np.array([sp[0] for sp in flown])
        rate = (len(t_sp) - 1) / (t_sp[-1] - t_sp[0])
        print(f"{len(t_sp)} setpoints in OFFBOARD over {t_sp[-1] - t_sp[0]:.1f} vehicle s: {rate:.1f} Hz, "
              f"longest gap {np.diff(t_sp).max():.2f} s")
        assert rate >= 10.0, rate
        assert all(sp[2] == mavlink.MAV_FRAME_LOCAL_NED for sp in flown)
        north, east, down = (np.array([sp[k] for sp in flown]) for k in (3, 4, 5))
        # the task is 2.5 m east, 1 m north at 1 m altitude: x north, y east, z down (negative up)
        assert np.min(np.hypot(north - 1.0, east - 2.5)) <= 0.75
        assert np.all(down < 0) and abs(np.median(down) + 1.0) < 0.2, np.median(down)
        assert rig.manager.wait_state(["complete"], 1)
        deadline = time.monotonic() + 10
        while rig.stub.armed and time.monotonic() < deadline:  # landing, then disarmed
            time.sleep(0.05)
        assert not rig.stub.armed
    finally:
        rig.close()


def test_a_mode_change_by_the_ground_station_aborts_the_mission():
    settings = ManagerSettings(**quick_flight(), time_limit=15, preplan_delay=0.2)
    rig = Rig(settings, speedup=2.0)
    try:
        rig.upload(one_task_mission(2.5, 1.0))
        assert rig.manager.wait_state(["ready", "refused"], 40) and rig.manager.state == "ready"
        rig.gcs.command(300, 0, 0)
        assert rig.manager.wait_state(["flying"], 5)
        deadline = time.monotonic() + 20
        while rig.stub.mode != "OFFBOARD" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rig.stub.mode == "OFFBOARD"
        rig.gcs.command(176, 1, 4, 3)  # the pilot asks for AUTO.LOITER: relayed to the vehicle
        assert rig.manager.wait_state(["aborted"], 10), rig.manager.events
        assert rig.gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("mission aborted"), 3)
        paused = rig.gcs.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.mission_state == 4, 3)
        assert paused is not None
        assert rig.stub.mode == "HOLD" and rig.manager.reference.streamer is None
    finally:
        rig.close()
