"""The server's settings: the links, the ids, the mission protocol's limits and timers, the
state directory, the telemetry log and the signing key, from a YAML file or ``serve``'s options.

:class:`ServerConfig` checks every value when it is made (:class:`ConfigError` names the key
and what it must be); :class:`~mission_server.mavlink.server.MissionServer` runs with one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "ServerConfig", "DEFAULT_VEHICLE_URL", "DEFAULT_GCS_URL"]

DEFAULT_VEHICLE_URL = "udpout:127.0.0.1:14560"
DEFAULT_GCS_URL = "udpout:127.0.0.1:14550"  # QGroundControl's default port: the server speaks first


class ConfigError(ValueError):
    """A configuration file or value the server cannot use."""


@dataclass
class ServerConfig:
    """Settings of the server. File form (YAML), either top level or under ``server:``::

        server:
          vehicle: udpout:127.0.0.1:14560    # --vehicle wins over this
          gcs: udpout:127.0.0.1:14550        # --gcs wins over this (QGroundControl here)
          vehicle_system_id: 1               # until the vehicle's heartbeat tells
          server_system_id: 1                # ids of the server towards the vehicle
          server_component_id: 191
          max_items: 1000                    # per plan
          status_rate_hz: 1.0                # MISSION_CURRENT and the server heartbeat
          mission_retries: 20                # re-requests of a missing item (PX4-like 5 s at
          mission_retry_interval_s: 0.25     # 0.25 s: uploads survive 20% loss each way)
          state_dir: ~/mission-state         # plans, records, logs (serve's default:
                                             # $XDG_STATE_HOME/mtl-mission-server); none: off
          tlog: flight.tlog                  # default DIR/logs/<UTC time>.tlog with a state
                                             # directory, else no log; none: off
          signing_key: ~/.mavlink-key        # MAVLink 2 signing on the ground-station link:
                                             # a file of 64 hex digits or a passphrase

    In the dataclass ``state_dir`` defaults to None (nothing kept: library use) and ``tlog`` to
    None (automatic, as above); ``"none"`` (or false) turns either off.
    """

    vehicle: str = DEFAULT_VEHICLE_URL
    gcs: str = DEFAULT_GCS_URL
    vehicle_system_id: int = 1
    vehicle_component_id: int = 1
    server_system_id: int = 1
    server_component_id: int = 191
    max_items: int = 1000
    status_rate_hz: float = 1.0
    mission_retries: int = 20
    mission_retry_interval_s: float = 0.25
    state_dir: str | None = None
    tlog: str | None = None
    signing_key: str | None = None

    def __post_init__(self) -> None:
        for name in ("vehicle_system_id", "server_system_id"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ConfigError(f"{name} must be an integer 1..255, got {v!r}")
        for name in ("vehicle_component_id", "server_component_id"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ConfigError(f"{name} must be an integer 1..255, got {v!r}")
        if isinstance(self.max_items, bool) or not isinstance(self.max_items, int) \
                or not 1 <= self.max_items <= 65535:
            raise ConfigError(f"max_items must be an integer 1..65535, got {self.max_items!r}")
        if isinstance(self.status_rate_hz, bool) or not isinstance(self.status_rate_hz, (int, float)) \
                or not (isinstance(self.status_rate_hz, float) or abs(self.status_rate_hz) <= 1000) \
                or not 0.1 <= float(self.status_rate_hz) <= 50:
            raise ConfigError(f"status_rate_hz must be a number in 0.1..50, got {repr(self.status_rate_hz)[:24]}")
        if isinstance(self.mission_retries, bool) or not isinstance(self.mission_retries, int) \
                or not 0 <= self.mission_retries <= 1000:
            raise ConfigError(f"mission_retries must be an integer in 0..1000, got {repr(self.mission_retries)[:24]}")
        r = self.mission_retry_interval_s
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not (isinstance(r, float) or abs(r) <= 1000) \
                or not 0.01 <= float(r) <= 10:
            raise ConfigError(f"mission_retry_interval_s must be a number of seconds in 0.01..10, got {repr(r)[:24]}")
        for name in ("vehicle", "gcs"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ConfigError(f"{name} must be a MAVLink connection string such as "
                                  f"'udpout:127.0.0.1:14550'")
        self.check_storage()
        self.check_signing()

    def check_signing(self) -> None:
        """``signing_key``: None (signing off) or the path of a key file (``~`` expanded);
        raises ConfigError otherwise. The file itself is read by :meth:`MissionServer.start`
        (and checked by ``serve`` before anything opens)."""
        v = self.signing_key
        if v is None:
            return
        if isinstance(v, (str, Path)) and str(v).strip():
            self.signing_key = str(Path(str(v).strip()).expanduser())
        else:
            raise ConfigError(f"signing_key must be the path of a key file, got {v!r}")

    def check_storage(self) -> None:
        """Normalise ``state_dir`` (None or an expanded path) and ``tlog`` (None = automatic,
        ``"none"`` = off, or an expanded path); raises ConfigError naming the key."""
        for name in ("state_dir", "tlog"):
            v = getattr(self, name)
            if v is None:
                continue
            if v is False or (isinstance(v, str) and v.strip().lower() == "none"):
                setattr(self, name, None if name == "state_dir" else "none")
            elif isinstance(v, (str, Path)) and str(v).strip():
                setattr(self, name, str(Path(str(v).strip()).expanduser()))
            else:
                raise ConfigError(f"{name} must be a path or 'none', got {v!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "config") -> ServerConfig:
        section = data.get("server", data) if isinstance(data, Mapping) else data
        if section is None:
            section = {}
        if not isinstance(section, Mapping):
            raise ConfigError(f"{source}: the server settings must be a mapping")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(section) - known)
        if unknown and "server" in data:
            raise ConfigError(f"{source}: unknown key(s) under 'server': {unknown}; "
                              f"known keys are {sorted(known)}")
        values = {k: v for k, v in section.items() if k in known}
        cfg = cls(**values)
        cfg._given = frozenset(values)  # keys the file set (serve's defaults fill the others)
        return cfg

    @classmethod
    def from_yaml(cls, path: str | Path) -> ServerConfig:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config file {p}: {exc.strerror}") from exc
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML: {exc}") from exc
        if not isinstance(data, Mapping):
            raise ConfigError(f"{p}: expected a mapping at the top level")
        return cls.from_mapping(data, str(p))
