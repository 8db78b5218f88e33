"""Tests of mission_server/planning/scenario.py: the shared scenarios load, and every kind of invalid
scenario (made by editing a copy of a shared file) gives a ScenarioError naming file and key."""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from encoders.mtl import atoms, parse
from encoders.mtl.syntax import MTLSyntaxError
from mission_server.planning.scenario import (
    Scenario,
    ScenarioError,
    embedded_scenario_names,
    load_scenario,
    resolve_scenario,
)
from tests.conftest import shared_dir

ROOT = Path(__file__).resolve().parents[1]
EMBEDDED_DIR = ROOT / "mission_server" / "scenarios"
NAMES = sorted(p.stem for p in EMBEDDED_DIR.glob("*.yaml"))
EXPECTED_NAMES = [
    "ws1-car-phi1", "ws1-car-phi2", "ws1-double_integrator-phi1", "ws1-quadrotor-phi1", "ws1-quadrotor-phi2",
    "ws2-car-phi3", "ws2-car-phi4", "ws2-quadrotor-phi3", "ws2-quadrotor-phi4",
]
QUAD = "ws1-quadrotor-phi1"
CAR = "ws1-car-phi1"



# ----------------------------------------------------------------------------- shipped files


def test_embedded_names_are_the_nine_case_studies():
    assert NAMES == EXPECTED_NAMES
    assert embedded_scenario_names() == EXPECTED_NAMES


@pytest.mark.parametrize("name", EXPECTED_NAMES)
def test_shared_and_embedded_copies_are_identical(name):
    assert (shared_dir("scenarios") / f"{name}.yaml").read_bytes() == (EMBEDDED_DIR / f"{name}.yaml").read_bytes()


def _check_loaded(sc: Scenario, name: str) -> None:
    raw = yaml.safe_load((EMBEDDED_DIR / f"{name}.yaml").read_text())
    assert sc.name == raw["name"] == name
    assert sc.dt == 0.5 and sc.horizon == 50 and sc.loop is False
    assert sc.workspace.name == "workspace" and sc.workspace.is_convex
    assert sc.workspace.polygon.area == pytest.approx(100.0)
    assert sc.vehicle.name == raw["vehicle"]["model"]
    assert sc.initial_state.shape == (sc.vehicle.n_states,)
    for state, value in raw["vehicle"]["initial_state"].items():
        assert sc.initial_state[sc.vehicle.state_names.index(state)] == value
    assert sc.cost_weights.shape == (sc.vehicle.n_inputs,)
    np.testing.assert_allclose(sc.cost_weights, raw["cost"]["input_l1"])
    assert list(sc.regions) == list(raw["regions"])
    assert list(sc.moving_regions) == ["M1"]
    assert set(sc.static_regions) == set(raw["regions"]) - {"M1"}
    np.testing.assert_allclose(sc.regions["M1"].velocity, raw["regions"]["M1"]["velocity"])
    assert sc.spec_text == raw["spec"]
    assert sc.spec == parse(raw["spec"])
    assert atoms(sc.spec) <= set(sc.regions)
    np.testing.assert_allclose(sc.times, np.arange(51) * 0.5)
    np.testing.assert_allclose(sc.initial_position, [raw["vehicle"]["initial_state"]["x"],
                                                     raw["vehicle"]["initial_state"]["y"]])


@pytest.mark.parametrize("name", EXPECTED_NAMES)
def test_shared_scenarios_load_unchanged(name):
    path = shared_dir("scenarios") / f"{name}.yaml"
    sc = load_scenario(path)
    assert sc.source == str(path)
    _check_loaded(sc, name)


@pytest.mark.parametrize("name", EXPECTED_NAMES)
def test_embedded_scenarios_load_by_name(name):
    path = resolve_scenario(name)
    assert path.is_file() and path.name == f"{name}.yaml"
    assert resolve_scenario(f"{name}.yaml") == path
    _check_loaded(load_scenario(path), name)


