"""Air traffic: ADSB_VEHICLE -> TrafficPicture (prediction, "matters", staleness, duplicates,
cap, obstacles, clearance) and the scripted sender ``python -m sitl_stubs.traffic``."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402
from pyproj import Geod  # noqa: E402
from shapely.geometry import Point  # noqa: E402

from mission_server.flight.traffic import Intruder, TrafficError, TrafficPicture, TrafficSettings  # noqa: E402
from mission_server.missions.geodesy import LocalFrame  # noqa: E402
from sitl_stubs import traffic as stub_traffic  # noqa: E402
from tests.loopback import HOME, free_udp_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FRAME = LocalFrame(*HOME)
GEOD = Geod(ellps="WGS84")
ICAO = 0xABC123
FULL = (mav.ADSB_FLAGS_VALID_COORDS | mav.ADSB_FLAGS_VALID_ALTITUDE | mav.ADSB_FLAGS_VALID_HEADING
        | mav.ADSB_FLAGS_VALID_VELOCITY | mav.ADSB_FLAGS_VALID_CALLSIGN | mav.ADSB_FLAGS_VERTICAL_VELOCITY_VALID)
GEOMETRIC = mav.ADSB_ALTITUDE_TYPE_GEOMETRIC
QNH = mav.ADSB_ALTITUDE_TYPE_PRESSURE_QNH
# GPS quantization: 1e-7 deg is 1.1 cm of latitude, 0.75 cm of longitude here
QUANT = 0.02


def report(x: float, y: float, up: float, course: float = 90.0, speed: float = 10.0, vz: float = 0.0, *,
           tslc: int = 0, flags: int = FULL, icao: int = ICAO, callsign: bytes = b"DLH4AB  ",
           altitude_type: int = GEOMETRIC, emitter: int = 1):
    """An ADSB_VEHICLE report of an aircraft at local (x, y, up) with course (deg) and speed (m/s)."""
    lat, lon, alt = FRAME.to_global(x, y, up)
    return mav.MAVLink_adsb_vehicle_message(
        icao, int(round(lat * 1e7)), int(round(lon * 1e7)), altitude_type, int(round(alt * 1000)),
        int(round(course * 100)) % 36000, int(round(speed * 100)), int(round(vz * 100)), callsign, emitter,
        tslc, flags, 1200)


def picture(**kw) -> TrafficPicture:
    return TrafficPicture(TrafficSettings(**kw), FRAME)


# ------------------------------------------------------------------------------ settings
def test_settings_defaults_and_config_section():
    s = TrafficSettings()
    assert (s.radius, s.height, s.stale_after, s.replan_shift, s.lookahead, s.max_speed) == (15, 15, 5, 1, 30, 100)
    assert TrafficSettings.from_mapping(None) == s
    t = TrafficSettings.from_mapping({"radius": 20, "sides": 8, "max_range": float("inf")})
    assert (t.radius, t.sides, t.height, t.max_range) == (20.0, 8, 15.0, math.inf)
    for data, key in [({"radus": 3}, "traffic.radus"), ({"radius": -1}, "traffic.radius"),
                      ({"height": "15"}, "traffic.height"), ({"stale_after": True}, "traffic.stale_after"),
                      ({"sides": 20}, "traffic.sides"), ({"sides": 12.5}, "traffic.sides"),
                      ({"max_aircraft": 0}, "traffic.max_aircraft"), ({"lookahead": float("nan")}, "traffic.lookahead"),
                      ({"max_speed": float("inf")}, "traffic.max_speed")]:
        with pytest.raises(TrafficError, match=key.replace(".", r"\.")):
            TrafficSettings.from_mapping(data)
    with pytest.raises(TrafficError, match="srv.traffic: expected a mapping"):
        TrafficSettings.from_mapping([1, 2], where="srv.traffic")
    with pytest.raises(TrafficError, match="radius"):
        TrafficSettings(radius=0)
    with pytest.raises(TrafficError, match=r"traffic\.ownship_icao"):
        TrafficSettings.from_mapping({"ownship_icao": "not hex"})


def test_own_transponder_is_not_traffic():
    pic = TrafficPicture(TrafficSettings.from_mapping({"ownship_icao": "abc123"}), FRAME)
    assert pic.settings.ownship_icao == ICAO
    assert pic.update(report(0, 0, 20, icao=ICAO), 0.0) is False and len(pic) == 0
    assert "ownship" in pic.last_rejection
    assert pic.update(report(0, 0, 20, icao=ICAO + 1), 0.0) is True


# ------------------------------------------------------------------------------ decoding
def test_report_becomes_a_constant_velocity_prediction_aged_by_tslc():
    pic = picture()
    assert pic.update(report(100, 50, 20, course=90, speed=10, vz=2, tslc=2), now=10.0) is True
    [it] = pic.intruders()
    assert (it.icao, it.callsign, it.name) == (ICAO, "DLH4AB", "ABC123")
    assert it.t_fix == 8.0                      # tslc ages the fix
    assert np.allclose(it.position, [100, 50, 20], atol=QUANT)
    assert np.allclose(it.velocity, [10, 0, 2], atol=0.01)
    assert np.allclose(it.predict(10.0), [120, 50, 24], atol=0.05)
    traj = it.predict(np.array([8.0, 9.0, 18.0]))
    assert traj.shape == (3, 3) and np.allclose(traj[2], [200, 50, 40], atol=0.1)
    assert np.allclose(report_course(pic, 45.0), [math.sqrt(50), math.sqrt(50)], atol=0.01)


def report_course(pic: TrafficPicture, course: float) -> np.ndarray:
    pic.update(report(0, 0, 20, course=course, speed=10, icao=0x111111), now=20.0)
    return pic.intruder(0x111111).velocity[:2]


def test_course_follows_the_geodesic_away_from_home():
    """3 km east and north of home, true north is not the frame's y axis (meridian convergence)."""
    pic = picture()
    pic.update(report(3000, 3000, 50, course=0.0, speed=50.0), now=0.0)
    it = pic.intruders()[0]
    lat, lon, _ = FRAME.to_global(*it.position[:2])
    lon2, lat2, _ = GEOD.fwd(lon, lat, 0.0, 500.0)        # 10 s along the geodesic due north
    truth = np.array(FRAME.to_local(lat2, lon2))
    assert np.linalg.norm(it.predict(10.0)[:2] - truth) < 0.02
    naive = it.position[:2] + np.array([0.0, 500.0])
    assert np.linalg.norm(naive - truth) > 0.15           # the test would notice a flat-earth course


