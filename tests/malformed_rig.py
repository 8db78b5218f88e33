"""Hostile input files for tests/test_malformed_inputs.py: hypothesis strategies that mutate
the project's real files (the shared scenarios, the sample .plan / WPL missions, a serve
configuration), the properties every refusal must have, and a bounded CLI runner.

A mutant is a ``Mutant(kind, data, what)``: the bytes of the file and a one-line description
of the mutation (shown by hypothesis when a property fails).

The properties (``check_*``) are those the input contract promises: a refused file raises the
documented error type whose first line names the file, then the key path (or line / column),
then what is wrong; one line (a spec syntax error adds the formula and a caret under the
column: two more lines); never another exception type.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from hypothesis import strategies as st

from tests.conftest import shared_dir

ROOT = Path(__file__).resolve().parents[1]
SCENARIO_DIR = shared_dir("scenarios")
SCENARIO_FILES = sorted(SCENARIO_DIR.glob("*.yaml"))
MISSIONS = ROOT / "mission_server" / "missions"
PLAN_FILE = MISSIONS / "ws1.plan"
WPL_FILE = MISSIONS / "ws1.waypoints"
FENCE_FILE = MISSIONS / "ws1.fence.waypoints"

#: A serve configuration that uses every section (valid: the tests check that first).
GOOD_CONFIG: dict[str, Any] = {
    "server": {"max_items": 500, "status_rate_hz": 2.0, "vehicle_system_id": 1, "server_component_id": 191},
    "mission_manager": {"backend": "highs", "time_limit": 20.0, "gap": 0.05, "window": 10, "margin": 0.2,
                        "derate": 0.75, "replan": True, "end_action": "land"},
    "mission_spec": {"default_radius": 1.0, "ordered": False, "vehicle": "double_integrator", "dt": 0.5,
                     "moving_obstacles": [{"name": "M1", "velocity": [-0.5, 0.0],
                                           "polygon": [[47.39775, 8.54572], [47.39775, 8.54574],
                                                       [47.39776, 8.54574], [47.39776, 8.54572]]}]},
}

#: Keys whose values are paths the server would create or read: never given fuzzed strings.
PATH_KEYS = frozenset({"state_dir", "tlog", "signing_key", "vehicle", "gcs"})


@dataclass(frozen=True)
class Mutant:
    kind: str  # scenario | plan | wpl | config
    data: bytes
    what: str

    def write(self, path: Path) -> Path:
        path.write_bytes(self.data)
        return path


# ----------------------------------------------------------------------------- values

NASTY_NUMBERS = [0, -1, -0.0, 1e-320, 1e-300, 1e308, -1e308, 1e30, 10 ** 30, 10 ** 400, math.nan, math.inf,
                 -math.inf, 0.3333333333333333, 2 ** 63, -(2 ** 63)]

hostile_scalars = st.one_of(
    st.sampled_from(NASTY_NUMBERS),
    st.sampled_from([None, True, False, "", " ", "abc", "1e-1", "0x10", "yes", "~", "\u00e9t\u00e9", "NaN",
                     "x" * 5000, "A" * 300]),
    st.integers(min_value=-10 ** 6, max_value=10 ** 6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
)

hostile_values = st.one_of(
    hostile_scalars,
    st.lists(hostile_scalars, max_size=4),
    st.dictionaries(st.sampled_from(["a", "x", "polygon", "model", "1"]), hostile_scalars, max_size=3),
    st.just([[0, 0], [1, 1]]),
    st.just([[[[[1]]]]]),
)


def _fresh(value: Any) -> Any:
    """A deep copy of a drawn value: sampled / just values are shared between examples, and the
    mutations edit trees in place (hypothesis needs the strategies to stay the same)."""
    return copy.deepcopy(value)


# ----------------------------------------------------------------------------- tree paths


def paths(tree: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (tuple of keys / indices) into a tree of dicts and lists, root excluded."""
    out = []
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.append(prefix + (k,))
            out += paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out.append(prefix + (i,))
            out += paths(v, prefix + (i,))
    return out


