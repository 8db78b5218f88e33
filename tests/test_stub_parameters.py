"""The stub's parameters as QGroundControl loads them, through the mission server, for both dialects.

QGC 4.4 (v4.4.3) reads the names below without checking that they exist (Vehicle Setup: each
component's setupComplete at connect, the summaries, the pages); one missing name shows its
"Parameters are missing from firmware" popup. The lists are read off QGC's sources
(src/AutoPilotPlugins/PX4 and APM, FactPanelController.getParameterFact(-1, NAME) without
``false``), independently of the stub's own tables (sitl_stubs.parameters). The load itself is
QGC's: PARAM_REQUEST_LIST, every index 0..n-1 with one param_count, PARAM_REQUEST_READ by index
for gaps, PARAM_SET echoed, integers decoded as AUTOPILOT_VERSION's capabilities say (PX4
bytewise, ArduPilot C cast), and for ArduPilot a MAVLink FTP request for @PARAM/param.pck first,
which must fail at once (FileNotFound) for QGC to fall back to the list without a 15-20 s wait.
Everything on 127.0.0.1, every wait bounded.
"""

from __future__ import annotations

import os
import struct
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

from mission_server.mavlink.links import mavlink  # noqa: E402
from tests.loopback import start_stub_and_server  # noqa: E402
from tests.test_stub_vehicle import command, connect, wait_msg  # noqa: E402

