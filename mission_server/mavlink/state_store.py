"""The server's state directory: accepted plans, the manager's progress, JSON records.

Layout (created on first use)::

    DIR/
      lock                          held (flock) by the server that uses DIR
      plans/mission.json            the accepted plan of each mission type, with its opaque_id
      plans/fence.json
      plans/rally.json
      progress.json                 the mission manager's in-flight state (resume after a crash)
      records/plan-20250101T120000.123Z-000001.json    one JSON record per plan / per cycle
      logs/20250101T120000Z.tlog    flight logs (written by mission_server.mavlink.tlog)

Durability
----------
Every file is replaced atomically: the new content goes to a temporary file in the same
directory, which is flushed and ``os.fsync``-ed, then renamed over the old file with
``os.replace`` (atomic on POSIX), and the directory itself is fsync-ed so that the rename
survives a power cut. A crash at any point leaves either the old file or the new one, never
a mix; a leftover temporary file (``.NAME.*.tmp``) is ignored, and removed by the next
server that locks the directory (:meth:`StateStore.acquire_lock`).

Plan files (version 1)::

    {"format": "mtl-mission-server/plan", "version": 1, "mission_type": 0,
     "opaque_id": 305419896, "saved_utc": "2025-01-01T12:00:00.000Z",
     "items": [{"seq": 0, "frame": 6, "command": 22, ..., "param4": null, ...}, ...]}

Item fields are those of :class:`~mission_server.missions.items.MissionItem`; a NaN parameter
("use the default", allowed by the spec for some params) is written as ``null``. A cleared
plan is written as an empty item list. Floats are written with Python's shortest exact
representation, so a plan read back has the same items and therefore the same opaque_id
(CRC32 of the items) as the one accepted.

Records and progress are plain JSON: numpy scalars and arrays, tuples, sets, enums, paths,
datetimes and dataclasses are converted; non-finite floats (NaN, +-inf) become ``null``
(strict JSON, readable by any tool); anything else is a ``TypeError`` naming the key.

Errors
------
Any failure to read or write is a :class:`StateStoreError` whose message names the file and
what failed (``cannot write .../plans/mission.json: No space left on device``); a corrupt or
invalid file is never skipped silently (``load_plans`` raises rather than start without a plan
that was accepted).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import errno
import fcntl
import json
import logging
import math
import os
import re
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from mission_server.missions.items import ItemError, MissionItem, MissionType, validate_plan

log = logging.getLogger(__name__)

__all__ = [
    "StateStoreError",
    "StateStore",
    "PlanWrite",
    "default_state_dir",
    "to_jsonable",
    "utc_stamp",
    "PLAN_FORMAT",
]

PLAN_FORMAT = "mtl-mission-server/plan"
PLAN_VERSION = 1
PROGRESS_FORMAT = "mtl-mission-server/progress"
_PLAN_FILES = {MissionType.MISSION: "mission.json", MissionType.FENCE: "fence.json",
               MissionType.RALLY: "rally.json"}
_KIND_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_RECORD_RE = re.compile(r"^(?P<kind>[a-z][a-z0-9_]*)-(?P<stamp>\d{8}T\d{6}\.\d{3}Z)-(?P<n>\d+)\.json$")
_INT_FIELDS = ("seq", "frame", "command", "current", "autocontinue", "x", "y", "mission_type")
_FLOAT_FIELDS = ("param1", "param2", "param3", "param4", "z")


class StateStoreError(RuntimeError):
    """Reading or writing the state directory failed; the message names the path and what
    failed. ``path`` is that path, ``reason`` a short text (for a 50-character STATUSTEXT)."""

    def __init__(self, path: str | Path, reason: str, detail: str = "") -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{reason}: {self.path}" + (f" ({detail})" if detail else ""))


def default_state_dir(environ: Mapping[str, str] | None = None) -> Path:
    """``$XDG_STATE_HOME/mtl-mission-server``, else ``~/.local/state/mtl-mission-server``
    (the XDG base directory spec: a relative ``XDG_STATE_HOME`` is ignored)."""
    env = os.environ if environ is None else environ
    base = env.get("XDG_STATE_HOME", "")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".local" / "state"
    return root / "mtl-mission-server"


def utc_stamp(when: _dt.datetime | None = None, *, millis: bool = True) -> str:
    """``20250101T120000.123Z`` (``millis=False``: ``20250101T120000Z``), UTC, sortable."""
    t = (when or _dt.datetime.now(_dt.timezone.utc)).astimezone(_dt.timezone.utc)
    base = t.strftime("%Y%m%dT%H%M%S")
    return f"{base}.{t.microsecond // 1000:03d}Z" if millis else f"{base}Z"


def _iso_utc() -> str:
    t = _dt.datetime.now(_dt.timezone.utc)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def to_jsonable(value: Any, where: str = "record") -> Any:
    """``value`` as plain JSON data (see the module docstring); ``where`` names the value in
    the TypeError raised for something that has no JSON form."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value, where)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise TypeError(f"{where}: cannot store a numpy array of dtype {value.dtype} as JSON")
        return to_jsonable(value.tolist(), where)
    if isinstance(value, np.generic):
        if value.dtype.kind not in "biuf":
            raise TypeError(f"{where}: cannot store a numpy {value.dtype} value as JSON")
        return to_jsonable(value.item(), where)
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for k, v in value.items():
            if isinstance(k, enum.Enum):
                k = k.value
            if isinstance(k, np.generic):
                k = k.item()
            if isinstance(k, bool) or not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} is not a string or an integer")
            out[str(k)] = to_jsonable(v, f"{where}[{k!r}]")
        return out
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, (set, frozenset)):
        items = [to_jsonable(v, f"{where}{{}}") for v in value]
        try:
            return sorted(items)
        except TypeError:
            return items
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, (_dt.datetime, _dt.date, _dt.time)):
        return value.isoformat()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable({f.name: getattr(value, f.name) for f in dataclasses.fields(value)}, where)
    raise TypeError(f"{where}: cannot store a value of type {type(value).__name__} as JSON")