def get(tree: Any, path: tuple) -> Any:
    for k in path:
        tree = tree[k]
    return tree


def put(tree: Any, path: tuple, value: Any) -> None:
    get(tree, path[:-1])[path[-1]] = value


def drop(tree: Any, path: tuple) -> None:
    parent = get(tree, path[:-1])
    del parent[path[-1]]


def dotted(path: tuple) -> str:
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else str(k))
    return out


# ----------------------------------------------------------------------------- YAML text


class _Dumper(yaml.SafeDumper):
    """Dumps NaN / inf and huge ints (which PyYAML writes as .nan / .inf / digits)."""


def dump_yaml(data: Any) -> str:
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=None, width=4096,
                     allow_unicode=True)


def duplicate_a_key_line(text: str, pick: int) -> str:
    """The text with one ``key: value`` line repeated right after itself (a duplicate key)."""
    candidates = [i for i, line in enumerate(text.splitlines()) if re.match(r"\s*[A-Za-z_][\w]*:", line)]
    lines = text.splitlines()
    i = candidates[pick % len(candidates)]
    return "\n".join(lines[: i + 1] + [lines[i]] + lines[i + 1:]) + "\n"


# ----------------------------------------------------------------------------- polygons


def _bowtie(cx: float, cy: float, r: float) -> list:
    return [[cx - r, cy - r], [cx + r, cy + r], [cx + r, cy - r], [cx - r, cy + r]]


def _star(n: int) -> list:
    return [[5 + (4 if k % 2 else 2) * math.cos(2 * math.pi * k / n),
             5 + (4 if k % 2 else 2) * math.sin(2 * math.pi * k / n)]
            for k in range(n)]


def _circle(n: int) -> list:
    return [[5 + 4 * math.cos(2 * math.pi * k / n), 5 + 4 * math.sin(2 * math.pi * k / n)] for k in range(n)]