def test_resolve_prefers_an_existing_path_and_lists_names_otherwise(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text((EMBEDDED_DIR / f"{QUAD}.yaml").read_text())
    assert resolve_scenario(p) == p
    assert resolve_scenario(str(p)) == p
    with pytest.raises(ScenarioError) as info:
        resolve_scenario("ws3-blimp-phi9")
    assert info.value.path == "ws3-blimp-phi9"
    for name in EXPECTED_NAMES:
        assert name in info.value.message
    with pytest.raises(ScenarioError):
        resolve_scenario(tmp_path)  # a directory


def test_from_mapping_without_a_file():
    data = yaml.safe_load((EMBEDDED_DIR / f"{CAR}.yaml").read_text())
    sc = Scenario.from_mapping(data)
    assert sc.source == "<embedded>"
    _check_loaded(sc, CAR)
    data["horizon"] = 0
    with pytest.raises(ScenarioError) as info:
        Scenario.from_mapping(data)
    assert str(info.value).startswith("<embedded>: horizon: ")


def test_with_horizon_and_with_initial_state():
    sc = load_scenario(resolve_scenario(QUAD))
    short = sc.with_horizon(10)
    assert short.horizon == 10 and sc.horizon == 50
    assert short.regions is sc.regions and short.spec == sc.spec
    assert len(short.times) == 11
    with pytest.raises(ScenarioError):
        sc.with_horizon(0)
    with pytest.raises(ScenarioError):
        sc.with_horizon(2.5)
    x0 = np.arange(10.0)
    moved = sc.with_initial_state(x0)
    np.testing.assert_array_equal(moved.initial_state, x0)
    with pytest.raises(ScenarioError):
        sc.with_initial_state([1.0, 2.0])


def test_optional_keys_loop_and_initial_state(tmp_path):
    data = _base(QUAD)
    data["loop"] = True
    del data["vehicle"]["initial_state"]
    data["vehicle"]["bounds"]["z"] = [0.0, 3.0]
    data["workspace"]["polygon"] = [[-1, -1], [10, -1], [10, 10], [-1, 10]]
    sc = _load(tmp_path, data)
    assert sc.loop is True
    np.testing.assert_array_equal(sc.initial_state, np.zeros(10))


def test_clockwise_region_and_nonconvex_region_are_accepted(tmp_path):
    data = _base(CAR)
    data["regions"]["A"]["polygon"] = data["regions"]["A"]["polygon"][::-1]
    data["regions"]["L"] = {"polygon": [[3, 7], [4.5, 7], [4.5, 7.5], [3.5, 7.5], [3.5, 9], [3, 9]]}
    sc = _load(tmp_path, data)
    assert sc.regions["A"].polygon.exterior.is_ccw
    assert len(sc.regions["L"].pieces) == 2


def test_linear_model_takes_a_list_as_initial_state(tmp_path):
    data = _base("ws1-double_integrator-phi1")
    data["vehicle"] = {
        "model": "linear",
        "A": [[1, 0, 0.5, 0], [0, 1, 0, 0.5], [0, 0, 1, 0], [0, 0, 0, 1]],
        "B": [[0.125, 0], [0, 0.125], [0.5, 0], [0, 0.5]],
        "position": [0, 1],
        "initial_state": [0.5, 0.5, 0.0, 0.0],
        "state_bounds": [None, None, [-2, 2], [-2, 2]],
    }
    sc = _load(tmp_path, data)
    np.testing.assert_array_equal(sc.initial_state, [0.5, 0.5, 0.0, 0.0])
    data["vehicle"]["initial_state"] = [0.5, 0.5, 0.0]
    err = _error(tmp_path, data)
    assert err.key == "vehicle.initial_state" and "4 values" in err.message
    data["vehicle"]["initial_state"] = [0.5, 0.5, 3.0, 0.0]
    assert _error(tmp_path, data).key == "vehicle.initial_state[2]"


# ----------------------------------------------------------------------------- invalid files


def _base(name: str) -> dict[str, Any]:
    return yaml.safe_load((EMBEDDED_DIR / f"{name}.yaml").read_text())


def _write(tmp_path: Path, data: Any) -> Path:
    path = tmp_path / "edited.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _load(tmp_path: Path, data: Any) -> Scenario:
    return load_scenario(_write(tmp_path, data))


def _error(tmp_path: Path, data: Any) -> ScenarioError:
    path = _write(tmp_path, data)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.path == str(path)
    assert str(err) == f"{path}: {err.key}: {err.message}"
    return err


def _text_error(tmp_path: Path, text: str) -> ScenarioError:
    path = tmp_path / "edited.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: {info.value.key}: {info.value.message}"
    return info.value


def _set(*keys: Any, value: Any) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return edit


def _delete(*keys: Any) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]
    return edit


