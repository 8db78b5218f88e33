"""The two ways a flight is cut short: :class:`FlightAborted` ends it (the vehicle is told to
hold, the message goes to STATUSTEXT ``mission aborted: ...``), :class:`LinkLost` cuts a
cycle whose vehicle link was lost (the rest of the cycle is planned again once it is back)."""

from __future__ import annotations

__all__ = ["FlightAborted", "LinkLost"]


class FlightAborted(Exception):
    """Ends a flight: the message goes to STATUSTEXT."""


class LinkLost(Exception):
    """Cuts a cycle: the vehicle link was lost (or its silence made the vehicle fail safe);
    the rest of the cycle is planned again once it is back."""