def _dumps(data: Any) -> bytes:
    return (json.dumps(data, indent=1, allow_nan=False) + "\n").encode("utf-8")


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


class PlanWrite:
    """A plan file written to its temporary file and synced, not yet in place.

    :meth:`commit` renames it over the plan file (atomic) and syncs the directory;
    :meth:`abort` removes it. The server prepares the file before asking the mission manager
    (so that a full or read-only disk refuses the upload before anyone saw the new plan) and
    commits after it agreed, before the final MISSION_ACK."""

    def __init__(self, tmp: Path, target: Path) -> None:
        self.tmp = tmp
        self.target = target
        self.done = False

    def commit(self) -> None:
        if self.done:
            raise RuntimeError(f"{self.target}: this plan write is already finished")
        self.done = True
        try:
            os.replace(self.tmp, self.target)
        except OSError as exc:
            _unlink_quietly(self.tmp)
            raise StateStoreError(self.target, "cannot write", _why(exc)) from exc
        try:
            _fsync_dir(self.target.parent)
        except OSError as exc:  # the new file is in place: only its survival of a power cut is in doubt
            log.warning("%s: cannot sync the directory: %s", self.target.parent, _why(exc))

    def abort(self) -> None:
        if not self.done:
            self.done = True
            _unlink_quietly(self.tmp)