def test_flags_use_only_valid_fields():
    pic = picture()
    assert pic.update(report(10, 10, 20, flags=FULL & ~mav.ADSB_FLAGS_VALID_COORDS), 0.0) is False
    assert len(pic) == 0 and pic.counts()["rejected:no valid coordinates"] == 1
    zero = report(0, 0, 20)
    zero.lat = zero.lon = 0
    assert pic.update(zero, 0.0) is False and "lat = lon = 0" in pic.last_rejection

    # no altitude: unknown, so the aircraft counts at every altitude
    assert pic.update(report(100, 0, 20, icao=1, flags=FULL & ~mav.ADSB_FLAGS_VALID_ALTITUDE), 0.0)
    it = pic.intruder(1)
    assert math.isnan(it.position[2]) and not it.altitude_known and it.velocity[2] == 0.0
    assert set(pic.obstacles(0.0, 5.0)) == set(pic.obstacles(0.0, 3000.0)) == {"ADSB000001"}
    assert pic.clearance(np.array([[0.0, 0.0]]), 0.0, 3000.0) == pytest.approx(85.0, abs=0.05)

    # no heading but moving: the velocity is estimated from two fixes
    no_heading = FULL & ~mav.ADSB_FLAGS_VALID_HEADING
    pic.update(report(0, 200, 30, course=0, speed=12, icao=2, flags=no_heading), 0.0)
    assert pic.intruder(2).velocity_source == "none" and not np.any(pic.intruder(2).velocity[:2])
    pic.update(report(12, 205, 30, course=0, speed=12, icao=2, flags=no_heading), 1.0)
    assert pic.intruder(2).velocity_source == "estimated"
    assert np.allclose(pic.intruder(2).velocity[:2], [12, 5], atol=0.05)

    # a valid speed of 0 needs no course (a parked aircraft)
    pic.update(report(-50, 0, 0, speed=0, icao=3, flags=no_heading), 0.0)
    assert pic.intruder(3).velocity_source == "reported" and not np.any(pic.intruder(3).velocity)

    # vertical rate: used with VERTICAL_VELOCITY_VALID or (older senders) VALID_VELOCITY, else level
    pic.update(report(0, -100, 30, vz=3, icao=4, flags=FULL & ~mav.ADSB_FLAGS_VERTICAL_VELOCITY_VALID), 0.0)
    assert pic.intruder(4).velocity[2] == pytest.approx(3.0)
    only_position = mav.ADSB_FLAGS_VALID_COORDS | mav.ADSB_FLAGS_VALID_ALTITUDE
    pic.update(report(0, -300, 30, vz=3, icao=5, flags=only_position), 0.0)
    assert pic.intruder(5).velocity[2] == 0.0 and pic.intruder(5).callsign == ""