bad_polygons = st.one_of(
    st.sampled_from([
        [], [[1, 1]], [[1, 1], [2, 2]], [[0, 0], [1, 1], [2, 2]],  # empty, too few, collinear
        [[1, 1], [1, 1], [1, 1], [1, 1]], _bowtie(5, 5, 1), [[0, 0], [4, 0], [4, 4], [2, -1], [0, 4]],
        [[0, 0], [1e-12, 0], [0, 1e-12]], [[0, 0], [1e300, 0], [0, 1e300]], [[0, 0], [math.nan, 0], [0, 1]],
        [[0, 0], [math.inf, 0], [0, 1]], [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [["a", "b"], [1, 0], [0, 1]],
        [[0, 0], [10 ** 400, 0], [0, 1]], "square", {"x": 1}, [[True, False], [1, 0], [0, 1]],
        _star(66), _circle(1001), _star(40), [[2, 2], [3, 2], [3, 3], [2, 3]][::-1],  # the last: clockwise
    ]),
    st.lists(st.lists(st.floats(-20, 20), min_size=2, max_size=2), min_size=0, max_size=8),
)

# ----------------------------------------------------------------------------- MTL

MTL_TOKENS = ["F", "G", "X", "U", "R", "!", "&", "|", "->", "(", ")", "[", "]", ",", "true", "false", "inf",
              "A", "B", "C", "O1", "M1", "Zz", "0", "1", "2", "0.5", "-1", "1e400", "1e9", "0.25", ".", "=", "<->",
              "\t", "\n", "\u00e9"]

mtl_token_text = st.lists(st.sampled_from(MTL_TOKENS), min_size=0, max_size=25).map(" ".join)
mtl_random_text = st.text(alphabet=st.sampled_from(list("FGXURAB()[],!&|->0123456789.e inf\t")), max_size=40)


@st.composite
def deep_formulas(draw) -> str:
    depth = draw(st.integers(95, 400))
    kind = draw(st.sampled_from(["paren", "not", "F", "until", "implies", "mixed"]))
    if kind == "paren":
        return "(" * depth + "A" + ")" * depth
    if kind == "not":
        return "!" * depth + "A"
    if kind == "F":
        return "F " * depth + "A"
    if kind == "until":
        return "A U " * depth + "B"
    if kind == "implies":
        return "A -> " * depth + "B"
    return "".join(draw(st.sampled_from(["!", "F ", "G[0,1] ", "X ", "("])) for _ in range(depth)) + "A"


bad_intervals = st.sampled_from(["F[2,1] A", "F[-1,2] A", "G[0,0.3] A", "F[inf,2] A", "F[0,1e400] A",
                                 "F[0,1e300] A", "G[1e20,1e21] A", "F[0,] A", "F[,2] A", "F[0 2] A",
                                 "F[0,2 A", "A U[3,1] B", "X[0,1] A", "F[0x1,2] A", "F[1_0,20] A"])

_intervals = st.sampled_from(["", "[0,1]", "[0.5,2]", "[1,inf]", "[0,0]", "[2,3.5]"])
_valid_formulas = st.recursive(
    st.sampled_from(["A", "B", "C", "O1", "M1", "true", "false"]),
    lambda sub: st.one_of(
        st.tuples(st.sampled_from(["!", "F", "G", "X"]), _intervals, sub).map(
            lambda t: f"{t[0]}{t[1] if t[0] in 'FG' else ''} {t[2]}"),
        st.tuples(sub, st.sampled_from(["&", "|", "->", "U", "R"]), _intervals, sub).map(
            lambda t: f"({t[0]} {t[1]}{t[2] if t[1] in 'UR' else ''} {t[3]})")),
    max_leaves=12)


@st.composite
def near_valid_specs(draw) -> str:
    """A formula of the grammar, often with one character deleted, doubled or replaced."""
    text = draw(_valid_formulas)
    if text and draw(st.booleans()):
        i = draw(st.integers(0, len(text) - 1))
        op = draw(st.sampled_from(["delete", "double", "replace"]))
        if op == "delete":
            text = text[:i] + text[i + 1:]
        elif op == "double":
            text = text[:i] + text[i] + text[i:]
        else:
            text = text[:i] + draw(st.sampled_from(list("()[],!&|-<>=FGXUR019.e "))) + text[i + 1:]
    return text


specs = st.one_of(near_valid_specs(), near_valid_specs(), mtl_token_text, mtl_random_text, deep_formulas(),
                  bad_intervals,
                  st.sampled_from(["F G[0,2] NOPE", "F Goal", "G !(O1 | O9)", "F G[0,2] A & F inf", "",
                                   "   ", "F G A & " * 3000 + "A"]))


# ----------------------------------------------------------------------------- scenarios


def load_base(path: Path) -> dict:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


BASES = {p.stem: load_base(p) for p in SCENARIO_FILES}


def _linear_base() -> dict:
    """ws1 with the double integrator written as a ``linear`` model (no shared scenario uses one)."""
    data = copy.deepcopy(BASES.get("ws1-double_integrator-phi1") or next(iter(BASES.values())))
    dt = 0.5
    data["name"] = "ws1-linear"
    data["dt"] = dt
    data["vehicle"] = {
        "model": "linear",
        "A": [[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]],
        "B": [[dt * dt / 2, 0], [0, dt * dt / 2], [dt, 0], [0, dt]],
        "position": [0, 1],
        "state_bounds": [None, None, [-2, 2], [-2, 2]],
        "input_bounds": [[-2, 2], [-2, 2]],
        "initial_state": [0.5, 0.5, 0, 0],
    }
    data["cost"] = {"input_l1": [1.0, 1.0]}
    return data


BASES["ws1-linear"] = _linear_base()


@st.composite
def scenario_mutants(draw) -> Mutant:
    """A shared scenario with one to three structural or value mutations, or a text-level one."""
    name = draw(st.sampled_from(sorted(BASES)))
    data = copy.deepcopy(BASES[name])
    notes = [name]
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "value", "rename", "polygon", "spec", "dims", "unknown_region",
                                   "number", "add_key", "dup_key"]))
        all_paths = paths(data)
        if op == "drop" and all_paths:
            p = draw(st.sampled_from(all_paths))
            drop(data, p)
            notes.append(f"drop {dotted(p)}")
        elif op == "value" and all_paths:
            p = draw(st.sampled_from(all_paths))
            v = _fresh(draw(hostile_values))
            put(data, p, v)
            notes.append(f"{dotted(p)} = {v!r:.60}")
        elif op == "rename":
            p = draw(st.sampled_from([q for q in all_paths if isinstance(q[-1], str)] or [("name",)]))
            if p[-1] in get(data, p[:-1]):
                parent = get(data, p[:-1])
                new = draw(st.sampled_from(["Name", "dt ", "horizon2", "polygonn", "init_state", "1", "true", "F"]))
                parent[new] = parent.pop(p[-1])
                notes.append(f"rename {dotted(p)} -> {new!r}")
        elif op == "polygon":
            region = draw(st.sampled_from(["workspace"] + [f"regions.{r}" for r in (data.get("regions") or {})
                                                           if isinstance(data.get("regions"), dict)]))
            target = data
            for part in region.split("."):
                target = target.get(part) if isinstance(target, dict) else None
            if isinstance(target, dict):
                poly = _fresh(draw(bad_polygons))
                target["polygon"] = poly
                notes.append(f"{region}.polygon = {str(poly):.60}")
        elif op == "spec":
            data["spec"] = draw(specs)
            notes.append(f"spec = {data['spec']!r:.60}")
        elif op == "dims":
            veh = data.get("vehicle")
            if isinstance(veh, dict):
                key = draw(st.sampled_from(["initial_state", "bounds", "inertia"] if veh.get("model") != "linear"
                                           else ["initial_state", "A", "B", "position", "state_bounds",
                                                 "input_bounds"]))
                v = _fresh(draw(st.sampled_from([[0.5] * 3, [0.5] * 11, [], {"x": 0.5, "w": 1}, {"x": [1, 2]},
                                          {"z": [1, 2, 3]}, {"velocity": [1, 2]}, {"z": [3, 0.5]},
                                          [[1, 2], [3, 4]], {"speed": [-1, -2]}, {"velocity": -2},
                                          {"turn_rate": math.nan}, [1, 2], [[1e300, 0], [0, 1e300]],
                                          [[1, 0, 0.5, 0]] * 4, [[0, 0]] * 4, [0, 0], [0, 7], [None] * 4,
                                          [[2, 1]] * 4, [[1e7, 0], [0, 1], [0, 0], [0, 0]], [[1]], [[[1]]]])))
                veh[key] = v
                notes.append(f"vehicle.{key} = {v!r}")
        elif op == "unknown_region":
            data["spec"] = f"F G[0,2] {draw(st.sampled_from(['Q', 'a1', 'AA', 'O', 'M2', 'true_']))} & G !O1"
            notes.append(f"spec = {data['spec']!r}")
        elif op == "number":
            key = draw(st.sampled_from(["dt", "horizon", "cost"]))
            v = draw(st.sampled_from(NASTY_NUMBERS + [0.3, 7, 10_001, 2.5, 1e-5]))
            if key == "cost":
                data["cost"] = {"input_l1": v}
            else:
                data[key] = v
            notes.append(f"{key} = {v!r}")
        elif op == "add_key":
            k = draw(st.sampled_from(["extra", "Spec", "loop", "regions2"]))
            data[k] = _fresh(draw(hostile_values))
            notes.append(f"add {k}")
    text = dump_yaml(data)
    if draw(st.integers(0, 9)) == 0:
        text = duplicate_a_key_line(text, draw(st.integers(0, 1000)))
        notes.append("duplicate a key line")
    raw = text.encode("utf-8")
    if draw(st.integers(0, 9)) == 0:  # a text-level accident on top
        raw, note = draw(byte_damage(raw))
        notes.append(note)
    return Mutant("scenario", raw, "; ".join(notes))


