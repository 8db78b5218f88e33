"""Hostile input files (the file side): every malformed scenario, MTL spec,
mission file (.plan, QGC WPL) and serve configuration is refused with the documented error
type (in-process) or exit 2 (the CLI), with one message naming the file, the key path (or
line / column) and what is wrong; never a traceback, another exit code, a hang, or an
accepted file that the planner then cannot handle.

The mutants come from tests/malformed_rig.py (hypothesis strategies over the project's real
files). The default run is sized to stay within about a minute and a half on a loaded
two-core machine; ``-m slow`` runs the same properties on twice as many cases. Each test
prints its figures (cases run, refused, accepted); run with ``-s`` to see them.
"""

from __future__ import annotations

import argparse
import collections
import os
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from encoders.encoding.problem import EncodingError
from encoders.mtl import MTLError, MTLSyntaxError, atoms, parse, to_nnf
from encoders.mtl.parser import MAX_DEPTH
from encoders.mtl.syntax import KEYWORDS, NAME_RE
from mission_server.commands.common import InputError
from mission_server.commands.config_check import check_config_file
from mission_server.missions.files import load_mission_file
from mission_server.missions.items import ItemError, MissionType, validate_plan
from mission_server.missions.spec_settings import MissionSpecError, parse_mission_config
from mission_server.missions.translation import mission_to_scenario
from mission_server.planning.planner import PlanSettings, encode_scenario, plan_scenario
from mission_server.planning.scenario import ScenarioError, load_scenario, read_yaml
from tests import malformed_rig as rig
from tests.loopback import free_udp_port

#: (default, slow) numbers of hypothesis examples per property.
SCALE = {"default": 1, "slow": 2}
CLI_SCALE = {"default": 1, "slow": 2}  # a process costs about a second
RUNS = [pytest.param("default", id="default"),
        pytest.param("slow", id="slow", marks=[pytest.mark.slow, pytest.mark.skipif(
            not os.environ.get("MTL_FUZZ_MORE"), reason="the bigger sample: MTL_FUZZ_MORE=1 (CI time budget)")])]

#: A loaded machine is slow; a hostile file must still be dealt with in bounded time.
BOUND_S = 30.0


def _settings(n: int, run: str) -> settings:
    return settings(max_examples=n * SCALE[run], deadline=None, database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])


def _figures(title: str, stats: collections.Counter) -> None:
    parts = ", ".join(f"{k} {v}" for k, v in sorted(stats.items()))
    print(f"\n[malformed inputs] {title}: {parts}")


def _timed(fn, *args, **kwargs):
    t0 = time.monotonic()
    try:
        return fn(*args, **kwargs), None, time.monotonic() - t0
    except Exception as e:  # noqa: BLE001 - the properties judge the type
        return None, e, time.monotonic() - t0


def _check_accepted_scenario(sc, stats: collections.Counter) -> None:
    """An accepted scenario must encode (or be refused by the encoder with EncodingError,
    which the CLI reports as bad input), at a short horizon so that the check stays fast."""
    horizon = min(sc.horizon, 12)
    try:
        enc = encode_scenario(sc, PlanSettings(), horizon=horizon)
    except EncodingError as e:
        stats["accepted, encoder refused"] += 1
        assert str(e).strip()
        return
    assert enc.model.summary()["binaries"] >= 0
    stats["accepted, encoded"] += 1


# ----------------------------------------------------------------------------- the real files


def test_the_real_files_are_accepted(tmp_path):
    """The mutations start from files that are valid: each loads, encodes and passes the checks."""
    assert rig.SCENARIO_FILES, "no scenarios found"
    for path in rig.SCENARIO_FILES:
        sc = load_scenario(path)
        _check_accepted_scenario(sc, collections.Counter())
    mf = load_mission_file(rig.PLAN_FILE)
    assert len(mf.mission) == 5 and mf.fence and mf.rally and mf.moving_obstacles
    wpl = load_mission_file(rig.WPL_FILE, rig.FENCE_FILE)
    assert len(wpl.mission) == 5 and len(wpl.fence) == len(mf.fence)
    cfg = tmp_path / "serve.yaml"
    cfg.write_text(rig.dump_yaml(rig.GOOD_CONFIG))
    check_config_file("serve", str(cfg), argparse.Namespace())
    check_config_file("plan-mission", str(cfg), argparse.Namespace())