def test_callsign_padding_and_garbage_are_cleaned():
    pic = picture()
    for i, (raw, want) in enumerate([(b"DLH4AB  ", "DLH4AB"), (b"N123\x00\x00\x00\x00", "N123"),
                                     (b" HB-ZRH\x07 ", "HB-ZRH"), (b"", "")]):
        pic.update(report(10 * i, 0, 20, icao=100 + i, callsign=raw), 0.0)
        assert pic.intruder(100 + i).callsign == want
    msg = report(0, 50, 20, icao=200, callsign=b"SHOULDNT")
    msg.flags = FULL & ~mav.ADSB_FLAGS_VALID_CALLSIGN
    pic.update(msg, 0.0)
    assert pic.intruder(200).callsign == ""


def test_implausible_speeds_are_rejected():
    pic = picture(max_speed=100.0)
    assert pic.update(report(0, 0, 20, speed=150.0), 0.0) is False
    assert len(pic) == 0 and "speed 150" in pic.last_rejection
    assert pic.update(report(0, 0, 20, vz=-120.0), 0.0) is False
    # estimated from fixes: 400 m in 1 s
    no_velocity = mav.ADSB_FLAGS_VALID_COORDS | mav.ADSB_FLAGS_VALID_ALTITUDE
    assert pic.update(report(0, 0, 20, flags=no_velocity), 0.0) is True
    assert pic.update(report(400, 0, 20, flags=no_velocity), 1.0) is False
    assert np.allclose(pic.intruders()[0].position[:2], [0, 0], atol=QUANT)
    assert "moved at 400 m/s" in pic.last_rejection


# ------------------------------------------------------------------------------ matters
def test_a_report_matters_when_the_prediction_moves_more_than_replan_shift():
    pic = picture(replan_shift=1.0, lookahead=30.0)
    assert pic.update(report(0, 0, 20, course=90, speed=10), 0.0) is True        # new aircraft
    v = pic.version()
    assert pic.update(report(10, 0, 20, course=90, speed=10), 1.0) is False      # on its prediction
    assert pic.update(report(20.5, 0, 20, course=90, speed=10), 2.0) is False    # 0.5 m off
    assert pic.version() == v
    assert pic.update(report(32.5, 0, 20, course=90, speed=10), 3.0) is True     # 2.5 m off
    assert pic.version() == v + 1
    # 0.1 m/s of speed is 3 m after 30 s: matters; 0.02 m/s (0.6 m) does not
    assert pic.update(report(42.5, 0, 20, course=90, speed=10.02), 4.0) is False
    assert pic.update(report(52.5, 0, 20, course=90, speed=10.1), 5.0) is True
    # a climb of 0.1 m/s matters in 30 s
    assert pic.update(report(63.6, 0, 20, course=90, speed=10.1, vz=0.1), 6.0) is True
    assert pic.counts()["matters"] == 4


def test_small_changes_add_up_against_what_the_planner_saw():
    pic = picture(replan_shift=1.0)
    pic.update(report(0, 0, 20, course=0, speed=10), 0.0)
    results = [pic.update(report(0.4 * k, 10.0 * k, 20, course=0, speed=10), float(k)) for k in range(1, 5)]
    assert results == [False, False, True, False]     # 0.4, 0.8, 1.2 m from the first prediction
    # the reference is now the third report: the fourth is 0.4 m from it


def test_new_aircraft_version_and_intruder_api():
    pic = picture()
    assert pic.version() == 0 and pic.intruders() == []
    pic.update(report(0, 0, 20, icao=2), 0.0)
    pic.update(report(0, 50, 20, icao=1), 0.0)
    assert [i.icao for i in pic.intruders()] == [1, 2] and pic.version() == 2
    it = Intruder(7, "X", np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, -1.0]), 5.0)
    assert np.allclose(it.predict(7.0), [3, 2, 1]) and it.speed == 1.0
    with pytest.raises(TrafficError, match="velocity"):
        Intruder(7, "X", np.zeros(3), np.array([np.nan, 0, 0]), 0.0)
    with pytest.raises(TrafficError, match="ADSB_VEHICLE"):
        pic.update(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 0.0)
    with pytest.raises(TrafficError, match="now"):
        pic.update(report(0, 0, 20), float("nan"))


