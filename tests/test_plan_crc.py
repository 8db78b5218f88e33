"""The plan's opaque id (mission_server/missions/items.py ``plan_crc32``) against a computation
written here from the definitions, not from the project's code.

The id is the CRC-32 of the IEEE 802.3 / zlib kind (reflected polynomial 0xEDB88320, register
started at all ones, result inverted; check value 0xCBF43926 for b"123456789"), run item after
item over the fields PX4 packs for its mission checksum: frame (uint8), command (uint16),
autocontinue (uint8), param1..param4 (float32), x and y (int32 in MISSION_ITEM_INT), z (float32),
little-endian and without padding (32 bytes an item); 0 means "no plan", so a non-empty plan
whose CRC is 0 gets 1. The bytes are laid out field by field below and the CRC is computed bit
by bit, so neither zlib nor the project's struct format is used for the expected value.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission_server.missions.items import MissionItem, plan_crc32

NAN = math.nan
LAT, LON = 473977420, 85455940


def crc32_bitwise(data: bytes, crc: int = 0) -> int:
    """CRC-32 (zlib's), one bit at a time; ``crc`` continues a previous result."""
    reg = crc ^ 0xFFFFFFFF
    for byte in data:
        reg ^= byte
        for _ in range(8):
            reg = (reg >> 1) ^ (0xEDB88320 if reg & 1 else 0)
    return reg ^ 0xFFFFFFFF


def item_bytes(it: MissionItem) -> bytes:
    """frame, command, autocontinue, param1..4, x, y, z as PX4 packs them (little-endian)."""
    def f32(v: float) -> bytes:
        return np.asarray(v, dtype="<f4").tobytes()

    def i32(v: int) -> bytes:
        return int(v).to_bytes(4, "little", signed=True)

    out = (bytes([it.frame & 0xFF]) + (it.command & 0xFFFF).to_bytes(2, "little") + bytes([it.autocontinue & 0xFF])
           + f32(it.param1) + f32(it.param2) + f32(it.param3) + f32(it.param4) + i32(it.x) + i32(it.y) + f32(it.z))
    assert len(out) == 32
    return out


def reference_id(items: list[MissionItem]) -> int:
    crc = 0
    for it in items:
        crc = crc32_bitwise(item_bytes(it), crc)
    return 1 if items and crc == 0 else crc


MISSION = [
    MissionItem(0, 6, 22, 1, 1, 0.0, 0.0, 0.0, NAN, LAT, LON, 10.0, 0),               # take-off, NaN yaw
    MissionItem(1, 6, 16, 0, 1, 0.5, 2.0, 0.0, 90.0, LAT + 3000, LON - 2000, 10.0, 0),
    MissionItem(2, 2, 178, 0, 1, 1.0, 4.5, -1.0, 0.0, 0, 0, 0.0, 0),                   # change speed
    MissionItem(3, 6, 19, 0, 0, 3.0, 0.0, 2.5, NAN, -LAT, -LON, 12.5, 0),              # negative x, y
    MissionItem(4, 2, 20, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, 0),                     # return to launch
]
FENCE = [MissionItem(i, 5, 5001, int(i == 0), 0, 4.0, 0.0, 0.0, 0.0, LAT + dx, LON + dy, 0.0, 1)
         for i, (dx, dy) in enumerate([(-5000, -5000), (5000, -5000), (5000, 5000), (-5000, 5000)])]
RALLY = [MissionItem(0, 6, 5100, 0, 0, 0.0, 0.0, 0.0, 0.0, LAT + 300, LON + 300, 20.0, 2)]


def test_the_reference_crc_is_the_standard_crc32():
    assert crc32_bitwise(b"123456789") == 0xCBF43926  # the published check value
    assert crc32_bitwise(b"") == 0
    assert crc32_bitwise(b"56789", crc32_bitwise(b"1234")) == 0xCBF43926  # continued part by part


@pytest.mark.parametrize("items", [MISSION, MISSION[:1], FENCE, RALLY], ids=["mission", "one item", "fence", "rally"])
def test_plan_id_is_the_crc32_of_the_packed_items(items):
    assert plan_crc32(items) == reference_id(items) != 0


def test_plan_id_covers_every_packed_field_and_nothing_else():
    base = plan_crc32(MISSION)
    changed = {"frame": 3, "command": 17, "autocontinue": 0, "param1": 0.75, "param2": 2.5, "param3": 1.0,
               "param4": 45.0, "x": LAT + 3001, "y": LON - 2001, "z": 10.5}
    for name, value in changed.items():
        items = list(MISSION)
        items[1] = MissionItem(**{**items[1].to_dict(), name: value})
        assert plan_crc32(items) == reference_id(items) != base, name
    # seq, current and mission_type are not in the id
    items = list(MISSION)
    items[1] = MissionItem(**{**items[1].to_dict(), "seq": 7, "current": 1, "mission_type": 2})
    assert plan_crc32(items) == base
    assert plan_crc32([]) == 0 == reference_id([])