# ----------------------------------------------------------------------------- scenarios


@pytest.mark.slow
@pytest.mark.parametrize("run", RUNS)
def test_scenario_mutants_are_refused_clearly_or_encode(tmp_path, run):
    stats: collections.Counter = collections.Counter()
    path = tmp_path / "mutant.yaml"

    @_settings(300, run)
    @given(rig.scenario_mutants())
    def one(m: rig.Mutant) -> None:
        m.write(path)
        sc, err, took = _timed(load_scenario, path)
        stats["cases"] += 1
        assert took < BOUND_S, f"{took:.1f} s for: {m.what}"
        if err is None:
            stats["accepted"] += 1
            _check_accepted_scenario(sc, stats)
        else:
            stats["refused"] += 1
            rig.check_scenario_error(err, path)

    one()
    _figures(f"scenario mutants ({run})", stats)
    assert stats["refused"] > stats["cases"] // 2  # the mutations do break most files


@pytest.mark.parametrize("name,raw", rig.hostile_yaml_documents(), ids=[n for n, _ in rig.hostile_yaml_documents()])
def test_hostile_yaml_documents(tmp_path, name, raw):
    """Text-level attacks (bombs, recursion, deep nesting, bad bytes): a ScenarioError naming
    the file with the line (and column) where it could, quickly, as scenario and as config."""
    path = tmp_path / "hostile.yaml"
    path.write_bytes(raw)
    _, err, took = _timed(load_scenario, path)
    assert took < BOUND_S, f"{name}: {took:.1f} s"
    assert err is not None, f"{name} was accepted"
    rig.check_scenario_error(err, path)
    _, cerr, took = _timed(check_config_file, "serve", str(path), argparse.Namespace())
    assert took < BOUND_S, f"{name} (config): {took:.1f} s"
    if cerr is not None:
        assert isinstance(cerr, (ScenarioError, InputError)), f"{type(cerr).__name__}: {cerr}"
        assert str(cerr).startswith(f"{path}: "), str(cerr)
        assert "\n" not in str(cerr)
    else:  # an empty document, or a mapping whose keys serve does not use (a warning)
        data, _ = read_yaml(path)
        assert data is None or isinstance(data, dict), name


def test_the_limits_are_reported_by_name(tmp_path):
    """The numeric and size limits of scenario.py, one by one, with what the message says."""
    import copy

    base = rig.BASES["ws1-quadrotor-phi1"]
    cases = [
        (("horizon",), 10 ** 30, "horizon", "largest horizon"),
        (("dt",), 1e-300, "dt", "supported range"),
        (("cost",), {"input_l1": 1e308}, "cost.input_l1", "scale the weights"),
        (("regions", "M1", "velocity"), [1e300, 0], "regions.M1.velocity", "m/s"),
        (("regions", "A", "polygon"), [[0, 0], [1e300, 0], [0, 1e300]], "regions.A.polygon[1]", "local metres"),
        (("regions", "A", "polygon"), rig._star(66), "regions.A.polygon", "at most 64"),
        (("regions", "A", "polygon"), rig._circle(1001), "regions.A.polygon", "more than 1000"),
        (("workspace", "polygon"), [[0, 0], [10, 0], [10, 10], [5, 2], [0, 10]], "workspace.polygon", "convex"),
        (("spec",), "F[0,1e300] A", "spec", "write inf"),
        (("spec",), "(" * 150 + "A" + ")" * 150, "spec", f"more than {MAX_DEPTH} levels"),
        (("vehicle", "mass"), 1e-308, "vehicle", "cannot be built"),
        (("vehicle", "mass"), 1e-8, "vehicle", "more than 1e+06"),
    ]
    for where, value, key, words in cases:
        data = copy.deepcopy(base)
        rig.put(data, where, value)
        path = tmp_path / "limit.yaml"
        path.write_text(rig.dump_yaml(data))
        with pytest.raises(ScenarioError) as info:
            load_scenario(path)
        rig.check_scenario_error(info.value, path)
        assert info.value.key == key and words in str(info.value), str(info.value)