@st.composite
def byte_damage(draw, raw: bytes) -> tuple[bytes, str]:
    op = draw(st.sampled_from(["truncate", "bad_utf8", "nul", "bom", "tab", "cr"]))
    at = draw(st.integers(0, max(0, len(raw) - 1)))
    if op == "truncate":
        return raw[:at], f"truncated at byte {at}"
    if op == "bad_utf8":
        return raw[:at] + b"\xff\xfe\xc3" + raw[at:], f"bytes ff fe c3 at {at}"
    if op == "nul":
        return raw[:at] + b"\x00" + raw[at:], f"NUL at {at}"
    if op == "bom":
        return b"\xef\xbb\xbf" + raw, "BOM"
    if op == "tab":
        return raw[:at] + b"\t" + raw[at:], f"tab at {at}"
    return raw.replace(b"\n", b"\r"), "CR line ends"


def hostile_yaml_documents() -> list[tuple[str, bytes]]:
    """Fixed text-level attacks on a YAML reader (scenario or configuration)."""
    good = SCENARIO_FILES[0].read_bytes()
    laughs = b'a: &a ["x","x","x","x","x","x","x","x","x"]\n' + b"".join(
        f'{chr(98 + i)}: &{chr(98 + i)} [{", ".join("*" + chr(97 + i) for _ in range(9))}]\n'.encode()
        for i in range(9))
    return [
        ("empty", b""),
        ("comment only", b"# nothing\n"),
        ("a list", b"- a\n- b\n"),
        ("a scalar", b"42\n"),
        ("non-UTF-8", good[:50] + b"\xff\xfe" + good[50:]),
        ("UTF-16", good.decode().encode("utf-16")),
        ("binary", bytes(range(256)) * 4),
        ("NUL bytes", b"name: a\x00b\n"),
        ("control character", b"name: a\x07b\n"),
        ("billion laughs", laughs),
        ("recursive alias", b"a: &a [1, *a]\n"),
        ("recursive mapping alias", b"&a {x: *a}\n"),
        ("undefined alias", b"name: *nope\n"),
        ("deep flow lists", b"name: " + b"[" * 5000 + b"]" * 5000 + b"\n"),
        ("deep flow mappings", b"a: " + b"{a: " * 3000 + b"1" + b"}" * 3000 + b"\n"),
        ("deep block mappings", b"".join(b"  " * i + b"k:\n" for i in range(200)) + b"  " * 200 + b"v\n"),
        ("deep aliases", b"".join(f"a{i}: &a{i} [{'*a' + str(i - 1) if i else '1'}]\n".encode() for i in range(100))),
        ("two documents", good + b"\n---\nname: again\n"),
        ("python tag", b"name: !!python/object/apply:os.system ['true']\n"),
        ("unknown tag", b"name: !foo bar\n"),
        ("huge integer", b"horizon: " + b"9" * 5000 + b"\n"),
        ("unhashable key", b"? [a, b]\n: 1\n"),
        ("duplicate top-level key", good + b"\nname: twice\n"),
        ("tabs", b"name:\tx\n\tdt: 1\n"),
        ("bad indentation", b"name: x\n  dt: 1\n dt: 2\n"),
        ("unterminated string", b'name: "abc\n'),
        ("very long line", b"name: " + b"x" * 300_000 + b"\n"),
        ("merge key bomb", b"a: &a {x: 1}\nb: {<<: [*a, *a, *a]}\n"),
        ("truncated", good[: len(good) // 2]),
    ]


# ----------------------------------------------------------------------------- mission files

BASE_PLAN = json.loads(PLAN_FILE.read_text(encoding="utf-8"))
BASE_WPL = WPL_FILE.read_text(encoding="utf-8")
BASE_FENCE = FENCE_FILE.read_text(encoding="utf-8")


@st.composite
def plan_mutants(draw) -> Mutant:
    """The sample .plan with one to three mutations (any key path, or targeted ones)."""
    data = copy.deepcopy(BASE_PLAN)
    notes = []
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "value", "param", "fence", "rally", "items", "type", "obstacle"]))
        all_paths = paths(data)
        if op == "drop":
            p = draw(st.sampled_from(all_paths))
            drop(data, p)
            notes.append(f"drop {dotted(p)}")
        elif op == "value":
            p = draw(st.sampled_from(all_paths))
            v = _fresh(draw(hostile_values))
            put(data, p, v)
            notes.append(f"{dotted(p)} = {v!r:.60}")
        elif op == "param":
            items = data.get("mission", {}).get("items") if isinstance(data.get("mission"), dict) else None
            if isinstance(items, list) and items and isinstance(items[0], dict):
                i = draw(st.integers(0, len(items) - 1))
                if isinstance(items[i], dict) and isinstance(items[i].get("params"), list) and items[i]["params"]:
                    j = draw(st.integers(0, len(items[i]["params"]) - 1))
                    v = draw(st.sampled_from(NASTY_NUMBERS + [None, 91.0, -181.0, 47.0, 8.5, "x"]))
                    items[i]["params"][j] = v
                    notes.append(f"mission.items[{i}].params[{j}] = {v!r}")
        elif op == "fence":
            polys = data.get("geoFence", {}).get("polygons") if isinstance(data.get("geoFence"), dict) else None
            if isinstance(polys, list) and polys and isinstance(polys[0], dict):
                i = draw(st.integers(0, len(polys) - 1))
                if isinstance(polys[i], dict):
                    v = _fresh(draw(st.sampled_from([[], [[47.3977, 8.5456]], [[47.3977, 8.5456]] * 3,
                                              [[47.39777, 8.54563], [47.39780, 8.54567], [47.39777, 8.54567],
                                               [47.39780, 8.54563]], [[95, 8], [47, 8], [47, 9]], "x",
                                              [[47.3977, math.nan], [47.3978, 8.5456], [47.3977, 8.5457]]])))
                    polys[i]["polygon"] = v
                    notes.append(f"geoFence.polygons[{i}].polygon = {v!r:.60}")
        elif op == "rally":
            data["rallyPoints"] = _fresh(draw(st.sampled_from([{"points": 5}, {"points": [[1, 2]]}, {"points": "ab"},
                                                       [], {"points": [[47.3977, 8.5456, math.inf]]}])))
            notes.append(f"rallyPoints = {data['rallyPoints']!r}")
        elif op == "items":
            m = data.get("mission")
            if isinstance(m, dict) and isinstance(m.get("items"), list):
                v = draw(st.sampled_from(["dup", "empty", "huge"]))
                m["items"] = m["items"] * 2 if v == "dup" else ([] if v == "empty" else m["items"][:1] * 400)
                notes.append(f"mission.items {v}")
        elif op == "type":
            items = data.get("mission", {}).get("items") if isinstance(data.get("mission"), dict) else None
            if isinstance(items, list) and items and isinstance(items[-1], dict):
                k, v = draw(st.sampled_from([("type", "ComplexItem"), ("type", "Weird"), ("command", 5001),
                                             ("command", 99999), ("frame", 3.5), ("autoContinue", "false"),
                                             ("command", 2 ** 70), ("frame", -1)]))
                items[-1][k] = v
                notes.append(f"mission.items[-1].{k} = {v!r}")
        elif op == "obstacle":
            data["mtlObstacles"] = _fresh(draw(st.sampled_from([[{"polygon": "x"}], [{"polygon": [[1, 2]] * 3}], "x",
                                                         [{"name": "F", "polygon": [[47.3977, 8.5456],
                                                                                    [47.3978, 8.5456],
                                                                                    [47.3978, 8.5457]]}],
                                                         [{"polygon": [[47.3977, 8.5456], [47.3978, 8.5456],
                                                                       [47.3978, 8.5457]], "velocity": [1e308, 0]}]])))
            notes.append(f"mtlObstacles = {data['mtlObstacles']!r:.60}")
    raw = json.dumps(data, indent=1).encode("utf-8")
    if draw(st.integers(0, 9)) == 0:
        raw, note = draw(byte_damage(raw))
        notes.append(note)
    return Mutant("plan", raw, "; ".join(notes) or "unchanged")