# ------------------------------------------------------------------------------ staleness
def test_stale_aircraft_are_pruned_and_tslc_counts():
    pic = picture(stale_after=5.0)
    pic.update(report(0, 0, 20, icao=1), 10.0)
    pic.update(report(0, 100, 20, icao=2, tslc=4), 10.0)     # heard 4 s ago
    assert pic.update(report(0, 200, 20, icao=3, tslc=6), 10.0) is False   # already stale
    assert "stale" in pic.last_rejection
    v = pic.version()
    assert pic.prune(11.5) == [2] and pic.version() == v + 1
    assert pic.prune(15.0) == []                  # age exactly stale_after: kept
    assert pic.prune(15.01) == [1] and len(pic) == 0
    # an update drops the aircraft gone silent too, even if the caller never prunes
    pic.update(report(0, 0, 20, icao=1), 20.0)
    v = pic.version()
    pic.update(report(0, 100, 20, icao=2), 25.5)
    assert [i.icao for i in pic.intruders()] == [2] and pic.version() == v + 2   # a drop and a new one


def test_clock_going_back_clears_the_picture():
    pic = picture()
    pic.update(report(0, 0, 20), 1000.0)
    assert pic.update(report(0, 0, 20), 3.0) is True     # vehicle rebooted: a new picture
    assert len(pic) == 1 and pic.counts()["clock_reset"] == 1 and pic.intruders()[0].t_fix == 3.0


# ------------------------------------------------------------------------------ duplicates
def test_duplicates_and_out_of_order_reports_are_ignored():
    pic = picture()
    first = report(0, 0, 20, course=90, speed=10)
    assert pic.update(first, 0.0) is True
    assert pic.update(first, 0.3) is False          # the same report over the second link
    assert pic.intruders()[0].t_fix == 0.0          # keeps the first arrival
    second = report(10, 0, 20, course=90, speed=10)
    assert pic.update(second, 1.0) is False
    assert pic.update(first, 1.2) is False          # a late copy of an older report
    assert np.allclose(pic.intruders()[0].position[:2], [10, 0], atol=QUANT)
    older = report(5, 0, 20, course=90, speed=10, tslc=2)  # fix at -0.5 s: older than the last
    assert pic.update(older, 1.5) is False and "out of order" in pic.last_rejection
    assert pic.counts()["duplicate"] == 2 and pic.intruders()[0].t_fix == 1.0


def test_an_aircraft_standing_on_the_ground_stays_in_the_picture():
    pic = picture(stale_after=5.0)
    parked = report(60, 0, 0.5, speed=0, flags=FULL & ~mav.ADSB_FLAGS_VALID_HEADING, emitter=3)
    matters = [pic.update(parked, float(t)) for t in range(21)]
    assert matters[0] is True and not any(matters[1:])
    assert pic.prune(21.0) == [] and pic.intruders()[0].t_fix == 20.0
    assert "ADSBABC123" in pic.obstacles(20.0, altitude=5.0)      # a low survey must avoid it
    assert pic.obstacles(20.0, altitude=40.0) == {}               # far above it: no obstacle
    assert pic.counts()["refreshed"] == 20


# ------------------------------------------------------------------------------ many aircraft
def test_many_aircraft_keep_the_nearest():
    pic = picture(max_aircraft=3, max_range=1000.0)
    for icao, d in [(1, 500), (2, 100), (3, 300), (4, 200), (5, 400)]:
        pic.update(report(d, 0, 20, speed=0, icao=icao), 0.0)
    assert [i.icao for i in pic.intruders()] == [2, 3, 4]
    assert pic.counts()["dropped:farther"] == 1 and pic.counts()["rejected:table full of nearer aircraft"] == 1
    assert pic.update(report(2000, 0, 20, icao=6), 0.0) is False and "out of range" in pic.last_rejection
    v = pic.version()
    pic.update(report(0, 1100, 20, speed=0, icao=3), 1.0)          # 3 moved out of range: dropped
    assert [i.icao for i in pic.intruders()] == [2, 4] and pic.version() == v + 1
    pic.set_reference((2000.0, 0.0))                               # measured from the vehicle instead
    assert pic.update(report(2000, 0, 20, icao=6), 2.0) is True