def test_unusable_file_names_are_scenario_errors():
    from mission_server.planning.scenario import resolve_scenario

    for name in ("a\x00b.yaml", "x" * 5000, "/nonexistent/dir/s.yaml", "/"):
        with pytest.raises(ScenarioError) as info:
            load_scenario(resolve_scenario(name))
        assert info.value.key == "<file>" and str(info.value).startswith(f"{name}: <file>: ")


# ----------------------------------------------------------------------------- MTL


@pytest.mark.parametrize("run", RUNS)
def test_spec_texts_parse_or_name_the_column(run):
    """Random strings, token sequences, deep nesting and bad intervals: a Formula that prints
    back to itself and survives NNF, or an MTLSyntaxError / MTLError with a column inside the text."""
    stats: collections.Counter = collections.Counter()

    @_settings(1500, run)
    @given(rig.specs)
    def one(text: str) -> None:
        f, err, took = _timed(parse, text)
        stats["cases"] += 1
        assert took < BOUND_S
        if err is None:
            stats["parsed"] += 1
            assert parse(str(f)) == f
            to_nnf(f)
            assert all(NAME_RE.match(a) and a not in KEYWORDS for a in atoms(f))
        else:
            stats["refused"] += 1
            assert isinstance(err, MTLError), f"{type(err).__name__}: {err}"
            if isinstance(err, MTLSyntaxError):
                assert 1 <= err.column <= len(text) + 1 and err.message.strip()
                assert str(err).splitlines()[-1].strip() == "^"

    one()
    _figures(f"MTL spec texts ({run})", stats)
    assert stats["refused"] and stats["parsed"]


def test_nesting_limit_is_exact_and_deep_formulas_pass_every_stage(tmp_path):
    """MAX_DEPTH levels parse and go through NNF, printing and a whole scenario encoding;
    one more is refused at the column that crosses the limit."""
    ok = "!" * MAX_DEPTH + "A"
    assert str(to_nnf(parse(ok))) == "A"
    with pytest.raises(MTLSyntaxError) as info:
        parse("!" * (MAX_DEPTH + 1) + "A")
    assert info.value.column == MAX_DEPTH + 1 and "nested too deeply" in info.value.message
    chain = " & ".join(["A"] * 20000)  # long flat chains: n-ary and linear
    t0 = time.monotonic()
    assert len(parse(chain).args) == 20000
    assert time.monotonic() - t0 < BOUND_S
    import copy

    data = copy.deepcopy(rig.BASES["ws1-double_integrator-phi1"])
    data["spec"] = "G " * 40 + "F " * 40 + "!" * 18 + "(A | B)"  # 100 levels: ( and | count one each
    data["horizon"] = 8
    path = tmp_path / "deep.yaml"
    path.write_text(rig.dump_yaml(data))
    _check_accepted_scenario(load_scenario(path), collections.Counter())


# ----------------------------------------------------------------------------- mission files


def _mission_pipeline(path: Path, stats: collections.Counter, fence: Path | None = None) -> None:
    """load_mission_file, then what plan-mission does with an accepted file: the protocol's
    checks, the scenario, its encoding. Only the documented error types may come out."""
    mf, err, took = _timed(load_mission_file, path, fence)
    stats["cases"] += 1
    assert took < BOUND_S
    if err is not None:
        stats["refused by the loader"] += 1
        rig.check_mission_error(err, fence if fence is not None and str(err).startswith(str(fence)) else path)
        return
    try:
        for mt in MissionType:
            validate_plan(mf.items(mt), mt)
    except ItemError as e:
        stats["refused by validate_plan"] += 1
        assert str(e).startswith("item ") or "item" in str(e), str(e)
        return
    home = mf.home or (47.397742, 8.545594, 488.0)
    try:
        sc = mission_to_scenario(mf.mission, mf.fence, mf.rally, home, None, mf.moving_obstacles, name="m")
    except MissionSpecError as e:
        stats["refused by mission_to_scenario"] += 1
        assert str(e).strip() and "\n" not in str(e).strip()
        return
    stats["accepted"] += 1
    _check_accepted_scenario(sc, stats)


