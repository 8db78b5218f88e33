"""Tests of ``python -m mission_server`` (mission_server/commands/cli.py, bench.py), run as a user would:
in a subprocess, checking exit codes, stdout, stderr and the files written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_planner import FORMAT_KEYS, TINY_YAML, proven_min_horizon

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "mission_server", *args], cwd=cwd or ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


@pytest.fixture
def tiny_file(tmp_path) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY_YAML)
    return p


def test_plan_writes_the_plan_file_and_the_plot(tiny_file, tmp_path):
    out, png = tmp_path / "out" / "plan.json", tmp_path / "plan.png"
    r = run("plan", str(tiny_file), "--backend", "highs", "--time-limit", "30",
            "--out", str(out), "--plot", str(png))
    assert r.returncode == 0, r.stderr
    plan = json.loads(out.read_text())
    assert FORMAT_KEYS <= set(plan)
    assert plan["verified"] is True and plan["status"] == "optimal"
    assert len(plan["positions"]) == 11 and len(plan["inputs"]) == 10
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    # the human summary
    for word in ("tiny-double_integrator", "binaries", "optimal", "objective", "verified", "yes",
                 str(out), str(png)):
        assert word in r.stdout, word
    assert "MILP" in r.stderr  # progress goes to stderr
    assert "Traceback" not in r.stderr


def test_plan_quiet_prints_no_progress(tiny_file):
    r = run("plan", str(tiny_file), "--backend", "highs", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "MILP" not in r.stderr and "[highs]" not in r.stderr
    assert "verified" in r.stdout


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda t: t.replace('spec: "F G[0,1] A & G !O"\n', ""), "spec"),
        (lambda t: t.replace("G !O", "G !Q"), "spec"),
        (lambda t: t.replace("dt: 0.5", "dt: -1"), "dt"),
        (lambda t: t.replace("G[0,1] A", "G[0,0.3] A"), "spec"),
        (lambda t: t.replace("velocity: 2.0", "speed: 2.0"), "vehicle.bounds"),
        (lambda t: t.replace("[[3.5, 3.5], [4.5, 3.5], [4.5, 4.5], [3.5, 4.5]]",
                             "[[3.5, 3.5], [4.5, 4.5], [4.5, 3.5], [3.5, 4.5]]"), "regions.A.polygon"),
    ],
)
def test_bad_scenario_exits_2_naming_file_and_key(tmp_path, edit, key):
    bad = tmp_path / "bad.yaml"
    bad.write_text(edit(TINY_YAML))
    r = run("plan", str(bad))
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert str(bad) in r.stderr and key in r.stderr
    assert "Traceback" not in r.stderr


def test_missing_scenario_and_bad_arguments_exit_2(tiny_file):
    r = run("plan", "no-such-scenario")
    assert r.returncode == 2 and "no-such-scenario" in r.stderr and "ws1-quadrotor-phi1" in r.stderr
    r = run("plan", str(tiny_file), "--backend", "gurobi")
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = run("plan", str(tiny_file), "--time-limit", "-3")
    assert r.returncode == 2 and "positive" in r.stderr
    r = run("plan", str(tiny_file), "--horizon", "5", "--find-horizon")
    assert r.returncode == 2
    r = run()
    assert r.returncode == 2 and "plan" in r.stderr
    for res in (r,):
        assert "Traceback" not in res.stderr


def test_infeasible_exits_3(tiny_file, tmp_path):
    out = tmp_path / "plan.json"
    r = run("plan", str(tiny_file), "--horizon", "3", "--out", str(out))
    assert r.returncode == 3, (r.stdout, r.stderr)
    assert "infeasible" in r.stdout
    plan = json.loads(out.read_text())
    assert plan["status"] == "infeasible" and plan["verified"] is False and "positions" not in plan


def test_no_plan_within_the_time_limit_exits_4(tmp_path):
    out = tmp_path / "plan.json"
    r = run("plan", "ws1-quadrotor-phi1", "--time-limit", "0.01", "--out", str(out))
    assert r.returncode == 4, (r.stdout, r.stderr)
    assert "no plan within the time limit" in r.stdout
    assert json.loads(out.read_text())["status"] == "unknown"


def test_find_horizon(tiny_file, tmp_path):
    smallest = proven_min_horizon()  # proven on the paper's encoding (tests/test_planner.py)
    out = tmp_path / "plan.json"
    r = run("plan", str(tiny_file), "--find-horizon", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"N = {smallest} " in r.stdout and "the smallest" in r.stdout
    assert "probe" in r.stderr
    assert "SCIPcatchEvent" not in r.stderr  # OR-Tools' harmless gSCIP message is filtered out
    plan = json.loads(out.read_text())
    assert plan["horizon"] == smallest and len(plan["positions"]) == smallest + 1
    assert plan["verified"] is True


def test_help_lists_the_commands():
    r = run("--help")
    assert r.returncode == 0
    assert "plan" in r.stdout and "bench" in r.stdout
    for command in ("serve", "demo", "simulate", "plan-mission"):
        assert command in r.stdout, command


@pytest.mark.slow
def test_bench_on_the_tiny_scenario(tiny_file, tmp_path):
    js = tmp_path / "bench.json"
    r = run("bench", "--scenarios", str(tiny_file), "ws1-quadrotor-phi1", "--backends", "highs",
            "--time-limit", "0.5", "--json", str(js), timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("|")]
    assert "first verified plan" in lines[0] and "paper s" in lines[0]
    tiny_row = next(ln for ln in lines if ln.startswith("| tiny-double_integrator | highs"))
    assert "| optimal |" in tiny_row
    ws1_row = next(ln for ln in lines if ln.startswith("| ws1-quadrotor-phi1 | highs"))
    assert "| 20.80 |" in ws1_row  # the seed paper's time beside ours
    data = json.loads(js.read_text())
    cells = {c["scenario"]: c for c in data["results"]}
    t = cells["tiny-double_integrator"]
    assert t["first_verified"] is True and t["verified"] is True and t["optimum_s"] is not None
    assert t["binaries"] > 0 and t["build_time_s"] > 0
    assert cells["ws1-quadrotor-phi1"]["paper_s"] == 20.8
    assert data["settings"]["time_limit"] == 0.5


def test_bench_rejects_bad_input(tmp_path):
    r = run("bench", "--backends", "scip,gurobi")
    assert r.returncode == 2 and "gurobi" in r.stderr
    r = run("bench", "--scenarios", str(tmp_path / "none.yaml"))
    assert r.returncode == 2 and "none.yaml" in r.stderr and "Traceback" not in r.stderr
