"""The mission server: planning, missions, MAVLink, flight, simulation and the commands.

pymavlink chooses its wire protocol once, when :mod:`pymavlink.mavutil` is first imported, from
the ``MAVLINK20`` environment variable. Every part of the server speaks MAVLink 2 (the mission
protocol's ``mission_type`` and the plan-id fields are MAVLink 2 extensions), and more than one
layer imports pymavlink (the mission files read WPL with ``mavwp``, the links open
connections), so the choice is made here, before any of them: importing any module of the
package sets it. When mavutil was imported earlier without it, its dialect is loaded again as
MAVLink 2.
"""

import os
import sys

os.environ.setdefault("MAVLINK20", "1")

_mavutil = sys.modules.get("pymavlink.mavutil")
if _mavutil is not None and _mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    os.environ["MAVLINK20"] = "1"
    _mavutil.set_dialect(_mavutil.current_dialect)
del _mavutil