@pytest.mark.parametrize("run", RUNS)
def test_plan_file_mutants(tmp_path, run):
    stats: collections.Counter = collections.Counter()
    path = tmp_path / "mutant.plan"

    @_settings(150, run)
    @given(rig.plan_mutants())
    def one(m: rig.Mutant) -> None:
        m.write(path)
        _mission_pipeline(path, stats)

    one()
    _figures(f".plan mutants ({run})", stats)
    assert stats["refused by the loader"] > 0


@pytest.mark.parametrize("run", RUNS)
def test_wpl_mutants(tmp_path, run):
    stats: collections.Counter = collections.Counter()
    tmp = tmp_path
    mission, fence = tmp / "mutant.waypoints", tmp / "mutant.fence.waypoints"
    good_fence = tmp / "good.fence.waypoints"
    good_fence.write_text(rig.BASE_FENCE)

    @_settings(150, run)
    @given(rig.wpl_mutants(), rig.wpl_mutants(rig.BASE_FENCE), st.booleans())
    def one(m: rig.Mutant, f: rig.Mutant, damage_fence: bool) -> None:
        if damage_fence:
            mission.write_text(rig.BASE_WPL)
            f.write(fence)
            _mission_pipeline(mission, stats, fence)
        else:
            m.write(mission)
            _mission_pipeline(mission, stats, good_fence)

    one()
    _figures(f"QGC WPL mutants ({run})", stats)
    assert stats["refused by the loader"] > 0