# ------------------------------------------------------------------------------ obstacles
@pytest.mark.parametrize("sides", [8, 12, 16])
def test_obstacle_polygon_contains_the_protection_circle_at_the_predicted_time(sides):
    pic = picture(radius=15.0, sides=sides)
    pic.update(report(-200, 40, 20, course=120, speed=12, vz=0.5, tslc=1), now=100.0)
    it = pic.intruders()[0]
    t0 = 103.0
    obs = pic.obstacles(t0, altitude=22.0)
    region = obs["ADSBABC123"]
    assert region.is_moving and np.allclose(region.velocity, it.velocity[:2])
    ring = np.asarray(region.polygon.exterior.coords)[:-1]
    assert len(ring) == sides
    circumradius = np.linalg.norm(ring - it.predict(t0)[:2], axis=1)
    assert np.allclose(circumradius, 15.0 / math.cos(math.pi / sides), atol=1e-5)
    for tau in [0.0, 5.0, 17.5, 30.0]:
        circle = Point(*it.predict(t0 + tau)[:2]).buffer(15.0, quad_segs=64)
        assert region.polygon_at(tau).contains(circle)
        assert not region.polygon_at(tau).buffer(-0.05).contains(circle)   # tight, not oversized
    assert set(pic.obstacles(t0, 22.0, prefix="T")) == {"TABC123"}


def test_obstacles_filter_by_the_vertical_band_over_the_lookahead():
    pic = picture(height=15.0, lookahead=30.0, baro_margin=10.0)
    pic.update(report(0, 100, 50, vz=0.0, icao=1), 0.0)              # level at 50 m
    pic.update(report(0, 200, 80, vz=2.0, icao=2), 0.0)              # climbing away from 80 m
    pic.update(report(0, 300, 80, vz=-2.0, icao=3), 0.0)             # descending to 20 m in 30 s
    pic.update(report(0, 400, 50, icao=4, altitude_type=QNH), 0.0)   # pressure altitude: +- 25 m
    names = lambda alt: sorted(pic.obstacles(0.0, alt))  # noqa: E731
    assert names(40.0) == ["ADSB000001", "ADSB000003", "ADSB000004"]
    assert names(30.0) == ["ADSB000003", "ADSB000004"]
    assert names(24.0) == ["ADSB000003"]
    assert names(90.0) == ["ADSB000002", "ADSB000003"]
    assert names(100.0) == ["ADSB000002"]
    assert names(160.0) == []
    assert names(20.0) == ["ADSB000003"]
    assert names(4.0) == []


def test_obstacles_only_for_aircraft_that_can_reach_the_area():
    pic = picture(radius=15.0)
    pic.update(report(-400, 50, 20, course=90, speed=20, icao=1), 0.0)      # reaches x = 0 after 20 s
    pic.update(report(0, 3000, 20, course=90, speed=20, icao=2), 0.0)       # passes far north
    pic.update(report(130, 0, 20, speed=0, icao=3), 0.0)                    # parked 30 m off the area
    workspace = (-100.0, -100.0, 100.0, 100.0)
    assert sorted(pic.obstacles(0.0, 20.0, area=workspace)) == ["ADSB000001"]
    assert pic.obstacles(0.0, 20.0, area=workspace, horizon=10.0) == {}    # not there within 10 s
    big = Point(0.0, 0.0).buffer(200.0)
    assert sorted(pic.obstacles(0.0, 20.0, area=big, horizon=10.0)) == ["ADSB000001", "ADSB000003"]
    assert len(pic.obstacles(0.0, 20.0)) == 3
    with pytest.raises(TrafficError, match="area"):
        pic.obstacles(0.0, 20.0, area="the field")


def test_clearance_is_the_horizontal_distance_to_the_predicted_centres_minus_radius():
    pic = picture(radius=15.0, height=15.0)
    assert pic.clearance(np.zeros((3, 2)), np.zeros(3), 20.0) == math.inf
    pic.update(report(100, 0, 20, course=270, speed=10), 0.0)        # flying west towards home
    pos = np.array([[0.0, 0.0], [0.0, 0.0], [40.0, 30.0]])
    assert pic.clearance(pos, np.array([0.0, 5.0, 10.0]), 20.0) == pytest.approx(35.0, abs=0.05)
    assert pic.clearance(pos, np.array([0.0, 5.0, 10.0]), np.array([20.0, 50.0, 20.0])) == pytest.approx(
        50.0 - 15.0, abs=0.05)   # the 5 s sample is above the band: the 10 s one counts (50 m)
    assert pic.clearance(pos, 0.0, 60.0) == math.inf                  # above the band everywhere
    assert pic.clearance(np.array([0.0, 0.0]), 10.0, 20.0) == pytest.approx(-15.0, abs=0.05)
    with pytest.raises(TrafficError, match="positions"):
        pic.clearance(np.zeros((3, 3)), np.zeros(3), 20.0)
    with pytest.raises(TrafficError, match="times and altitude"):
        pic.clearance(np.zeros((3, 2)), np.zeros(2), 20.0)