def _rename_region(old: str, new: str) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        d["regions"] = {(new if k == old else k): v for k, v in d["regions"].items()}
        d["spec"] = d["spec"].replace(f" {old} ", f" {new} ")
    return edit


BOWTIE = [[7.5, 1.0], [9.0, 2.5], [9.0, 1.0], [7.5, 2.5]]
CASES = [
    # (id, base scenario, edit, expected key, words in the message)
    ("missing-key", QUAD, _delete("spec"), "spec", "missing"),
    ("missing-workspace", QUAD, _delete("workspace"), "workspace", "missing"),
    ("unknown-key", QUAD, _set("colour", value="red"), "colour", "unknown top-level key"),
    ("dt-negative", QUAD, _set("dt", value=-0.5), "dt", "positive"),
    ("dt-zero", QUAD, _set("dt", value=0), "dt", "positive"),
    ("dt-text", QUAD, _set("dt", value="fast"), "dt", "positive number"),
    ("dt-bool", QUAD, _set("dt", value=True), "dt", "positive number"),
    ("horizon-float", QUAD, _set("horizon", value=2.5), "horizon", "positive integer"),
    ("horizon-zero", QUAD, _set("horizon", value=0), "horizon", "positive integer"),
    ("horizon-text", QUAD, _set("horizon", value="50"), "horizon", "positive integer"),
    ("name-empty", QUAD, _set("name", value=""), "name", "non-empty string"),
    ("loop-not-bool", QUAD, _set("loop", value="yes please"), "loop", "true or false"),
    ("workspace-nonconvex", QUAD,
     _set("workspace", "polygon", value=[[0, 0], [10, 0], [10, 10], [5, 5], [0, 10]]),
     "workspace.polygon", "convex"),
    ("workspace-unknown-key", QUAD, _set("workspace", "velocity", value=[1, 0]), "workspace.velocity", "unknown key"),
    ("workspace-not-mapping", QUAD, _set("workspace", value=[[0, 0], [1, 0], [1, 1]]), "workspace", "mapping"),
    ("region-self-intersecting", QUAD, _set("regions", "B", "polygon", value=BOWTIE),
     "regions.B.polygon", "self-intersecting at (8.25, 1.75)"),
    ("region-too-few-vertices", QUAD, _set("regions", "B", "polygon", value=[[1, 1], [2, 2]]),
     "regions.B.polygon", "at least 3 distinct vertices"),
    ("region-zero-area", QUAD, _set("regions", "B", "polygon", value=[[1, 1], [2, 2], [3, 3]]),
     "regions.B.polygon", "zero area"),
    ("region-bad-vertex", QUAD, _set("regions", "B", "polygon", value=[[1, 1], [2, 1], "x"]),
     "regions.B.polygon", "vertex 2"),
    ("region-no-polygon", QUAD, _set("regions", "B", value={"velocity": [1, 0]}), "regions.B.polygon", "missing"),
    ("region-unknown-key", QUAD, _set("regions", "B", "colour", value="green"), "regions.B.colour", "unknown key"),
    ("region-bad-velocity", QUAD, _set("regions", "M1", "velocity", value=[1, 2, 3]), "regions.M1.velocity",
     "velocity"),
    ("region-keyword-name", QUAD, _rename_region("A", "F"), "regions.F", "MTL keyword"),
    ("region-keyword-name-true", QUAD, _rename_region("A", "true"), "regions.true", "MTL keyword"),
    ("region-not-a-name", QUAD, _rename_region("A", "zone-1"), "regions.zone-1", "not an MTL name"),
    ("regions-not-mapping", QUAD, _set("regions", value=[1, 2]), "regions", "mapping"),
    ("spec-syntax", QUAD, _set("spec", value="F G[0,2] A & (B | C"), "spec", "syntax error at column"),
    ("spec-not-string", QUAD, _set("spec", value=5), "spec", "string"),
    ("spec-unknown-region", QUAD, _set("spec", value="F G[0,2] A & F Q & G !O1"), "spec",
     "unknown region 'Q' (known regions: A, B, C, O1, O2, O3, M1)"),
    ("spec-interval-not-steps", QUAD, _set("spec", value="F G[0,2.25] A"), "spec", "whole number of steps"),
    ("spec-interval-not-steps-until", QUAD, _set("spec", value="!B U[0.2,10] A"), "spec", "whole number of steps"),
    ("dt-makes-interval-fractional", QUAD, _set("dt", value=0.3), "spec", "whole number of steps"),
    ("vehicle-missing-model", QUAD, _delete("vehicle", "model"), "vehicle.model", "missing"),
    ("vehicle-unknown-model", QUAD, _set("vehicle", "model", value="blimp"), "vehicle.model", "blimp"),
    ("vehicle-bad-bound", CAR, _set("vehicle", "bounds", "speed", value="fast"), "vehicle.bounds.speed", ""),
    ("vehicle-bad-mass", QUAD, _set("vehicle", "mass", value=-1.0), "vehicle.mass", "positive"),
    ("vehicle-unknown-key", QUAD, _set("vehicle", "colour", value="red"), "vehicle.colour", "unknown"),
    ("vehicle-not-mapping", QUAD, _set("vehicle", value="quadrotor"), "vehicle", "mapping"),
    ("initial-state-outside-bounds", QUAD, _set("vehicle", "initial_state", "z", value=0.2),
     "vehicle.initial_state.z", "outside its bounds [0.5, 3]"),
    ("initial-state-unnamed-outside-bounds", QUAD, _delete("vehicle", "initial_state", "z"),
     "vehicle.initial_state.z", "not named"),
    ("initial-state-speed-outside-bounds", "ws1-double_integrator-phi1",
     _set("vehicle", "initial_state", "vx", value=2.5), "vehicle.initial_state.vx", "outside its bounds"),
    ("initial-state-unknown-state", QUAD, _set("vehicle", "initial_state", "w", value=1.0),
     "vehicle.initial_state.w", "unknown state 'w'"),
    ("initial-state-not-number", QUAD, _set("vehicle", "initial_state", "x", value="left"),
     "vehicle.initial_state.x", "finite number"),
    ("initial-position-outside-workspace", CAR, _set("vehicle", "initial_state", "x", value=12.0),
     "vehicle.initial_state", "outside the workspace"),
    ("cost-wrong-length", QUAD, _set("cost", "input_l1", value=[1.0, 1.0]), "cost.input_l1", "3 weights"),
    ("cost-negative", CAR, _set("cost", "input_l1", value=[1.0, -1.0]), "cost.input_l1[1]", ">= 0"),
    ("cost-unknown-key", CAR, _set("cost", "input_l2", value=1.0), "cost.input_l2", "unknown key"),
    ("cost-missing-weights", CAR, _set("cost", value={}), "cost.input_l1", "missing"),
    ("cost-missing", CAR, _delete("cost"), "cost", "missing"),
]