def test_hostile_mission_documents(tmp_path):
    """Text-level attacks on the mission readers (JSON bombs are not a thing; deep nesting,
    duplicate keys, huge integers and bad bytes are)."""
    good = rig.PLAN_FILE.read_bytes()
    cases = {
        "deep JSON": b'{"fileType": "Plan", "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
        "deep JSON objects": b'{"a":' * 50_000 + b"1" + b"}" * 50_000,
        "duplicate key": b'{"fileType": "Plan", "mission": {}, "mission": {"items": []}}',
        "huge integer": good.replace(b'"command": 16', b'"command": ' + b"9" * 5000, 1),
        "NaN literal lat": good.replace(b"47.3978117", b"NaN", 1),
        "non-UTF-8": good[:40] + b"\xff" + good[40:],
        "UTF-16": good.decode().encode("utf-16"),
        "truncated": good[: len(good) // 2],
        "not JSON": b"{ mission: items }",
        "a JSON list": b"[1, 2, 3]",
        "WPL bad header": b"QGC WPL 999\n",
        "WPL protobuf": b"QGC WPL PB 110\n",
        "WPL binary": b"QGC WPL 110\n" + bytes(range(256)),
        "WPL NUL": b"QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47\t8\t1\x00\t1\n",
    }
    for name, raw in cases.items():
        path = tmp_path / "hostile.plan"
        path.write_bytes(raw)
        _, err, took = _timed(load_mission_file, path)
        assert took < BOUND_S, name
        assert err is not None, f"{name} accepted"
        rig.check_mission_error(err, path)


# ----------------------------------------------------------------------------- configuration


@pytest.mark.parametrize("run", RUNS)
def test_config_mutants(tmp_path, run):
    """The serve configuration: the CLI's check (before any link opens) accepts or names the
    file, the key and the line; whatever it accepts, the settings classes accept too."""
    stats: collections.Counter = collections.Counter()
    path = tmp_path / "serve.yaml"

    @_settings(200, run)
    @given(rig.config_mutants())
    def one(m: rig.Mutant) -> None:
        m.write(path)
        _, err, took = _timed(check_config_file, "serve", str(path), argparse.Namespace())
        stats["cases"] += 1
        assert took < BOUND_S
        if err is None:
            stats["accepted"] += 1
            from mission_server.flight.settings import ManagerSettings
            from mission_server.mavlink.server_config import ServerConfig

            data, _ = read_yaml(path)
            ServerConfig.from_mapping(data or {}, str(path))
            ManagerSettings.from_config(data or {}, str(path))
            parse_mission_config(data, str(path))
            return
        stats["refused"] += 1
        assert isinstance(err, (ScenarioError, InputError)), f"{type(err).__name__}: {err} ({m.what})"
        text = str(err)
        assert text.startswith(f"{path}: ") and "\n" not in text, text
        key = text[len(f"{path}: "):].split(": ", 1)[0]
        assert key and " " not in key.strip("<>"), text  # a key path, <file>, <yaml> or <document>

    one()
    _figures(f"serve configuration mutants ({run})", stats)
    assert stats["refused"] > 0 and stats["accepted"] > 0


# ----------------------------------------------------------------------------- accepted ones fly


@pytest.mark.parametrize("run", RUNS)
def test_accepted_scenario_mutants_plan_without_crashing(tmp_path, run):
    """Mutants that only change numbers (within the limits or just past them): if accepted, the
    planner runs to a status without an exception, and any plan it returns is verified."""
    stats: collections.Counter = collections.Counter()
    path = tmp_path / "mutant.yaml"
    numbers = st.sampled_from([0.0, 1e-9, 1e5, 9e5, 2e6, -9e5, 0.25, 3.0, 1e-4, 5e3, 2e4])

    @_settings(4, run)
    @given(st.sampled_from(["ws1-double_integrator-phi1", "ws1-quadrotor-phi1"]),
           st.sampled_from(["cost", "velocity", "bounds", "dt", "obstacle"]), numbers)
    def one(name: str, what: str, v: float) -> None:
        import copy

        data = copy.deepcopy(rig.BASES[name])
        data["spec"] = "F G[0,1] O2 & G !(O1 | M1)"  # a short mission: plans within the horizon
        data["horizon"] = 16
        if what == "cost":
            data["cost"] = {"input_l1": abs(v)}
        elif what == "velocity":
            data["regions"]["M1"]["velocity"] = [v / 2, -v / 2]
        elif what == "bounds":
            data["vehicle"]["bounds"]["velocity"] = abs(v)
        elif what == "dt":
            data["dt"] = abs(v)
            data["spec"] = "F O2 & G !(O1 | M1)"
        else:
            data["regions"]["O1"]["polygon"] = [[3.5, 3.5], [3.5 + abs(v), 3.5], [3.5 + abs(v), 3.5 + abs(v)],
                                                [3.5, 3.5 + abs(v)]]
        path.write_text(rig.dump_yaml(data))
        sc, err, _ = _timed(load_scenario, path)
        stats["cases"] += 1
        if err is not None:
            stats["refused"] += 1
            rig.check_scenario_error(err, path)
            return
        result = plan_scenario(sc, PlanSettings(backend="highs", time_limit=5.0, threads=1))
        stats[f"planned: {result.status}"] += 1
        assert result.status in ("optimal", "feasible", "infeasible", "unknown")
        if result.has_plan:
            assert result.verified, result.verification.problems

    one()
    _figures(f"accepted mutants planned ({run})", stats)
    assert stats["cases"] == stats["refused"] + sum(v for k, v in stats.items() if k.startswith("planned"))


# ----------------------------------------------------------------------------- the CLI


def _serve_args(config: Path) -> list[str]:
    return ["serve", "--config", str(config), "--duration", "0.5", "--state-dir", "none", "--tlog", "none",
            "--vehicle", f"udpout:127.0.0.1:{free_udp_port()}", "--gcs", f"udpin:127.0.0.1:{free_udp_port()}"]


def _cli_cases(tmp: Path, run: str) -> list[tuple[str, list[str], Path]]:
    """(label, argv, the file the message must name): fixed attacks plus mutants that the
    in-process loaders refuse, for the three commands that read files."""
    import random

    rnd = random.Random(6)
    cases: list[tuple[str, list[str], Path]] = []
    hostile = dict(rig.hostile_yaml_documents())
    n_random = 3 * CLI_SCALE[run]

    def add(label: str, raw: bytes, suffix: str, command: str) -> None:
        path = tmp / f"{len(cases):03d}-{command}{suffix}"
        path.write_bytes(raw)
        if command == "plan":
            argv = ["plan", str(path), "--backend", "highs", "--time-limit", "5", "--quiet"]
        elif command == "plan-mission":
            argv = ["plan-mission", str(path), "--backend", "highs", "--time-limit", "5", "--quiet"]
        else:
            argv = _serve_args(path)
        cases.append((f"{command}: {label}", argv, path))

    for label in ("billion laughs", "deep flow lists", "non-UTF-8"):
        add(label, hostile[label], ".yaml", "plan")
    add("deep JSON", b'{"fileType": "Plan", "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", ".plan",
        "plan-mission")
    add("bad WPL field", rig.BASE_WPL.replace("47.39781170", "1e305", 1).encode(), ".waypoints", "plan-mission")
    add("non-UTF-8", b"server:\n  max_items: \xff\n", ".yaml", "serve")
    add("bad setting", b"mission_manager:\n  gap: 7\n", ".yaml", "serve")

    def refused_mutants(strategy, loader, suffix: str, command: str, count: int) -> None:
        found = 0
        for _ in range(200):
            if found == count:
                break
            m = strategy.example()
            path = tmp / "probe"
            m.write(path)
            try:
                loader(path)
            except Exception:  # noqa: BLE001 - only refused ones go to the CLI
                add(m.what[:50], m.data, suffix, command)
                found += 1
        assert found == count

    refused_mutants(rig.scenario_mutants(), load_scenario, ".yaml", "plan", n_random)
    refused_mutants(rig.plan_mutants(), load_mission_file, ".plan", "plan-mission", n_random)
    refused_mutants(rig.config_mutants(), lambda p: check_config_file("serve", str(p), argparse.Namespace()),
                    ".yaml", "serve", n_random)
    rnd.shuffle(cases)
    return cases


@pytest.mark.slow
@pytest.mark.parametrize("run", RUNS[:1])  # the processes cost ~1 s each: the default sample only
def test_cli_exits_2_with_one_message(tmp_path, run):
    """``python -m mission_server plan | plan-mission | serve --config`` on refused files, as
    processes: exit 2, one ``error: FILE: ...`` line, no traceback, bounded in time."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # hypothesis: .example() outside a test is for exploration
        cases = _cli_cases(tmp_path, run)
    from concurrent.futures import ThreadPoolExecutor

    # two processes at a time (each is one busy core for about a second, mostly imports)
    with ThreadPoolExecutor(max_workers=2) as pool:
        runs = list(pool.map(lambda case: rig.run_cli(case[1], tmp_path, timeout=120), cases))
    took = []
    for (_label, _argv, path), (proc, seconds) in zip(cases, runs):
        took.append(seconds)
        rig.check_cli_refusal(proc, path)
    print(f"\n[malformed inputs] CLI ({run}): {len(cases)} refused files, exit 2 each, "
          f"{min(took):.1f}-{max(took):.1f} s per process")


def test_cli_serve_accepts_the_good_config_and_stops(tmp_path):
    """The quick-exit path the refusals are compared with: a valid configuration serves for
    --duration and exits 0; the state stays in the test's directory."""
    cfg = tmp_path / "serve.yaml"
    cfg.write_text(rig.dump_yaml(rig.GOOD_CONFIG))
    proc, _ = rig.run_cli(_serve_args(cfg), tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "error:" not in proc.stderr


def test_cli_names_unused_top_level_config_keys(tmp_path):
    cfg = tmp_path / "serve.yaml"
    cfg.write_text("mision_manager:\n  gap: 0.1\n")  # a typo of mission_manager
    proc, _ = rig.run_cli(_serve_args(cfg), tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"warning: {cfg}: top-level key(s) mision_manager not used by serve" in proc.stderr


def test_cli_plan_reports_a_spec_error_with_a_caret(tmp_path):
    import copy

    data = copy.deepcopy(rig.BASES["ws1-quadrotor-phi1"])
    data["spec"] = "F G[0,2] A & (B | C"
    path = tmp_path / "bad-spec.yaml"
    path.write_text(rig.dump_yaml(data))
    proc, _ = rig.run_cli(["plan", str(path), "--quiet"], tmp_path)
    rig.check_cli_refusal(proc, path)
    lines = proc.stderr.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("error: "))
    assert lines[at].startswith(f"error: {path}: spec: syntax error at column 20: ")
    assert lines[at + 1] == "    F G[0,2] A & (B | C"
    assert lines[at + 2] == " " * (4 + 19) + "^"  # under column 20: the end of the formula