def test_picture_is_thread_safe():
    pic = picture(max_aircraft=10)
    errors: list[BaseException] = []

    def feed(icao: int) -> None:
        try:
            for k in range(150):
                pic.update(report(10.0 * k, 100.0 * icao, 20, course=90, speed=10, icao=icao), time.monotonic())
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=feed, args=(i,)) for i in (1, 2)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        pic.obstacles(0.0, 20.0)
        pic.clearance(np.zeros((5, 2)), np.arange(5.0), 20.0)
        pic.prune(time.monotonic())
    for t in threads:
        t.join(30)
    assert not errors and len(pic) == 2 and pic.counts()["accepted"] == 300


# ------------------------------------------------------------------------------ the sender
def test_sender_reports_decode_to_the_scripted_state():
    """No sockets: the sender's encoding against TrafficPicture's decoding, far from home too."""
    sframe = stub_traffic.LocalFrame(*HOME)
    pic = picture(max_range=10000.0)
    for k, (pos, vel) in enumerate([((0.0, 0.0, 10.0), (0.0, 0.0, 0.0)), ((-150.0, 80.0, 25.0), (7.0, -3.0, 0.5)),
                                    ((4000.0, -3000.0, 200.0), (-60.0, 45.0, -4.0))]):
        intr = stub_traffic.ScriptedIntruder(pos, vel, start=2.0, icao=0x100 + k, callsign=f"T{k}")
        msg = stub_traffic.adsb_message(sframe, intr, 5.0)
        assert msg.get_type() == "ADSB_VEHICLE" and msg.callsign == f"T{k}".ljust(8)
        assert bool(msg.flags & mav.ADSB_FLAGS_VALID_HEADING) == (np.hypot(*vel[:2]) > 0)
        assert pic.update(msg, 5.0)
        it = pic.intruder(0x100 + k)
        want, _ = intr.state(5.0)
        assert np.allclose(it.position, want, atol=QUANT), (it.position, want)
        assert np.allclose(it.velocity, vel, atol=0.01), (it.velocity, vel)
        assert it.callsign == f"T{k}" and it.simulated


def test_intruder_text_and_yaml_errors_name_what_is_wrong(tmp_path):
    it = stub_traffic.parse_intruder("-100, 50, 20, 10, 0, -1, 3", index=2)
    assert it.position == (-100, 50, 20) and it.velocity == (10, 0, -1) and it.start == 3
    assert (it.icao, it.callsign) == (0xAA0003, "TRF003")
    for bad in ["1,2,3", "1,2,3,4,x", "1,2,3,4,5,6,7,8", "1,2,3,4,5,0,-1", "1,2,nan,4,5"]:
        with pytest.raises(ValueError):
            stub_traffic.parse_intruder(bad)
    good = tmp_path / "good.yaml"
    good.write_text("intruders:\n  - {position: [1, 2, 3], velocity: [4, 5], icao: 'ABC123', callsign: dlh1,"
                    " altitude_type: pressure, end: 9}\n")
    [g] = stub_traffic.load_intruders(good)
    assert (g.icao, g.callsign, g.velocity, g.end, g.altitude_type) == (0xABC123, "DLH1", (4, 5, 0), 9.0, QNH)
    for text, where in [("intruders:\n  - {position: [1, 2, 3], velcity: [4, 5]}\n", "intruders[0].velcity"),
                        ("intruders:\n  - {position: [1, 2, 3], velocity: [4, 5]}\n"
                         "  - {position: [1, 2], velocity: [4, 5]}\n",
                         "intruders[1].position"),
                        ("intruders:\n  - {position: [1, 2, 3], velocity: [4, 5], icao: 0x1000000}\n",
                         "intruders[0].icao"),
                        ("intruders:\n  - {position: [1, 2, 3], velocity: [4, 5], callsign: 'TOO LONG 1'}\n",
                         "intruders[0].callsign"),
                        ("planes: []\n", "planes"), ("intruders: []\n", "intruders")]:
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(ValueError, match=where.replace("[", r"\[").replace("]", r"\]")):
            stub_traffic.load_intruders(bad)