RC_PX4 = [f"RC{n}_{k}" for n in range(1, 9) for k in ("MIN", "MAX", "TRIM", "REV")]
QGC_PX4 = [
    # Airframe (AirframeComponent.cc, AirframeComponentSummary.qml, AirframeComponentController.cc)
    "SYS_AUTOSTART", "SYS_AUTOCONFIG", "MAV_SYS_ID",
    # Sensors (SensorsComponent.cc, SensorsComponentSummary.qml, SensorsSetup.qml)
    "CAL_GYRO0_ID", "CAL_ACC0_ID", "CAL_MAG0_ID", "CAL_MAG1_ID", "CAL_MAG2_ID",
    "CAL_MAG0_ROT", "CAL_MAG1_ROT", "CAL_MAG2_ROT", "SENS_BOARD_ROT", "SENS_DPRES_OFF",
    # Radio (PX4RadioComponent.cc, PX4RadioComponentSummary.qml, RadioComponent.qml, RadioComponentController.cc)
    "COM_RC_IN_MODE", "RC_MAP_ROLL", "RC_MAP_PITCH", "RC_MAP_YAW", "RC_MAP_THROTTLE", "RC_MAP_FLAPS",
    "RC_MAP_AUX1", "RC_MAP_AUX2", "RC_MAP_PARAM1", "RC_MAP_PARAM2", "RC_MAP_PARAM3", *RC_PX4,
    # Flight Modes (FlightModesComponentSummary.qml, PX4SimpleFlightModes.qml and its controller)
    "RC_MAP_FLTMODE", *(f"COM_FLTMODE{n}" for n in range(1, 7)),
    "RC_MAP_ARM_SW", "RC_MAP_GEAR_SW", "RC_MAP_KILL_SW", "RC_MAP_LOITER_SW", "RC_MAP_OFFB_SW", "RC_MAP_RETURN_SW",
    "RC_ARMSWITCH_TH", "RC_GEAR_TH", "RC_KILLSWITCH_TH", "RC_LOITER_TH", "RC_OFFB_TH", "RC_RETURN_TH",
    # Power (PowerComponentSummary.qml, BatteryParams.qml)
    "BAT1_SOURCE", "BAT1_N_CELLS", "BAT1_V_CHARGED", "BAT1_V_EMPTY", "BAT1_V_LOAD_DROP",
    # Safety (SafetyComponentSummary.qml, SafetyComponent.qml)
    "RTL_RETURN_ALT", "RTL_DESCEND_ALT", "RTL_LAND_DELAY", "COM_RC_LOSS_T", "COM_LOW_BAT_ACT", "NAV_RCL_ACT",
    "NAV_DLL_ACT", "SDLOG_MODE", "GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "COM_DISARM_LAND", "CP_DIST",
    "COM_OBS_AVOID", "BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR", "COM_DL_LOSS_T",
    # Tuning (PX4TuningComponentCopter{Rate,Attitude,Velocity,Position}.qml)
    "MC_ROLLRATE_K", "MC_PITCHRATE_K", "MC_YAWRATE_K", "MC_ROLLRATE_D", "MC_PITCHRATE_D", "MC_ROLLRATE_I",
    "MC_PITCHRATE_I", "MC_YAWRATE_I", "MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "MPC_XY_VEL_P_ACC",
    "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC", "MPC_Z_VEL_D_ACC",
    "MPC_XY_P", "MPC_Z_P",
    # Camera (CameraComponent.qml)
    "TRIG_MODE",
]
RC_COPTER = [f"RC{n}_{k}" for n in range(1, 17) for k in ("MIN", "MAX", "TRIM", "REVERSED")]
QGC_ARDUCOPTER = [
    # Frame (APMAirframeComponent.cc, APMAirframeComponentSummary.qml)
    "FRAME_CLASS",
    # Radio (APMRadioComponent.cc, APMRadioComponentSummary.qml, RadioComponentController.cc)
    "RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_YAW", "RCMAP_THROTTLE", *RC_COPTER,
    # Flight Modes (APMFlightModesComponentSummary.qml, APMFlightModesComponent.qml)
    *(f"FLTMODE{n}" for n in range(1, 7)), *(f"RC{n}_OPTION" for n in range(6, 17)),
    # Sensors (APMSensorsComponent.cc, APMSensorParams.qml, APMSensorsComponent.qml)
    "COMPASS_DEV_ID", "COMPASS_DEV_ID2", "COMPASS_DEV_ID3", "COMPASS_USE", "COMPASS_USE2", "COMPASS_USE3",
    *(f"COMPASS_OFS{s}_{a}" for s in ("", "2", "3") for a in "XYZ"), "COMPASS_DEC",
    "INS_ACCOFFS_X", "INS_ACCOFFS_Y", "INS_ACCOFFS_Z", "AHRS_ORIENTATION",
    # Power and Safety (APMPowerComponentSummary.qml, APMSafetyComponent{,Summary}.qml)
    "BATT_MONITOR", "ARMING_CHECK", "FS_GCS_ENABLE", "FS_THR_ENABLE", "FS_THR_VALUE", "FENCE_ACTION",
    "FENCE_ENABLE", "FENCE_TYPE", "FENCE_ALT_MAX", "FENCE_MARGIN", "FENCE_RADIUS", "LAND_SPEED", "RTL_ALT",
    "RTL_LOIT_TIME", "RTL_ALT_FINAL",
    # Tuning (APMTuningComponentCopter.qml, with its advanced page)
    "ATC_RAT_RLL_P", "ATC_RAT_RLL_I", "ATC_RAT_PIT_P", "ATC_RAT_PIT_I", "PSC_ACCZ_P", "PSC_ACCZ_I",
    "MOT_SPIN_ARM", "MOT_SPIN_MIN", "AUTOTUNE_AXES", "TUNE", "TUNE_MAX", "TUNE_MIN", "ATC_RAT_RLL_D",
    "ATC_RAT_PIT_D", "ATC_RAT_YAW_P", "ATC_RAT_YAW_I", "ATC_ANG_RLL_P", "ATC_ANG_PIT_P", "ATC_ANG_YAW_P",
]
INT_TYPES = {mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32}
#: the bytes of each integer type at the start of param_value (MAVLink's mavlink_param_union_t)
UNION = {mavlink.MAV_PARAM_TYPE_INT8: "<b", mavlink.MAV_PARAM_TYPE_INT16: "<h", mavlink.MAV_PARAM_TYPE_INT32: "<i"}
FTP_HEADER = struct.Struct("<HBBBBBBI")


@pytest.fixture(params=["px4", "ardupilot"])
def gcs(request):
    """A ground station on the server's ground-station port, the stub behind the server."""

    stub, server, gp = start_stub_and_server(autopilot=request.param)
    conn = None
    try:
        assert server.vehicle_seen.wait(10), "no heartbeat from the stub through the server"
        conn, hb = connect(gp)
        yield request.param, stub, conn, hb
    finally:
        if conn is not None:
            conn.close()
        server.stop()
        stub.stop()