@st.composite
def wpl_mutants(draw, base: str = BASE_WPL) -> Mutant:
    """A QGC WPL file with damaged lines or fields."""
    lines = base.splitlines()
    notes = []
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["field", "drop_field", "add_field", "header", "dup_line", "drop_line", "junk"]))
        i = draw(st.integers(1, len(lines) - 1)) if len(lines) > 1 else 0
        fields = lines[i].split("\t") if i < len(lines) else []
        if op == "field" and fields:
            j = draw(st.integers(0, len(fields) - 1))
            v = draw(st.sampled_from(["nan", "inf", "-inf", "1e305", "99999999999999999999", "-1", "1.5", "abc",
                                      "", "100", "-200", "1e-400", "0x10", "\u00e9", "256", "65536"]))
            fields[j] = v
            lines[i] = "\t".join(fields)
            notes.append(f"line {i + 1} field {j} = {v!r}")
        elif op == "drop_field" and fields:
            lines[i] = "\t".join(fields[:-1])
            notes.append(f"line {i + 1} one field fewer")
        elif op == "add_field" and fields:
            lines[i] = "\t".join(fields + ["0"])
            notes.append(f"line {i + 1} one field more")
        elif op == "header":
            lines[0] = draw(st.sampled_from(["QGC WPL 100", "QGC WPL PB 110", "QGC WPL 111", "", "qgc wpl 110",
                                             "QGC WPL 110 extra"]))
            notes.append(f"header {lines[0]!r}")
        elif op == "dup_line" and i < len(lines):
            lines.insert(i, lines[i])
            notes.append(f"line {i + 1} twice")
        elif op == "drop_line" and len(lines) > 1:
            del lines[i]
            notes.append(f"line {i + 1} dropped")
        elif op == "junk":
            lines.insert(i, draw(st.sampled_from(["hello world", "1 2 3", "# a comment", "   ", "\t\t\t",
                                                  "0\t0\t0\t16" + "\t0" * 8])))
            notes.append(f"junk line at {i + 1}")
    raw = ("\n".join(lines) + "\n").encode("utf-8")
    if draw(st.integers(0, 9)) == 0:
        raw, note = draw(byte_damage(raw))
        notes.append(note)
    return Mutant("wpl", raw, "; ".join(notes))