def test_in_process_sender_keeps_start_and_end():
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    late = stub_traffic.ScriptedIntruder((0.0, 0.0, 30.0), (10.0, 0.0, 0.0), start=2.0, end=4.0, icao=0x42)
    sender = stub_traffic.TrafficSender(f"udpout:127.0.0.1:{port}", HOME, [late, "0,100,30,0,-5"],
                                        rate=4.0, speedup=4.0, duration=8.0)
    got = []
    try:
        sender.start()
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not sender.done.is_set():
            m = listener.recv_match(type="ADSB_VEHICLE", blocking=True, timeout=0.1)
            if m is not None:
                got.append(m)
        while (m := listener.recv_match(type="ADSB_VEHICLE", blocking=False)) is not None:
            got.append(m)
        assert sender.done.is_set() and sender.error is None
    finally:
        sender.stop()
        listener.close()
    assert not sender.running
    # script time of each fix of the late intruder, from its east position (10 m/s from 0 at s = 2)
    along = [FRAME.to_local(m.lat * 1e-7, m.lon * 1e-7)[0] / 10.0 + 2.0 for m in got if m.ICAO_address == 0x42]
    assert along, "no report of the late intruder"
    assert min(along) >= 2.0 - 1e-3 and max(along) <= 4.0 + 1e-3       # silent outside [start, end]
    assert sender.sent[0x42] == len(along) >= 3
    assert sender.sent[0xAA0002] >= 10


def _run_cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl_stubs.traffic", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_cli_rejects_a_malformed_intruder_with_exit_2():
    r = _run_cli("--intruder", "10,20,x,1,2")
    assert r.returncode == 2 and "--intruder" in r.stderr and "10,20,x,1,2" in r.stderr


