"""MAVLink: the links (links), signing (signing), the mission protocol as a pure state machine
(protocol), the relay server that answers it (server), the state directory (state_store),
telemetry logs (tlog), long status texts (statustext), and PX4's custom mode numbers
(autopilot_modes)."""