def _unlink_quietly(path: Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


class StateStore:
    """Plans, progress and records of one server in ``directory`` (see the module docstring).

    Thread-safe: the server thread saves plans while the mission manager's thread saves its
    progress and records. The directory is not locked by the constructor: a server calls
    :meth:`acquire_lock` so that a second server on the same directory is refused."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory).expanduser()
        self.plans_dir = self.directory / "plans"
        self.records_dir = self.directory / "records"
        self.logs_dir = self.directory / "logs"
        self.progress_path = self.directory / "progress.json"
        self.signing_path = self.directory / "signing-streams.json"
        for d in (self.directory, self.plans_dir, self.records_dir, self.logs_dir):
            try:
                d.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StateStoreError(d, "cannot create the state directory", _why(exc)) from exc
            if not d.is_dir():
                raise StateStoreError(d, "not a directory")
        self._lock = threading.Lock()
        self._lock_fd: int | None = None
        self._tmp_count = 0
        self._record_count = self._last_record_number()

    # ------------------------------------------------------------------ lock
    def acquire_lock(self) -> None:
        """Hold ``DIR/lock`` (flock, released by the OS when the process dies, even on
        SIGKILL). Raises StateStoreError when another process holds it."""
        if self._lock_fd is not None:
            return
        path = self.directory / "lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StateStoreError(path, "cannot open the lock file", _why(exc)) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            try:
                other = os.read(fd, 32).decode("ascii", "replace").strip()
            except OSError:
                other = ""
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                who = f"process {other}" if other else "another process"
                raise StateStoreError(self.directory, "state directory in use",
                                      f"held by {who}; give each server its own --state-dir") from exc
            raise StateStoreError(path, "cannot lock", _why(exc)) from exc
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode("ascii"))
        except OSError:
            pass  # the lock itself is what matters
        self._lock_fd = fd
        for d in (self.directory, self.plans_dir, self.records_dir):  # no one else writes here now
            self._remove_stale_tmp(d)

    def release_lock(self) -> None:
        if self._lock_fd is not None:
            try:
                os.close(self._lock_fd)  # closing the descriptor releases the flock
            finally:
                self._lock_fd = None

    def close(self) -> None:
        self.release_lock()

    # ------------------------------------------------------------------ files
    def _tmp_name(self, target: Path) -> Path:
        with self._lock:
            self._tmp_count += 1
            n = self._tmp_count
        return target.with_name(f".{target.name}.{os.getpid()}.{n}.tmp")

    def _write_tmp(self, target: Path, data: bytes) -> Path:
        tmp = self._tmp_name(target)
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except OSError as exc:
            raise StateStoreError(target, "cannot write", _why(exc)) from exc
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        except OSError as exc:
            os.close(fd)
            _unlink_quietly(tmp)
            raise StateStoreError(target, "cannot write", _why(exc)) from exc
        os.close(fd)
        return tmp

    def _atomic_write(self, target: Path, data: bytes) -> None:
        PlanWrite(self._write_tmp(target, data), target).commit()

    @staticmethod
    def _remove_stale_tmp(directory: Path) -> None:
        try:
            names = os.listdir(directory)
        except OSError:
            return
        for name in names:
            if name.startswith(".") and name.endswith(".tmp"):
                _unlink_quietly(directory / name)

    @staticmethod
    def _read_json(path: Path) -> Any:
        try:
            text = path.read_bytes()
        except OSError as exc:
            raise StateStoreError(path, "cannot read", _why(exc)) from exc
        try:
            return json.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise StateStoreError(path, "corrupt file (not valid JSON; move it away to start without it)",
                                  str(exc)) from exc

    # ------------------------------------------------------------------ plans
    def plan_path(self, mission_type: int) -> Path:
        try:
            return self.plans_dir / _PLAN_FILES[MissionType(int(mission_type))]
        except ValueError:
            raise ValueError(f"mission_type must be 0 (mission), 1 (fence) or 2 (rally), "
                             f"got {mission_type!r}") from None

    def prepare_plan(self, mission_type: int, items: Sequence[MissionItem], opaque_id: int) -> PlanWrite:
        """Write the plan file's new content to a synced temporary file (first half of
        :meth:`save_plan`); the caller commits or aborts the returned :class:`PlanWrite`."""
        target = self.plan_path(mission_type)
        t = MissionType(int(mission_type))
        if isinstance(opaque_id, bool) or not isinstance(opaque_id, (int, np.integer)) \
                or not 0 <= int(opaque_id) <= 0xFFFFFFFF:
            raise ValueError(f"opaque_id must be an integer 0..2**32-1, got {opaque_id!r}")
        rows = []
        for i, item in enumerate(items):
            if not isinstance(item, MissionItem):
                raise TypeError(f"{t.name.lower()} plan item {i}: expected a MissionItem, "
                                f"got {type(item).__name__}")
            row = item.to_dict()
            for name in _FLOAT_FIELDS:
                if math.isnan(row[name]):
                    row[name] = None
                elif math.isinf(row[name]):
                    raise ValueError(f"{t.name.lower()} plan item {i}: {name} is infinite")
            rows.append(row)
        doc = {"format": PLAN_FORMAT, "version": PLAN_VERSION, "mission_type": int(t),
               "opaque_id": int(opaque_id), "saved_utc": _iso_utc(), "items": rows}
        return PlanWrite(self._write_tmp(target, _dumps(doc)), target)

    def save_plan(self, mission_type: int, items: Sequence[MissionItem], opaque_id: int) -> None:
        """Replace the stored plan of ``mission_type`` atomically (``()`` = cleared)."""
        self.prepare_plan(mission_type, items, opaque_id).commit()

    def load_plans(self) -> dict[int, tuple[tuple[MissionItem, ...], int]]:
        """mission_type -> (items, opaque_id) of every stored non-empty plan; ``{}`` when
        none. A file that cannot be read, is not valid JSON, or holds an invalid plan raises
        StateStoreError naming it."""
        out: dict[int, tuple[tuple[MissionItem, ...], int]] = {}
        for t, name in _PLAN_FILES.items():
            path = self.plans_dir / name
            if not path.exists():
                continue
            items, opaque = self._parse_plan(path, t, self._read_json(path))
            if items:
                out[int(t)] = (items, opaque)
        return out

    @staticmethod
    def _parse_plan(path: Path, t: MissionType, doc: Any) -> tuple[tuple[MissionItem, ...], int]:
        def bad(what: str) -> StateStoreError:
            return StateStoreError(path, "invalid plan file (move it away to start without it)", what)

        if not isinstance(doc, dict) or doc.get("format") != PLAN_FORMAT:
            raise bad(f"'format' is not {PLAN_FORMAT!r}")
        if doc.get("version") != PLAN_VERSION:
            raise bad(f"unknown version {doc.get('version')!r} (this server reads {PLAN_VERSION})")
        if doc.get("mission_type") != int(t):
            raise bad(f"mission_type {doc.get('mission_type')!r} in the {t.name.lower()} file")
        opaque = doc.get("opaque_id")
        if isinstance(opaque, bool) or not isinstance(opaque, int) or not 0 <= opaque <= 0xFFFFFFFF:
            raise bad(f"opaque_id {opaque!r} is not an integer 0..2**32-1")
        rows = doc.get("items")
        if not isinstance(rows, list):
            raise bad("'items' is not a list")
        items = []
        for i, row in enumerate(rows):
            if not isinstance(row, dict):
                raise bad(f"item {i} is not a mapping")
            fields = dict(row)
            for name in _INT_FIELDS:
                v = fields.get(name)
                if isinstance(v, bool) or not isinstance(v, int):
                    raise bad(f"item {i}: {name} = {v!r} is not an integer")
            for name in _FLOAT_FIELDS:
                v = fields.get(name)
                if v is None:
                    fields[name] = math.nan
                elif isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise bad(f"item {i}: {name} = {v!r} is not a number")
                else:
                    fields[name] = float(v)
            try:
                items.append(MissionItem.from_dict(fields))
            except (TypeError, ValueError) as exc:
                raise bad(f"item {i}: {exc}") from exc
        items_t = tuple(items)
        try:
            validate_plan(items_t, t)
        except ItemError as exc:
            raise bad(f"the stored {t.name.lower()} plan is not valid: {exc}") from exc
        return items_t, opaque

    # ------------------------------------------------------------------ progress
    def save_progress(self, progress: Mapping[str, Any]) -> None:
        """Replace ``progress.json`` atomically (JSON conversion as for records)."""
        if not isinstance(progress, Mapping):
            raise TypeError(f"progress must be a mapping, got {type(progress).__name__}")
        doc = {"format": PROGRESS_FORMAT, "saved_utc": _iso_utc(),
               "progress": to_jsonable(progress, "progress")}
        self._atomic_write(self.progress_path, _dumps(doc))

    def save_signing_streams(self, streams: Mapping[str, int]) -> None:
        """Replace ``signing-streams.json``: the last accepted signing timestamp of every
        ground-station stream (``"link/system/component" -> 10 us units``), so that a frame
        recorded before a restart cannot be replayed after it. Atomic (rename), not fsynced:
        it survives a killed process (the threat), not a power cut. Holds no key material."""
        clean = {str(k): int(v) for k, v in streams.items()}
        tmp = self._tmp_name(self.signing_path)
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump({"format": 1, "streams": clean}, fh)
            os.replace(tmp, self.signing_path)
        except OSError as exc:
            _unlink_quietly(tmp)
            raise StateStoreError(self.signing_path, "cannot write", _why(exc)) from exc

    def load_signing_streams(self) -> dict[str, int]:
        """The stream timestamps last saved ({} when none); a corrupt file raises
        StateStoreError naming it."""
        if not self.signing_path.exists():
            return {}
        doc = self._read_json(self.signing_path)
        streams = doc.get("streams") if isinstance(doc, dict) else None
        if not isinstance(streams, dict) or not all(isinstance(v, int) for v in streams.values()):
            raise StateStoreError(self.signing_path, "invalid signing stream file (move it away to start "
                                  "without it)", "expected {'streams': {name: integer}}")
        return {str(k): int(v) for k, v in streams.items()}

    def load_progress(self) -> dict[str, Any] | None:
        """The progress last saved, or None when there is none (never saved or cleared)."""
        if not self.progress_path.exists():
            return None
        doc = self._read_json(self.progress_path)
        if not isinstance(doc, dict) or doc.get("format") != PROGRESS_FORMAT \
                or not isinstance(doc.get("progress"), dict):
            raise StateStoreError(self.progress_path, "invalid progress file (move it away to start "
                                  "without it)", f"'format' is not {PROGRESS_FORMAT!r}")
        return doc["progress"]

    def clear_progress(self) -> None:
        """Remove ``progress.json`` (nothing to resume); no error when there is none."""
        try:
            os.unlink(self.progress_path)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise StateStoreError(self.progress_path, "cannot remove", _why(exc)) from exc
        try:
            _fsync_dir(self.directory)
        except OSError as exc:
            raise StateStoreError(self.directory, "cannot sync the directory", _why(exc)) from exc

    # ------------------------------------------------------------------ records
    def _last_record_number(self) -> int:
        n = 0
        try:
            names = os.listdir(self.records_dir)
        except OSError:
            return 0
        for name in names:
            m = _RECORD_RE.match(name)
            if m:
                n = max(n, int(m.group("n")))
        return n

    def write_record(self, kind: str, record: Mapping[str, Any]) -> Path:
        """Write ``records/<kind>-<UTC stamp>-<n>.json`` atomically and return its path.
        ``kind`` is ``"plan"`` or ``"cycle"`` (any lower-case identifier is accepted); ``n``
        increases over the directory's whole life, so names sort in writing order."""
        if not isinstance(kind, str) or not _KIND_RE.match(kind):
            raise ValueError(f"record kind must be a lower-case identifier such as 'plan' or "
                             f"'cycle', got {kind!r}")
        if not isinstance(record, Mapping):
            raise TypeError(f"a {kind} record must be a mapping, got {type(record).__name__}")
        data = _dumps(to_jsonable(record, f"{kind} record"))
        with self._lock:
            self._record_count += 1
            n = self._record_count
        path = self.records_dir / f"{kind}-{utc_stamp()}-{n:06d}.json"
        self._atomic_write(path, data)
        return path

    def record_paths(self, kind: str | None = None) -> list[Path]:
        """Paths of the records (of ``kind``), oldest first."""
        try:
            names = os.listdir(self.records_dir)
        except OSError as exc:
            raise StateStoreError(self.records_dir, "cannot list", _why(exc)) from exc
        found = []
        for name in names:
            m = _RECORD_RE.match(name)
            if m and (kind is None or m.group("kind") == kind):
                found.append((int(m.group("n")), m.group("stamp"), name))
        return [self.records_dir / name for _, _, name in sorted(found)]

    def records(self, kind: str | None = None) -> list[dict[str, Any]]:
        """The records (of ``kind``), oldest first."""
        out = []
        for path in self.record_paths(kind):
            doc = self._read_json(path)
            if not isinstance(doc, dict):
                raise StateStoreError(path, "invalid record (not a JSON object)")
            out.append(doc)
        return out
