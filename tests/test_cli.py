"""The command line: exit codes, one-sentence errors, JSON outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from core import airfield
from planner.primitives import build_library
from planner.rules import load_rules
from planner.stl import rtamt_robustness


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=300)


def _write_csv(path: Path, trace: np.ndarray) -> None:
    rows = ["t,x,y,alt"] + [f"{i},{float(x)!r},{float(y)!r},{float(z)!r}" for i, (x, y, z) in enumerate(trace[:, :3])]
    path.write_text("\n".join(rows) + "\n")


def _flown_trace(n_prims: int = 4) -> np.ndarray:
    lib = build_library()
    trace = [airfield.start_state("SW")[None, :]]
    for k in range(n_prims):
        trace.append(lib.rollout_one(trace[-1][-1], [0, 3, 4, 16][k % 4]))
    return np.concatenate(trace)


def test_rules_eval_formula_agrees_with_rtamt(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trace = _flown_trace()
    csv = tmp_path / "t.csv"
    _write_csv(csv, trace)
    formula = "eventually(downwind_26 or (alt > 700 and y < -2000)) and always(agl > 10)"
    assert main(["rules", "eval", "--trace", str(csv), "--formula", formula, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)  # stdout is the JSON object alone; the table goes to stderr
    from planner.traces import states_from_positions

    rs = load_rules()
    states = states_from_positions(trace[:, :3])
    sig = rs.signals(states, ["downwind_26", "alt", "y", "agl"])
    expected = rtamt_robustness(formula, sig)
    assert out["robustness"] == pytest.approx(expected, abs=1e-6)
    assert out["satisfied"] == (expected > 0)


def test_rules_eval_trajair_scene_with_id(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trace = _flown_trace()
    lines = []
    for i, (x, y, z) in enumerate(trace[:, :3]):
        lines.append(f"{i} 7 {x / 1000:.6f} {y / 1000:.6f} {z / 1000:.6f} 1.5 -0.5")
        lines.append(f"{i} 9 0.0 {0.01 * i:.6f} 0.6 1.5 -0.5")
    scene = tmp_path / "scene.txt"
    scene.write_text("\n".join(lines) + "\n")
    assert main(["rules", "eval", "--trace", str(scene), "--rule", "landing", "--id", "7", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)  # stdout is the JSON object alone; the table goes to stderr
    assert out["samples"] == trace.shape[0] and out["robustness"] < 0  # no pattern flown
    assert main(["rules", "eval", "--trace", str(scene), "--rule", "landing"]) == 2
    assert "choose one with --id" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["rules", "eval", "--trace", "missing.csv", "--formula", "x > 0"], "missing.csv: no such file"),
        (["rules", "eval", "--trace", "{csv}", "--formula", "eventually(x > 0"], "column 17: missing"),
        (["rules", "eval", "--trace", "{csv}", "--formula", "once(x > 0)"], "operator 'once' is not supported"),
        (["rules", "eval", "--trace", "{csv}", "--rule", "nope"], "no rule named 'nope'"),
        (["rules", "check", "{bad}"], "bad.toml, region 'r': unknown bound 'z_m'"),
        (["fly", "--start", "Q"], "unknown start 'Q'"),
        (["fly", "--policy", "sorcery"], "unknown policy 'sorcery'"),
        (["fly", "--log", "{csv}/f.mcap"], "cannot write the flight log"),
        (["train", "--algo", "bc", "--out", "{csv}/b.pt"], "cannot write the checkpoint"),
        (["rules", "eval", "--trace", "{dir}", "--formula", "x > 0"], "not a file"),
        (["rules", "eval", "--trace", "{badcsv}", "--formula", "x > 0"], "needs the header t,x,y,alt"),
    ],
)
def test_user_errors_exit_2_with_one_sentence(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              args: list[str], message: str) -> None:
    csv = tmp_path / "t.csv"
    _write_csv(csv, _flown_trace(1))
    bad = tmp_path / "bad.toml"
    bad.write_text("[regions.r]\nz_m = [0, 1]\n[rules.a]\nformula = 'r'\n")
    badcsv = tmp_path / "b.csv"
    badcsv.write_text("t,x,y\n0,1,2\n")
    args = [a.replace("{csv}", str(csv)).replace("{bad}", str(bad)).replace("{dir}", str(tmp_path))
            .replace("{badcsv}", str(badcsv)) for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err


def test_bad_csv_row_names_the_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "t.csv"
    csv.write_text("t,x,y,alt\n0,1,2,600\n1,1,x,600\n")
    assert main(["rules", "eval", "--trace", str(csv), "--formula", "x > 0"]) == 2
    assert "t.csv, line 3: a field is not a number" in capsys.readouterr().err


@pytest.mark.slow
def test_usage_errors_exit_2() -> None:
    assert _run("fly", "--simulations", "0").returncode == 2
    assert _run("evaluate", "--episodes", "-1").returncode == 2


@pytest.mark.slow
def test_fly_json_last_line_and_exit_code(tmp_path: Path) -> None:
    log = tmp_path / "f.mcap"
    # speed-up 10, as the other timed flights: at 20 a busy 2-core machine let a flight end 2.2 s short of this
    # window (seen twice in a full CI run, never alone)
    proc = _run("fly", "--json", "--start", "SW", "--goal", "R26", "--simulations", "80", "--max-steps", "2",
                "--speedup", "10", "--log", str(log))
    assert proc.returncode == 1  # did not reach the goal in 2 decisions
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["result"] == "timeout" and out["steps"] == 2 and out["start"] == "SW" and out["goal"] == "R26"
    # two 20 s primitives from boundary 0, plus the simulated time that passed before it while decision 0 was
    # planned and the vehicle switched to GUIDED (the flown history starts at the first sample)
    from logs.reader import read_flight

    flight = read_flight(log)
    t0 = flight.payloads("/vehicle/state")[0]["sim_time_s"]
    boundary0 = flight.payloads("/planner/decision")[0]["sim_time_s"]
    assert out["sim_time_s"] >= 40.0
    # (the history is 1 Hz from the first sample and ends at the last whole second: up to 2 s short)
    assert boundary0 - t0 + 38.0 <= out["sim_time_s"] <= boundary0 - t0 + 40.5
    assert out["satisfied"] is False and isinstance(out["robustness"], float) and out["log"] == str(log)
    assert log.stat().st_size > 0


def test_evaluate_json_shape(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--cells", "SW->R26,R08->N", "--episodes", "2", "--workers", "1", "--simulations",
                 "30", "--max-steps", "3", "--policy", "heuristic", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)  # stdout is the JSON object alone; the table goes to stderr
    cells = out["cells"]
    assert [(c["scenario"], c["stl"]) for c in cells] == [("SW->R26", False), ("R08->N", False), ("SW->R26", True),
                                                          ("R08->N", True)]
    for c in cells:
        assert c["episodes"] == 2 and 0 <= c["success_rate"] <= 1 and 0 <= c["stl_score"] <= 1
        assert c["planner"] in ("heuristic+MCTS", "heuristic+MCTS+STL") and c["policy"] == "heuristic"
        assert "mean_robustness" in c
    totals = out["totals"]
    assert [(t["planner"], t["episodes"]) for t in totals] == [("heuristic+MCTS", 4), ("heuristic+MCTS+STL", 4)]
    for t in totals:
        mine = [c for c in cells if c["stl"] == t["stl"]]
        assert t["success_rate"] == pytest.approx(sum(c["success_rate"] for c in mine) / len(mine))


@pytest.mark.slow
def test_bench_quick_json_keys() -> None:
    proc = _run("bench", "--quick", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("mcts_simulations_per_s", "mcts_simulations_per_s_by_policy", "stl_children_us",
                "rtamt_children_us", "stl_speedup_vs_rtamt"):
        assert key in out
    assert out["mcts_simulations_per_s"] > 0 and out["stl_max_abs_diff_vs_rtamt"] < 1e-9


@pytest.mark.slow
def test_fly_lands_on_the_runway_into_the_metars_wind(tmp_path: Path) -> None:
    proc = _run("fly", "--json", "--start", "SW", "--goal", "R", "--metar",
                "KBTP 151953Z 07012G18KT 10SM CLR 05/M03 A3012", "--simulations", "30", "--max-steps", "1",
                "--policy", "heuristic", "--speedup", "20", "--log", str(tmp_path / "f.mcap"))
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (out["goal"], out["runway"]) == ("R08", "R08"), proc.stderr[-2000:]
    assert "runway in use: R08 (12 kt of headwind on it in 12 kt from 070" in proc.stderr
    from logs.reader import read_flight

    flight = read_flight(tmp_path / "f.mcap")
    (runway,) = [e for e in flight.payloads("/flight/event") if e["kind"] == "runway"]
    # the crosswind of the 18 kt gusts, 1.9 degrees off the runway; the whole line fits a STATUSTEXT
    assert runway["message"] == "runway R08: 12 kt headwind, 1 kt cross" and runway["detail"]["runway"] == "R08"
    assert len("planner: " + runway["message"]) <= 50
    config = flight.config
    assert config["wind"] == "12@70G18" and config["runway_choice"].startswith("12 kt of headwind")
    told = json.loads(config["wind_told_m_s"])
    assert told[0] < -5.0  # the planner was told a wind blowing toward -x (from 070, along the runway)


def test_the_runway_in_use_needs_a_reported_wind_and_one_wind_option(tmp_path: Path) -> None:
    proc = _run("fly", "--connect", "tcp:127.0.0.1:9", "--goal", "R", "--log", str(tmp_path / "f.mcap"))
    assert proc.returncode == 2 and "chosen by the reported wind" in proc.stderr, proc.stderr
    proc = _run("fly", "--metar", "KBTP 151953Z 07012KT 10SM", "--wind", "calm")
    assert proc.returncode == 2 and "not allowed with argument" in proc.stderr, proc.stderr
    proc = _run("fly", "--metar", "KBTP 151953Z 10SM CLR")
    assert proc.returncode == 2 and "has no wind group" in proc.stderr and "Traceback" not in proc.stderr


def test_the_simulator_flies_the_wind_of_a_metar() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "sim", "--model", "kinematic", "--listen", "tcp:127.0.0.1:0",
                             "--metar", "KBTP 151953Z 25012G18KT 10SM CLR 05/M03 A3012"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None and proc.stdout is not None
        line = proc.stderr.readline()
        assert line.startswith("python -m sim: wind 12 kt from 250, gusts 2.0 kt rms (--metar"), line
        assert proc.stdout.readline().startswith("listening tcp:127.0.0.1:")
    finally:
        proc.terminate()
        proc.wait(timeout=10.0)
    bad = subprocess.run([sys.executable, "-m", "sim", "--model", "kinematic", "--metar", "KBTP 151953Z VRB15KT"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "variable wind of 15 kt has no direction" in bad.stderr