# ----------------------------------------------------------------------------- configuration


@st.composite
def config_mutants(draw) -> Mutant:
    """The serve configuration with one to three mutations (no fuzzed strings at path keys)."""
    data = copy.deepcopy(GOOD_CONFIG)
    notes = []
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "value", "unknown", "section", "number"]))
        all_paths = [p for p in paths(data) if not (set(map(str, p)) & PATH_KEYS)]
        if op == "drop" and all_paths:
            p = draw(st.sampled_from(all_paths))
            drop(data, p)
            notes.append(f"drop {dotted(p)}")
        elif op == "value" and all_paths:
            p = draw(st.sampled_from(all_paths))
            v = _fresh(draw(hostile_values))
            put(data, p, v)
            notes.append(f"{dotted(p)} = {v!r:.60}")
        elif op == "unknown":
            sec = draw(st.sampled_from(["server", "mission_manager", "mission_spec"]))
            if isinstance(data.get(sec), dict):
                data[sec][draw(st.sampled_from(["gapp", "max_item", "vehicles", "1", "null"]))] = 1
                notes.append(f"unknown key in {sec}")
        elif op == "section":
            sec = draw(st.sampled_from(["server", "mission_manager", "mission_spec"]))
            data[sec] = _fresh(draw(st.sampled_from([None, [], "x", 5, [1, 2], {"": 1}])))
            notes.append(f"{sec} = {data[sec]!r}")
        elif op == "number":
            sec, key = draw(st.sampled_from([("server", "max_items"), ("server", "status_rate_hz"),
                                             ("mission_manager", "time_limit"), ("mission_manager", "window"),
                                             ("mission_manager", "derate"), ("mission_spec", "dt"),
                                             ("mission_spec", "default_radius"), ("mission_manager", "gap")]))
            if isinstance(data.get(sec), dict):
                v = draw(st.sampled_from(NASTY_NUMBERS + [0.5, 2, 70000]))
                data[sec][key] = v
                notes.append(f"{sec}.{key} = {v!r}")
    raw = dump_yaml(data).encode("utf-8")
    if draw(st.integers(0, 9)) == 0:
        raw, note = draw(byte_damage(raw))
        notes.append(note)
    return Mutant("config", raw, "; ".join(notes))


