"""STATUSTEXT messages for a text of any length (MAVLink 2 chunks when it does not fit)."""

from __future__ import annotations

from typing import Any

from mission_server.mavlink.links import mavlink

__all__ = ["statustext_messages"]


def statustext_messages(severity: int, text: str) -> list[Any]:
    """STATUSTEXT message(s) for ``text``: one when it fits 50 bytes, else MAVLink 2 chunks of
    50 bytes sharing an ``id`` (1..65535) with ``chunk_seq`` 0, 1, ... (MAVSDK and
    QGroundControl reassemble them)."""
    data = text.encode("utf-8", "replace")
    if len(data) <= 50:
        return [mavlink.MAVLink_statustext_message(int(severity), data)]
    statustext_messages.counter = statustext_messages.counter % 65535 + 1  # type: ignore[attr-defined]
    sid = statustext_messages.counter  # type: ignore[attr-defined]
    chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
    return [mavlink.MAVLink_statustext_message(int(severity), c, sid, n) for n, c in enumerate(chunks)]


statustext_messages.counter = 0  # type: ignore[attr-defined]
