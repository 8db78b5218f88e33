"""The ways a flight is cut short: :class:`FlightAborted` ends it (the vehicle is told to
hold, the message goes to STATUSTEXT ``mission aborted: ...``), :class:`LinkLost` cuts a
cycle whose vehicle link was lost (the rest of the cycle is planned again once it is back),
:class:`MissionPaused` cuts a cycle a ground station paused (the vehicle holds; the rest is
planned again when it resumes)."""

from __future__ import annotations

__all__ = ["FlightAborted", "LinkLost", "MissionPaused"]


class FlightAborted(Exception):
    """Ends a flight: the message goes to STATUSTEXT."""


class LinkLost(Exception):
    """Cuts a cycle: the vehicle link was lost (or its silence made the vehicle fail safe);
    the rest of the cycle is planned again once it is back."""


class MissionPaused(Exception):
    """Cuts a cycle: a ground station paused the mission; the vehicle brakes to a hold (the
    reference is already set) and the rest of the cycle is planned again on resume."""