# ----------------------------------------------------------------------------- properties

#: Keys of messages that are not a key path: the file, its YAML, the whole document.
WHOLE_FILE_KEYS = ("<file>", "<yaml>", "<document>")
MAX_FIRST_LINE = 500


def first_line(text: str) -> str:
    return text.splitlines()[0] if text else ""


def check_scenario_error(err: Exception, path: Path) -> None:
    """The properties of a refused scenario (in-process)."""
    from mission_server.planning.scenario import ScenarioError

    assert isinstance(err, ScenarioError), f"{type(err).__name__}: {err}"
    text = str(err)
    head = first_line(text)
    assert head.startswith(f"{path}: {err.key}: "), head
    assert err.key and "\n" not in err.key and err.message.strip(), repr(err.key)
    assert len(head) <= MAX_FIRST_LINE, f"{len(head)} characters: {head[:200]}"
    extra = text.splitlines()[1:]
    if extra:  # only the spec's caret display
        assert err.key == "spec" and len(extra) == 2 and extra[1].strip() == "^", text[:400]
    if err.key == "<yaml>":
        assert re.search(r"line \d+", err.message), err.message
    elif err.key not in WHOLE_FILE_KEYS and "required" not in err.message and "missing" not in err.message:
        assert re.search(r"\(line \d+\)|line \d+", head), head  # a key in the file: its line


