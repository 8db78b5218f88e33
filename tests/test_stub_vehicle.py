"""The stub vehicle: frames, controllers and modes on their own, then over MAVLink.

The MAVLink tests start ``python -m sitl_stubs.vehicle`` as a subprocess on a free UDP port
of 127.0.0.1 (with --speedup), talk to it with pymavlink and with the real ``mavsdk``
package, and kill it at the end. Every wait is bounded.
"""

from __future__ import annotations

import concurrent.futures
import math
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from sitl_stubs import StubVehicle  # noqa: E402
from sitl_stubs.control import Setpoint  # noqa: E402
from sitl_stubs.geo import LocalFrame, attitude_enu_to_ned, enu_to_ned, yaw_enu_to_ned  # noqa: E402
from sitl_stubs.models import load_stub_model  # noqa: E402
from sitl_stubs.px4_modes import custom_mode, decode_custom_mode, mode_from_px4  # noqa: E402
from sitl_stubs.sim import FlightMode, LandedState, VehicleSim  # noqa: E402
from tests.loopback import free_udp_port  # noqa: E402

mavlink = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[1]
HOME = (47.397742, 8.545594, 488.0)
SPEEDUP = 5.0


# ----------------------------------------------------------------------------- helpers

def run_sim(sim: VehicleSim, seconds: float, sp: Setpoint | None = None, record=None) -> None:
    """Step ``sim`` for ``seconds`` simulated seconds, re-sending ``sp`` every step."""
    for _ in range(int(round(seconds / sim.dt))):
        if sp is not None:
            sim.set_setpoint(sp)
        sim.step()
        if record is not None:
            record.append((sim.x.copy(), sim.u.copy()))


def armed_offboard(model: str, sp: Setpoint) -> VehicleSim:
    sim = VehicleSim(load_stub_model(model))
    assert sim.arm()[0]
    sim.set_setpoint(sp)
    assert sim.set_mode(FlightMode.OFFBOARD) == (True, "offboard")
    return sim