@pytest.mark.parametrize("case_id, base, edit, key, words", CASES, ids=[c[0] for c in CASES])
def test_invalid_scenarios_name_the_key(tmp_path, case_id, base, edit, key, words):
    data = copy.deepcopy(_base(base))
    edit(data)
    err = _error(tmp_path, data)
    assert err.key == key, str(err)
    assert words in err.message, str(err)
    assert f": {key}: " in str(err)


def test_cost_scalar_is_broadcast(tmp_path):
    data = _base(QUAD)
    data["cost"]["input_l1"] = 2.0
    np.testing.assert_array_equal(_load(tmp_path, data).cost_weights, [2.0, 2.0, 2.0])


def test_spec_syntax_error_reports_the_parser_column(tmp_path):
    bad = "F G[0,2] A & F G[0,2 B"
    with pytest.raises(MTLSyntaxError) as parsed:
        parse(bad)
    data = _base(QUAD)
    data["spec"] = bad
    err = _error(tmp_path, data)
    assert err.key == "spec"
    assert f"column {parsed.value.column}" in err.message
    assert bad in err.message  # the formula with a caret under the column
    assert err.line is not None


def test_yaml_syntax_error_reports_the_line(tmp_path):
    text = (EMBEDDED_DIR / f"{QUAD}.yaml").read_text()
    lines = text.splitlines()
    index = next(i for i, line in enumerate(lines) if line.startswith("horizon:"))
    lines[index] = "horizon: [50"
    err = _text_error(tmp_path, "\n".join(lines) + "\n")
    assert err.key == "<yaml>"
    assert "YAML syntax error at line" in err.message