def test_cli_other_bad_input_names_the_flag(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("intruders:\n  - {position: [1, 2, 3], velocity: [4, 5], strat: 2}\n")
    cases = [(["--config", str(bad)], "intruders[0].strat"), ([], "no intruders"),
             (["--intruder", "1,2,3,4,5", "--rate", "0"], "--rate"),
             (["--intruder", "1,2,3,4,5", "--home", "95,8,400"], "--home"),
             (["--intruder", "1,2,3,4,5", "--duration", "-3"], "--duration")]
    for argv, needle in cases:
        with pytest.raises(SystemExit) as exc:
            stub_traffic.main(argv)
        assert exc.value.code == 2
        assert needle in capsys.readouterr().err


def test_sender_process_reports_decode_to_the_scripted_track_with_speedup():
    """``python -m sitl_stubs.traffic`` to a pymavlink listener on 127.0.0.1, through TrafficPicture."""
    speedup, rate, duration = 3.0, 2.0, 9.0
    script = {0xAA0001: ((-100.0, 50.0, 20.0), (10.0, 0.0, 0.0), 0.0),
              0xAA0002: ((0.0, -200.0, 30.0), (0.0, 12.0, -1.0), 3.0)}
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    proc = subprocess.Popen([sys.executable, "-m", "sitl_stubs.traffic", "--mavlink", f"udpout:127.0.0.1:{port}",
                             "--home", ",".join(map(repr, HOME)), "--intruder", "-100,50,20,10,0",
                             "--intruder", "0,-200,30,0,12,-1,3", "--rate", str(rate), "--speedup", str(speedup),
                             "--duration", str(duration)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    received = []
    try:
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and proc.poll() is None:
            m = listener.recv_match(blocking=True, timeout=0.1)
            if m is not None and m.get_type() in ("ADSB_VEHICLE", "HEARTBEAT"):
                received.append((time.monotonic(), m))
        while (m := listener.recv_match(blocking=False)) is not None:
            received.append((time.monotonic(), m))
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        listener.close()
    assert proc.returncode == 0, err
    assert "traffic sender ready" in out
    beats = [m for _, m in received if m.get_type() == "HEARTBEAT"]
    assert beats and beats[0].type == mav.MAV_TYPE_ADSB and beats[0].get_srcComponent() == mav.MAV_COMP_ID_ADSB
    reports = [(w, m) for w, m in received if m.get_type() == "ADSB_VEHICLE"]
    assert all(m.get_srcComponent() == 156 for _, m in reports)

    pic = picture()
    wall0 = reports[0][0]
    fixes: dict[int, list[tuple[float, float]]] = {k: [] for k in script}   # (wall, script time of the fix)
    worst_track = worst_velocity = 0.0
    matters = 0
    for w, m in reports:
        matters += pic.update(m, now=(w - wall0) * speedup)
        icao = m.ICAO_address
        p0, v, start = (np.asarray(a, dtype=float) if i < 2 else a for i, a in enumerate(script[icao]))
        it = pic.intruder(icao)
        s = start + float(np.dot(it.position - p0, v) / np.dot(v, v))     # where on the track it is
        worst_track = max(worst_track, float(np.linalg.norm(it.position - (p0 + v * (s - start)))))
        worst_velocity = max(worst_velocity, float(np.linalg.norm(it.velocity - v)))
        fixes[icao].append((w, s))
    print(f"\ntraffic loopback: {len(reports)} reports, off-track {worst_track * 100:.2f} cm, velocity error "
          f"{worst_velocity * 100:.2f} cm/s, reports that mattered {matters}")
    assert worst_track < QUANT * 1.5
    assert worst_velocity < 0.01                     # scripted velocities, not speedup-scaled ones
    assert {it.callsign for it in pic.intruders()} == {"TRF001", "TRF002"}
    for icao, rows in fixes.items():
        walls, ss = np.array(rows).T
        assert ss.min() >= script[icao][2] - 0.01, "heard before its start time"
        assert np.all(np.diff(ss) > 0), "fixes go back along the track"
        slope = np.polyfit(walls, ss, 1)[0]
        assert 0.75 * speedup < slope < 1.25 * speedup, slope          # script seconds per wall second
        # reports per script second
        n_expected = rate * (duration - script[icao][2])
        assert 0.5 * n_expected <= len(rows) <= n_expected + 2, (len(rows), n_expected)
    assert sorted(pic.prune((reports[-1][0] - wall0) * speedup + 5.5)) == sorted(script)


def test_sender_process_without_duration_stops_on_sigterm():
    port = free_udp_port()
    proc = subprocess.Popen([sys.executable, "-m", "sitl_stubs.traffic", "--mavlink", f"udpout:127.0.0.1:{port}",
                             "--intruder", "0,0,10,1,1", "--speedup", "2"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = proc.stdout.readline()          # printed once sending; bounded by the kill below
        assert "traffic sender ready" in ready, proc.stderr.read() if proc.poll() is not None else ready
        assert proc.poll() is None               # keeps running without --duration
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


def test_a_task_under_a_parked_aircraft_is_named_as_why_no_plan_exists():
    """The rest plan around traffic has no solution while a task lies under an aircraft that
    does not move: that is said at once (the hold's reason), not found by a search that times
    out; a moving one, or one beside the task, is left to the planner."""
    from pathlib import Path

    from encoders.mtl import parse
    from encoders.regions import Region
    from mission_server.flight.traffic_response import tasks_under_traffic
    from mission_server.missions.files import load_mission_file
    from mission_server.missions.translation import mission_to_scenario

    mf = load_mission_file(Path(__file__).resolve().parents[1] / "mission_server" / "missions" / "ws1.plan")
    sc = mission_to_scenario(mf.mission, mf.fence, mf.rally, mf.home)
    b = sc.regions["T2"].polygon.centroid
    disc = Region("ADSBABC123", b.buffer(1.5, 12))
    spec = parse("F G[0,2] T1 & F G[0,2] T2 & G !ADSBABC123")
    why = tasks_under_traffic(sc, spec, {"ADSBABC123": disc}, 0.2)
    assert why == "task T2 lies inside the protection volume of ADSBABC123", why
    assert tasks_under_traffic(sc, parse("F G[0,2] T1 & G !ADSBABC123"), {"ADSBABC123": disc}, 0.2) is None
    moving = Region("ADSBABC123", b.buffer(1.5, 12), velocity=(0.0, 1.0))
    assert tasks_under_traffic(sc, spec, {"ADSBABC123": moving}, 0.2) is None
    beside = Region("ADSBABC123", Point(b.x + 2.5, b.y).buffer(1.5, 12))
    assert tasks_under_traffic(sc, spec, {"ADSBABC123": beside}, 0.2) is None


def test_the_allowance_of_a_plan_round_traffic_follows_how_long_the_last_one_took():
    from types import SimpleNamespace

    from mission_server.flight.settings import ManagerSettings
    from mission_server.flight.traffic_response import TrafficResponse

    tr = TrafficResponse(ManagerSettings(), SimpleNamespace(speedup=1.0), lambda *a: None, lambda *a: None)
    assert tr.allowance == 1.0 and tr.m_need(0.5) == 3
    tr.note_plan_time(1.5)  # a loaded machine: the next one gets 1.95 s
    assert tr.allowance == pytest.approx(1.95) and tr.m_need(0.5) == 5
    tr.note_plan_time(30.0)  # at most 4 times the setting
    assert tr.allowance == 4.0
    tr.note_plan_time(0.3)  # never below the setting
    assert tr.allowance == 1.0