class StubProcess:
    """``python -m sitl_stubs.vehicle`` on a free port, killed by :meth:`stop`."""

    def __init__(self, model: str = "quadrotor", speedup: float = SPEEDUP) -> None:
        self.port = free_udp_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_stubs.vehicle", "--model", model,
             "--mavlink", f"udpin:127.0.0.1:{self.port}", "--home", ",".join(map(str, HOME)),
             "--speedup", str(speedup)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        line = self.proc.stdout.readline() if ready else ""
        if "ready" not in line:
            self.stop()
            raise RuntimeError(f"stub did not start: {line!r} {self.proc.stderr.read()}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture
def stub():
    s = StubProcess()
    yield s
    s.stop()
    assert s.proc.returncode in (0, -15), s.proc.stderr.read()


def connect(port: int):
    """A pymavlink ground station that has introduced itself to the stub."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                      source_component=190)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if hb is not None and hb.get_srcSystem() == 1:
            return conn, hb
    raise AssertionError("no heartbeat from the stub within 10 s")


def wait_msg(conn, kind, timeout: float = 5.0, cond=lambda m: True):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = max(deadline - time.monotonic(), 0.01)
        m = conn.recv_match(type=kind, blocking=True, timeout=left)
        if m is not None and m.get_srcSystem() == 1 and cond(m):
            return m
    raise AssertionError(f"no {kind} within {timeout} s")


def command(conn, cmd: int, *params: float, timeout: float = 5.0) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return wait_msg(conn, "COMMAND_ACK", timeout, lambda m: m.command == cmd).result


def bounded(fn, *args, timeout: float = 15.0):
    """A blocking MAVSDK call with a deadline."""
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    try:
        return pool.submit(fn, *args).result(timeout=timeout)
    finally:
        pool.shutdown(wait=False)


# ----------------------------------------------------------------------------- frames

def test_local_frame_round_trip_and_scale():
    f = LocalFrame(*HOME)
    lat, lon, alt = f.to_global(100.0, -50.0, -2.0)
    assert alt == pytest.approx(490.0)
    assert (lat - HOME[0]) * 111_200 == pytest.approx(100.0, rel=0.01)   # ~111.2 km per degree
    assert lon < HOME[1]                                                   # west
    n, e, d = f.to_local(lat, lon, alt)
    assert (n, e, d) == pytest.approx((100.0, -50.0, -2.0), abs=1e-6)
    with pytest.raises(ValueError, match="latitude"):
        LocalFrame(95.0, 0.0, 0.0)


def test_enu_ned_conversions():
    assert enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)      # facing east
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)      # facing north
    # nose down (ENU pitch > 0 accelerates forward) is negative pitch in NED/FRD
    assert attitude_enu_to_ned(0.1, 0.2, 0.0)[:2] == pytest.approx((0.1, -0.2))


def test_px4_custom_modes():
    assert custom_mode(FlightMode.OFFBOARD) == 6 << 16
    assert decode_custom_mode(custom_mode(FlightMode.HOLD)) == (4, 3)
    for mode in FlightMode:
        assert mode_from_px4(*decode_custom_mode(custom_mode(mode))) == mode
    assert mode_from_px4(3, 0) is None  # POSCTL: not a stub mode


# ----------------------------------------------------------------------------- controllers

def test_model_parameters_come_from_the_embedded_scenarios():
    quad = load_stub_model("quadrotor")
    assert quad.mass == 1.0 and quad.inertia == (0.01, 0.01, 0.02)
    assert quad.bounds["phi"] == (-0.3, 0.3) and quad.bounds["thrust"] == (-5.0, 5.0)
    assert load_stub_model("car").bounds["speed"] == (0.0, 3.0)
    assert load_stub_model("double_integrator").bounds["ax"] == (-2.0, 2.0)
    with pytest.raises(ValueError, match="unknown model"):
        load_stub_model("boat")


def test_quadrotor_reaches_a_position_setpoint_within_its_bounds():
    target = (3.0, -2.0, 2.0)
    sim = armed_offboard("quadrotor", Setpoint(position=target))
    rec = []
    run_sim(sim, 12.0, Setpoint(position=target), rec)
    assert np.allclose(sim.position, target, atol=0.02)
    assert np.linalg.norm(sim.velocity) < 0.02
    X = np.array([r[0] for r in rec])
    U = np.array([r[1] for r in rec])
    assert np.abs(X[:, 3:6]).max() <= 2.0 + 1e-6            # velocity bound
    assert np.abs(X[:, 6:8]).max() <= 0.3 + 0.02             # tilt bound (small overshoot)
    assert np.abs(X[:, 9:11]).max() <= 2.0 + 1e-6            # rate bound
    assert np.abs(U[:, 0]).max() <= 5.0 + 1e-9               # |F - m g|
    assert np.abs(U[:, 1:3]).max() <= 0.1 + 1e-9             # torques
    assert abs(sim.attitude[2]) < 0.02                       # yaw held at 0 (east)


def test_quadrotor_tracks_velocity_and_yaw_feedforward():
    # climb and turn to face north, then fly north at 1 m/s
    sim = armed_offboard("quadrotor", Setpoint(position=(0.0, 0.0, 2.0)))
    run_sim(sim, 5.0, Setpoint(position=(0.0, 0.0, 2.0), yaw=math.pi / 2))
    assert yaw_enu_to_ned(sim.attitude[2]) == pytest.approx(0.0, abs=0.02)
    sp = Setpoint(position=(math.nan, math.nan, 2.0), velocity=(0.0, 1.0, math.nan),
                  yaw=math.pi / 2)
    run_sim(sim, 0.3, sp)
    roll, pitch, _ = attitude_enu_to_ned(*sim.attitude)
    assert pitch < -0.05 and abs(roll) < 0.01   # accelerating forward: nose down in NED
    run_sim(sim, 6.0, sp)
    assert sim.velocity == pytest.approx((0.0, 1.0, 0.0), abs=0.02)
    assert sim.attitude[2] == pytest.approx(math.pi / 2, abs=0.02)
    assert sim.position[2] == pytest.approx(2.0, abs=0.02)


def test_car_drives_to_a_point_behind_it_without_reversing():
    target = (-2.0, 1.5, 0.0)
    sim = armed_offboard("car", Setpoint(position=target))
    rec = []
    run_sim(sim, 15.0, Setpoint(position=target), rec)
    assert math.dist(sim.position[:2], target[:2]) < 0.1
    U = np.array([r[1] for r in rec])
    assert U[:, 0].min() >= 0.0 and U[:, 0].max() <= 3.0
    assert np.abs(U[:, 1]).max() <= 1.5


def test_double_integrator_pd_converges_and_saturates():
    target = (6.0, 4.0, 0.0)
    sim = armed_offboard("double_integrator", Setpoint(position=target))
    rec = []
    run_sim(sim, 12.0, Setpoint(position=target), rec)
    assert np.allclose(sim.position[:2], target[:2], atol=0.01)
    X = np.array([r[0] for r in rec])
    U = np.array([r[1] for r in rec])
    assert 1.95 < np.abs(X[:, 2:4]).max() <= 2.0 + 1e-9     # cruises at the velocity bound
    assert np.abs(U).max() <= 2.0 + 1e-12


def test_offboard_needs_a_setpoint_and_fails_safe_after_one_simulated_second():
    sim = VehicleSim(load_stub_model("double_integrator"))
    sim.arm()
    assert sim.set_mode(FlightMode.OFFBOARD)[0] is False
    assert "Offboard denied" in sim.pop_messages()[-1][1]
    sp = Setpoint(velocity=(1.0, 0.0, 0.0))
    sim.set_setpoint(sp)
    assert sim.set_mode(FlightMode.OFFBOARD)[0]
    run_sim(sim, 3.0, sp)
    run_sim(sim, 0.95)                              # setpoints stop: still offboard
    assert sim.mode == FlightMode.OFFBOARD and not sim.failsafe
    run_sim(sim, 0.1)
    assert sim.mode == FlightMode.HOLD and sim.failsafe
    assert any("Offboard lost" in text for _, text in sim.pop_messages())
    run_sim(sim, 4.0)                               # holds: brakes and comes back
    assert np.linalg.norm(sim.velocity) < 0.05


def test_takeoff_land_and_disarm_rules():
    sim = VehicleSim(load_stub_model("quadrotor"))
    assert sim.takeoff()[0] is False                 # disarmed
    sim.arm()
    assert sim.landed_state == LandedState.ON_GROUND
    assert sim.takeoff(1.5)[0]
    run_sim(sim, 0.5)
    assert sim.landed_state == LandedState.TAKEOFF
    run_sim(sim, 5.0)
    assert sim.mode == FlightMode.HOLD and sim.position[2] == pytest.approx(1.5, abs=0.05)
    assert sim.landed_state == LandedState.IN_AIR
    assert sim.disarm()[0] is False and sim.armed   # not in the air
    assert sim.land()[0]
    run_sim(sim, 8.0)
    assert sim.position[2] == 0.0 and not sim.armed and sim.mode == FlightMode.HOLD
    sim.arm()
    sim.takeoff(1.0)
    run_sim(sim, 4.0)
    assert sim.disarm(force=True)[0]                 # kill switch: falls
    run_sim(sim, 2.0)
    assert sim.position[2] == 0.0


# ----------------------------------------------------------------------------- over MAVLink

def test_identity_capabilities_home_and_empty_missions(stub):
    conn, hb = connect(stub.port)
    try:
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.get_srcComponent() == 1
        assert command(conn, mavlink.MAV_CMD_REQUEST_MESSAGE,
                       mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mavlink.MAV_RESULT_ACCEPTED
        ver = wait_msg(conn, "AUTOPILOT_VERSION")
        for cap in (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
                    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
                    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                    mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED):
            assert ver.capabilities & cap
        assert command(conn, mavlink.MAV_CMD_REQUEST_MESSAGE,
                       mavlink.MAVLINK_MSG_ID_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
        home = wait_msg(conn, "HOME_POSITION")
        assert (home.latitude, home.longitude, home.altitude) == (
            round(HOME[0] * 1e7), round(HOME[1] * 1e7), round(HOME[2] * 1000))
        command(conn, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        assert wait_msg(conn, "GPS_GLOBAL_ORIGIN").latitude == round(HOME[0] * 1e7)
        for kind in ("SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT",
                     "LOCAL_POSITION_NED", "ATTITUDE"):
            wait_msg(conn, kind, 3.0)
        for mission_type in (0, 1, 2):
            conn.mav.mission_request_list_send(1, 1, mission_type)
            count = wait_msg(conn, "MISSION_COUNT", 3.0,
                             lambda m, t=mission_type: m.mission_type == t)
            assert count.count == 0
        conn.mav.param_request_list_send(1, 1)
        pv = wait_msg(conn, "PARAM_VALUE", 3.0)
        assert pv.param_count >= 1
        assert command(conn, 31000) == mavlink.MAV_RESULT_UNSUPPORTED   # unknown command
        assert command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mavlink.MAVLINK_MSG_ID_ATTITUDE, 200_000) == mavlink.MAV_RESULT_ACCEPTED
    finally:
        conn.close()


def test_arm_takeoff_offboard_setpoint_and_failsafe_over_pymavlink(stub):
    conn, _ = connect(stub.port)
    try:
        assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        wait_msg(conn, "HEARTBEAT", 3.0, lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert command(conn, mavlink.MAV_CMD_NAV_TAKEOFF, *[0] * 6,
                       HOME[2] + 2.0) == mavlink.MAV_RESULT_ACCEPTED
        wait_msg(conn, "LOCAL_POSITION_NED", 10.0, lambda m: m.z < -1.9)

        target = (2.0, -1.0, -2.5)   # north, east, down

        def send_setpoint():
            conn.mav.set_position_target_local_ned_send(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576, *target, 0, 0, 0, 0, 0, 0, 0, 0)

        # offboard without a recent setpoint stream is refused for now, as PX4 does it
        # (TEMPORARILY_REJECTED; the takeoff took > 1 s sim)
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        send_setpoint()
        assert command(conn, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_ACCEPTED
        wait_msg(conn, "HEARTBEAT", 3.0, lambda m: decode_custom_mode(m.custom_mode)[0] == 6)
        deadline = time.monotonic() + 15.0
        reached = None
        next_send = 0.0
        while time.monotonic() < deadline and reached is None:
            if time.monotonic() >= next_send:       # 20 Hz wall = 4 Hz simulated
                send_setpoint()
                next_send = time.monotonic() + 0.05
            m = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
            if m is not None and math.dist((m.x, m.y, m.z), target) < 0.05:
                reached = m
        assert reached is not None, "the setpoint was not reached"
        gp = wait_msg(conn, "GLOBAL_POSITION_INT")
        lat, lon, alt = LocalFrame(*HOME).to_global(*target)
        assert gp.lat == pytest.approx(lat * 1e7, abs=10)        # 1e-7 deg is about 1 cm
        assert gp.lon == pytest.approx(lon * 1e7, abs=15)
        assert gp.relative_alt == pytest.approx(2500, abs=60)
        # stop streaming: within 1 simulated second (0.2 s wall) the vehicle holds and says so
        text = wait_msg(conn, "STATUSTEXT", 5.0, lambda m: "Offboard lost" in m.text)
        assert text.severity == mavlink.MAV_SEVERITY_WARNING
        hb = wait_msg(conn, "HEARTBEAT", 3.0, lambda m: decode_custom_mode(m.custom_mode) == (4, 3))
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        m = wait_msg(conn, "LOCAL_POSITION_NED")
        assert math.dist((m.x, m.y, m.z), target) < 0.1
        # disarming in the air is denied
        assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_DENIED
    finally:
        conn.close()


def test_in_process_stub_vehicle_library_entry():
    port = free_udp_port()
    with StubVehicle("car", f"udpin:127.0.0.1:{port}", HOME, speedup=10.0) as vehicle:
        conn, hb = connect(port)
        try:
            assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER
            assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
            assert vehicle.armed and vehicle.mode == "HOLD"
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                conn.mav.set_position_target_local_ned_send(   # position + velocity: 3520
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3520, 3.0, 4.0, 0, 0, 0, 0,
                    0, 0, 0, 0, 0)
                if vehicle.mode != "OFFBOARD":
                    command(conn, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
                if np.linalg.norm(vehicle.position_ned[:2] - (3.0, 4.0)) < 0.1:
                    break
                time.sleep(0.05)
            assert np.linalg.norm(vehicle.position_ned[:2] - (3.0, 4.0)) < 0.1
            assert vehicle.sim_time > 1.0 and vehicle.state_names == ("x", "y", "theta")
        finally:
            conn.close()
    assert not vehicle.running


def test_mavsdk_connect_arm_and_offboard(stub):
    pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw
    from mavsdk.plugins.telemetry import FlightMode as SdkMode
    from mavsdk.plugins.telemetry import Telemetry

    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpout://127.0.0.1:{stub.port}")
        system = bounded(sdk.first_autopilot, 10.0)
        assert system is not None, "MAVSDK found no autopilot"
        deadline = time.monotonic() + 10.0
        while not system.is_connected() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert system.is_connected()
        action, offboard, telemetry = Action(system), Offboard(system), Telemetry(system)
        bounded(action.arm)
        target = PositionNedYaw(3.0, 1.0, -2.0, 0.0)
        offboard.set_position_ned(target)
        bounded(offboard.start)
        start = None
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            pv = telemetry.position_velocity_ned().position
            if math.isfinite(pv.north_m):
                start = start or (pv.north_m, pv.east_m, pv.down_m)
                if math.dist((pv.north_m, pv.east_m, pv.down_m), (3.0, 1.0, -2.0)) < 0.1:
                    break
            time.sleep(0.05)
        end = (pv.north_m, pv.east_m, pv.down_m)
        assert start is not None and math.dist(end, (3.0, 1.0, -2.0)) < 0.1
        deadline = time.monotonic() + 5.0
        while telemetry.flight_mode() != SdkMode.OFFBOARD and time.monotonic() < deadline:
            time.sleep(0.05)
        assert telemetry.flight_mode() == SdkMode.OFFBOARD and telemetry.armed()
        bounded(offboard.stop)
        deadline = time.monotonic() + 5.0
        while telemetry.flight_mode() != SdkMode.HOLD and time.monotonic() < deadline:
            time.sleep(0.05)
        assert telemetry.flight_mode() == SdkMode.HOLD
    finally:
        sdk.destroy()