def load_all(conn, timeout: float = 10.0) -> dict[str, tuple[float, int]]:
    """QGC's load: PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by index for every gap."""
    conn.mav.param_request_list_send(1, 0)  # QGC: target component MAV_COMP_ID_ALL
    seen: dict[int, object] = {}
    counts = set()
    deadline = time.monotonic() + timeout
    asked_gaps = False
    while time.monotonic() < deadline:
        pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if pv is not None and pv.get_srcSystem() == 1 and pv.get_srcComponent() == 1:
            counts.add(pv.param_count)
            seen[pv.param_index] = pv
        if counts and len(seen) == max(counts):
            break
        if pv is None and counts and not asked_gaps:  # QGC asks for each missing index
            for i in set(range(max(counts))) - set(seen):
                conn.mav.param_request_read_send(1, 1, b"", i)
            asked_gaps = True
    assert len(counts) == 1, f"param_count varies: {counts}"
    (n,) = counts
    assert sorted(seen) == list(range(n)), f"indices {len(seen)} of {n}"
    return {pv.param_id: (pv.param_value, pv.param_type) for pv in seen.values()}


def decode_value(wire: float, ptype: int, bytewise: bool) -> float:
    """The number a PARAM_VALUE carries, as a ground station decodes it (not the stub's code)."""
    if ptype not in UNION or not bytewise:
        return float(wire)
    fmt = UNION[ptype]
    return float(struct.unpack(fmt, struct.pack("<f", wire)[: struct.calcsize(fmt)])[0])