def check_mission_error(err: Exception, path: Path) -> None:
    """A refused mission file (in-process, load_mission_file)."""
    from mission_server.missions.mission_file import MissionFileError

    assert isinstance(err, MissionFileError), f"{type(err).__name__}: {err}"
    text = str(err)
    assert "\n" not in text, text
    assert text.startswith(f"{path}: "), text
    assert err.message.strip() and len(text) <= MAX_FIRST_LINE + len(str(path)), text[:300]


def check_cli_refusal(proc: subprocess.CompletedProcess, path: Path) -> None:
    """``python -m mission_server ... FILE`` refused FILE: exit 2, no traceback, one message naming it."""
    err = proc.stderr
    assert proc.returncode == 2, f"exit {proc.returncode}\n{err[-2000:]}"
    assert "Traceback" not in err, err[-2000:]
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err[-2000:]
    assert errors[0].startswith(f"error: {path}: ") or errors[0].startswith(f"error: {path.name}"), errors[0]


# ----------------------------------------------------------------------------- running the CLI


def run_cli(args: list[str], env_dir: Path, timeout: float = 90.0) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``python -m mission_server ARGS`` bounded in time, with its state and HOME in
    ``env_dir`` (``serve`` creates a state directory); returns (process, seconds)."""
    env = dict(os.environ)
    env.update(PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""), HOME=str(env_dir),
               XDG_STATE_HOME=str(env_dir / "state"), MPLBACKEND="Agg")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "mission_server", *args], cwd=str(env_dir), env=env,
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    return proc, time.monotonic() - t0
