"""Checking a ``--config`` file before a command starts (:func:`check_config_file`).

The file is read with the limits of :func:`mission_server.planning.scenario.read_yaml` (size,
UTF-8, YAML syntax, nesting, aliases, duplicate keys), then the sections the command reads go
through the validators of the modules that use them: for ``serve`` the ``server`` keys
(:class:`~mission_server.mavlink.server.ServerConfig`), ``mission_manager`` and ``traffic``
(:class:`~mission_server.flight.settings.ManagerSettings`) and ``mission_spec``
(:func:`~mission_server.missions.spec_settings.parse_mission_config`); for ``plan-mission`` the
``mission_spec`` section, and the manager's sections too unless it plans ``--bare``. A bad
setting is reported as ``FILE: KEY: what is wrong (line N)`` before any link opens or any
solver runs. Top-level keys that no section of ``serve`` uses are warned about (not refused:
other sections may be added).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from collections.abc import Iterator, Sequence
from typing import Any

from mission_server.commands.common import InputError, eprint

__all__ = ["CONFIG_SECTIONS", "check_config_file"]

#: Sections of a ``serve`` configuration file besides the server's own keys (which may also
#: stand at the top level, see :class:`mission_server.mavlink.server.ServerConfig`).
CONFIG_SECTIONS = ("server", "mission_manager", "mission_spec", "traffic")


def _line_of(key: str, lines: dict[str, int]) -> int | None:
    """The line of ``key`` or of its nearest parent (``a.b[2].c`` -> ``a.b[2]`` -> ``a.b`` -> ``a``)."""
    while key:
        if key in lines:
            return lines[key]
        key = re.sub(r"(\[\d+\]|\.[^.\[]*|^[^.\[]*)$", "", key)
    return None


def _located(path: str, section: str, fields: Sequence[str], message: str, lines: dict[str, int]) -> str:
    """``path: key: message (line N)`` from a validator's message, which may or may not start
    with the path and the section (``mission_manager: ...``, ``mission_spec.moving_obstacles[0]:
    ...``), and may start with the field name (``gap must be ...``, ``setting dt must ...``)."""
    text = message[len(path) + 2:] if message.startswith(f"{path}: ") else message
    key = section
    if section and text.startswith(f"{section}: "):
        text = text[len(section) + 2:]
    elif section and text.startswith(f"{section}.") and ": " in text:
        key, text = text.split(": ", 1)
    m = re.match(r"(?:setting )?([A-Za-z_][A-Za-z0-9_]*)\b", text)
    if key == section and m and m.group(1) in fields:
        key = f"{section}.{m.group(1)}" if section else m.group(1)
    line = _line_of(key, lines)
    return f"{path}: {key or '<document>'}: {text}{f' (line {line})' if line else ''}"


def check_config_file(command: str | None, path: str, args: argparse.Namespace | None = None) -> None:
    """Check a ``--config`` file before ``command`` runs; raises InputError or ScenarioError
    (exit 2) naming the file, the key and the line. Prints a warning for unused top-level keys
    of a ``serve`` configuration. ``args``: the command's options that override settings of the
    file (``serve --ordered / --time-limit / --resurvey``, ``--no-manager``; ``plan-mission
    --bare`` and the manager settings it overrides)."""
    from mission_server.planning.scenario import read_yaml

    data, lines = read_yaml(path, "configuration")
    if data is None:
        return
    if not isinstance(data, dict):
        raise InputError(f"{path}: <document>: a configuration must be a mapping of sections "
                         f"({', '.join(CONFIG_SECTIONS)}), got {type(data).__name__}")
    bad = [k for k in data if not isinstance(k, str)]
    if bad:
        raise InputError(f"{path}: {bad[0]!r}: keys must be names (YAML reads unquoted yes/no/null/numbers as "
                         "values; quote the key)")
    for key, value in _walk(data):
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 2 ** 63:
            line = _line_of(key, lines)
            raise InputError(f"{path}: {key}: an integer of {value.bit_length()} bits is too large (no setting "
                             f"needs more than 64){f' (line {line})' if line else ''}")
    for name in ("mission_spec", "mission_manager", "server"):
        if name in data and data[name] is not None and not isinstance(data[name], dict):
            line = lines.get(name)
            raise InputError(f"{path}: {name}: must be a mapping of settings, got {type(data[name]).__name__}"
                             f"{f' (line {line})' if line else ''}")
    if command == "plan-mission":
        _check_mission_spec_section(path, data, lines)
        if not getattr(args, "bare", True):
            overrides = {k: getattr(args, k) for k in ("time_limit", "backend", "gap", "threads")
                         if getattr(args, k, None) is not None}
            _check_manager_sections(path, data, lines, args, overrides)
    elif command == "serve":
        _check_serve_sections(path, data, lines, args)


def _walk(data: object, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every value of a parsed YAML document (iterative)."""
    stack = [(prefix, data)]
    while stack:
        key, value = stack.pop()
        yield key, value
        if isinstance(value, dict):
            stack.extend((f"{key}.{k}" if key else str(k), v) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((f"{key}[{i}]", v) for i, v in enumerate(value))


def _check_mission_spec_section(path: str, data: dict, lines: dict[str, int]) -> None:
    from mission_server.missions.spec_settings import MissionSpecError, MissionSpecSettings, parse_mission_config

    fields = [f.name for f in dataclasses.fields(MissionSpecSettings)] + ["moving_obstacles"]
    try:
        parse_mission_config(data, path)
    except MissionSpecError as e:
        raise InputError(_located(path, "mission_spec", fields, str(e), lines)) from None


def _check_serve_sections(path: str, data: dict, lines: dict[str, int], args: argparse.Namespace | None) -> None:
    from mission_server.mavlink.server_config import ConfigError, ServerConfig

    server_fields = [f.name for f in dataclasses.fields(ServerConfig)]
    unused = [k for k in data if k not in CONFIG_SECTIONS and k not in server_fields]
    if unused:
        eprint(f"warning: {path}: top-level key(s) {', '.join(map(str, unused))} not used by serve "
               f"(sections: {', '.join(CONFIG_SECTIONS)}; server keys may also stand at the top level)")
    section = "server" if "server" in data else ""
    try:
        ServerConfig.from_mapping(data, path)
    except ConfigError as e:
        raise InputError(_located(path, section, server_fields, str(e), lines)) from None
    if getattr(args, "no_manager", False):  # relay and protocol only: the other sections are not read
        return
    _check_mission_spec_section(path, data, lines)
    overrides = {k: getattr(args, k) for k in ("time_limit", "resurvey") if getattr(args, k, None) is not None}
    _check_manager_sections(path, data, lines, args, overrides)


def _check_manager_sections(path: str, data: dict, lines: dict[str, int], args: argparse.Namespace | None,
                            overrides: dict[str, Any]) -> None:
    """The ``mission_manager`` and ``traffic`` sections, with the command line's ``overrides``
    (and ``--ordered``) applied as the command will apply them."""
    from mission_server.flight.settings import ManagerSettings, ManagerSettingsError
    from mission_server.flight.traffic import TrafficSettings

    manager_fields = [f.name for f in dataclasses.fields(ManagerSettings) if f.name != "traffic"]
    overrides = dict(overrides)
    if getattr(args, "ordered", False):
        overrides["ordered"] = True
    try:
        ManagerSettings.from_config(data, path, **overrides)
    except ManagerSettingsError as e:
        if str(e).startswith(f"{path}: traffic"):
            raise InputError(_located(path, "traffic", [f.name for f in dataclasses.fields(TrafficSettings)],
                                      str(e), lines)) from None
        raise InputError(_located(path, "mission_manager", manager_fields, str(e), lines)) from None