def bytewise_of(conn) -> bool:
    """Whether the vehicle encodes integers bytewise, from its AUTOPILOT_VERSION capabilities."""
    assert command(conn, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) \
        == mavlink.MAV_RESULT_ACCEPTED
    caps = wait_msg(conn, "AUTOPILOT_VERSION").capabilities
    bytewise = bool(caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    c_cast = bool(caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    assert bytewise != c_cast, "exactly one parameter encoding is announced"
    return bytewise


def test_qgc_loads_every_parameter_its_setup_pages_read_and_finds_them_set_up(gcs):
    dialect, _stub, conn, hb = gcs
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_HIL_ENABLED  # QGC hides PX4's Sensors page in HIL
    params = load_all(conn)
    bytewise = bytewise_of(conn)
    assert bytewise == (dialect == "px4")
    wanted = QGC_PX4 if dialect == "px4" else QGC_ARDUCOPTER
    missing = [name for name in wanted if name not in params]
    assert not missing, f"QGC would report missing parameters: {missing}"
    value = {name: decode_value(v, t, bytewise) for name, (v, t) in params.items()}
    types = {name: t for name, (_v, t) in params.items()}
    if dialect == "px4":
        # PX4 has INT32 and FLOAT parameters only
        assert set(types.values()) <= {mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32}
        assert types["SYS_AUTOSTART"] == types["NAV_DLL_ACT"] == mavlink.MAV_PARAM_TYPE_INT32
        assert types["COM_OF_LOSS_T"] == mavlink.MAV_PARAM_TYPE_REAL32
        # what QGC's setupComplete checks: an airframe, calibrated sensors, MAVLink manual
        # control (no RC setup needed), a battery
        assert value["SYS_AUTOSTART"] == 4001
        assert all(value[n] != 0 for n in ("CAL_GYRO0_ID", "CAL_ACC0_ID", "CAL_MAG0_ID"))
        assert value["COM_RC_IN_MODE"] == 1
        assert value["BAT1_N_CELLS"] > 0 and value["BAT1_V_CHARGED"] > value["BAT1_V_EMPTY"] > 0
        assert value["COM_FLTMODE1"] == -1 and value["CAL_MAG0_ROT"] == -1  # -1 survives bytewise
    else:
        assert types["FRAME_CLASS"] == mavlink.MAV_PARAM_TYPE_INT8
        assert types["RTL_ALT"] == types["ARMING_CHECK"] == mavlink.MAV_PARAM_TYPE_INT32
        assert types["RC1_MIN"] == mavlink.MAV_PARAM_TYPE_INT16
        assert "MNT1_TYPE" not in params  # no gimbal: QGC shows no Camera page
        assert value["FRAME_CLASS"] != 0
        for n in (value[f"RCMAP_{a}"] for a in ("ROLL", "PITCH", "YAW", "THROTTLE")):
            assert 1 <= n <= 16
            assert (value[f"RC{int(n)}_MIN"], value[f"RC{int(n)}_MAX"], value[f"RC{int(n)}_TRIM"]) \
                != (1100, 1900, 1500)  # QGC: uncalibrated
        assert any(value[f"INS_ACCOFFS_{a}"] != 0 for a in "XYZ")
        for s in ("", "2", "3"):
            if value[f"COMPASS_DEV_ID{s}"] != 0 and value[f"COMPASS_USE{s}"] != 0:
                assert all(value[f"COMPASS_OFS{s}_{a}"] != 0 for a in "XYZ")
    assert all(t in INT_TYPES or t == mavlink.MAV_PARAM_TYPE_REAL32 for t in types.values())


def test_param_set_is_echoed_in_the_autopilots_encoding_and_acted_on(gcs):
    dialect, stub, conn, _hb = gcs
    bytewise = bytewise_of(conn)
    name, kind, number = (("NAV_DLL_ACT", mavlink.MAV_PARAM_TYPE_INT32, 2) if dialect == "px4"
                          else ("FS_THR_VALUE", mavlink.MAV_PARAM_TYPE_INT16, 950))
    wire = struct.unpack("<f", struct.pack("<i", number))[0] if bytewise else float(number)
    conn.mav.param_set_send(1, 1, name.encode(), wire, kind)
    echo = wait_msg(conn, "PARAM_VALUE", 5, lambda m: m.param_id == name)
    assert echo.param_type == kind and decode_value(echo.param_value, kind, bytewise) == number
    # read back by name (QGC's refresh) and by index (QGC's gap filling): the same value
    conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    by_name = wait_msg(conn, "PARAM_VALUE", 5, lambda m: m.param_id == name)
    conn.mav.param_request_read_send(1, 1, b"", by_name.param_index)
    by_index = wait_msg(conn, "PARAM_VALUE", 5, lambda m: m.param_index == by_name.param_index)
    assert by_index.param_id == name and decode_value(by_index.param_value, kind, bytewise) == number
    # a parameter the stub acts on: the landing speed (PX4 m/s float, ArduCopter cm/s INT16)
    if dialect == "px4":
        conn.mav.param_set_send(1, 1, b"MPC_LAND_SPEED", 0.8, mavlink.MAV_PARAM_TYPE_REAL32)
    else:
        conn.mav.param_set_send(1, 1, b"LAND_SPEED", 80.0, mavlink.MAV_PARAM_TYPE_INT16)
    wait_msg(conn, "PARAM_VALUE", 5, lambda m: m.param_id in ("MPC_LAND_SPEED", "LAND_SPEED"))
    assert stub.sim.land_speed == pytest.approx(0.8)


def test_a_parameter_file_request_fails_at_once_so_qgc_falls_back_to_the_list(gcs):
    _dialect, _stub, conn, _hb = gcs
    path = b"@PARAM/param.pck"
    request = FTP_HEADER.pack(41, 0, 4, len(path), 0, 0, 0, 0) + path  # OpenFileRO
    t0 = time.monotonic()
    conn.mav.file_transfer_protocol_send(0, 1, 1, list(request.ljust(251, b"\x00")))
    msg = wait_msg(conn, "FILE_TRANSFER_PROTOCOL", 3)
    seq, _session, opcode, size, req_opcode, *_ = FTP_HEADER.unpack_from(bytes(msg.payload))
    data = bytes(msg.payload)[FTP_HEADER.size:FTP_HEADER.size + size]
    assert (seq, opcode, req_opcode, data) == (42, 129, 4, bytes([10]))  # NAK FileNotFound
    assert time.monotonic() - t0 < 3
    # a session reset (QGC's FTPManager after a failure) is acknowledged
    conn.mav.file_transfer_protocol_send(0, 1, 1, list(FTP_HEADER.pack(43, 0, 2, 0, 0, 0, 0, 0).ljust(251, b"\x00")))
    msg = wait_msg(conn, "FILE_TRANSFER_PROTOCOL", 3, lambda m: bytes(m.payload)[:2] == struct.pack("<H", 44))
    assert bytes(msg.payload)[3] == 128  # ACK