def test_yaml_syntax_error_bad_indentation(tmp_path):
    text = (EMBEDDED_DIR / f"{CAR}.yaml").read_text().replace("  headings: 8", "    headings: 8")
    err = _text_error(tmp_path, text)
    assert err.key == "<yaml>"
    line = next(i for i, l in enumerate(text.splitlines(), 1) if "headings: 8" in l)
    assert f"line {line}," in err.message


@pytest.mark.parametrize("text", ["- a\n- b\n", "just words\n", "42\n"])
def test_top_level_must_be_a_mapping(tmp_path, text):
    err = _text_error(tmp_path, text)
    assert err.key == "<document>" and "top level must be a mapping" in err.message


def test_empty_file(tmp_path):
    err = _text_error(tmp_path, "# nothing\n")
    assert err.key == "<document>" and "empty" in err.message


def test_duplicate_keys_are_refused(tmp_path):
    text = (EMBEDDED_DIR / f"{QUAD}.yaml").read_text()
    line_a = next(i for i, l in enumerate(text.splitlines(), 1) if l.startswith("  A: "))
    text = text.replace("  B: {polygon", "  A: {polygon", 1)
    err = _text_error(tmp_path, text)
    assert err.key == "regions.A"
    assert f"duplicate key (first at line {line_a})" in err.message


def test_errors_carry_the_line_of_the_key(tmp_path):
    text = (EMBEDDED_DIR / f"{CAR}.yaml").read_text()
    text = text.replace("speed: [0.0, 3.0]", "speed: [3.0, 0.0]")
    err = _text_error(tmp_path, text)
    line = next(i for i, l in enumerate(text.splitlines(), 1) if "speed: [3.0, 0.0]" in l)
    assert err.key.startswith("vehicle.bounds.speed")
    assert err.line == line and f"(line {line})" in err.message


def test_unquoted_yaml_boolean_region_name(tmp_path):
    text = (EMBEDDED_DIR / f"{QUAD}.yaml").read_text().replace("  A: {polygon", "  on: {polygon", 1)
    err = _text_error(tmp_path, text)
    assert err.key == "regions.True" and "quote the name" in err.message


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path / "nope.yaml")
    assert info.value.key == "<file>" and "no such file" in info.value.message


def test_scenario_error_pickles_and_puts_the_line_on_the_first_line():
    import pickle

    err = ScenarioError("f.yaml", "spec", "syntax error at column 3: bad\n    F (\n      ^", line=7)
    assert err.message.splitlines()[0] == "syntax error at column 3: bad (line 7)"
    again = pickle.loads(pickle.dumps(err))
    assert (again.path, again.key, again.message, again.line) == (err.path, err.key, err.message, 7)
    assert str(again) == str(err)
