"""Infinite robustness in the JSON the program writes: "inf" / "-inf" strings, NaN as null, the same in every
``--json`` output and in the MCAP JSON messages, and read back as floats by the logs reader and ``replay``."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from app.cli import main
from app.fly import outcome_json
from app.loop import FlightOutcome
from app.output import json_line
from core import airfield, jsonfloat
from logs import topics as t
from logs.reader import read_flight
from logs.recorder import Recorder
from planner import flight as fl

ROOT = Path(__file__).resolve().parents[1]


def _last_json(text: str) -> dict[str, Any]:
    out = json.loads(text.strip().splitlines()[-1])
    assert isinstance(out, dict)
    return out


def _short_trace(path: Path, samples: int = 10) -> Path:
    """A straight CSV trace of ``samples`` 1 Hz samples at 2000 ft, toward +x."""
    rows = ["t,x,y,alt"] + [f"{i},{-3000.0 + 50.0 * i},0.0,610.0" for i in range(samples)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_to_json_and_from_json_are_inverse() -> None:
    assert [jsonfloat.to_json(v) for v in (1.5, math.inf, -math.inf, math.nan)] == [1.5, "inf", "-inf", None]
    for v in (0.0, -2.5, math.inf, -math.inf):
        assert jsonfloat.from_json(jsonfloat.to_json(v)) == v
    assert jsonfloat.from_json(None) is None and jsonfloat.from_json(3) == 3.0
    assert [jsonfloat.from_json(v) for v in ("Infinity", "nan", "1.0", True, [1.0])] == [None] * 5


def test_json_line_writes_infinities_as_strings_and_nan_as_null() -> None:
    obj = {"a": math.inf, "b": [-math.inf, np.float64(np.nan)], "c": np.array([1.0, -np.inf]), "d": np.float32(2)}
    line = json_line(obj)
    assert json.loads(line) == {"a": "inf", "b": ["-inf", None], "c": [1.0, "-inf"], "d": 2.0}
    assert "Infinity" not in line and "NaN" not in line


def test_rules_eval_json_prints_minus_inf(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trace = _short_trace(tmp_path / "short.csv")
    # the window [50, 100] s lies wholly past the end of a 10 s trace: eventually over nothing is -inf
    assert main(["rules", "eval", "--trace", str(trace), "--formula", "eventually[50,100](x >= 0)", "--json"]) == 0
    out = _last_json(capsys.readouterr().out)
    assert out["robustness"] == "-inf" and out["satisfied"] is False
    assert main(["rules", "eval", "--trace", str(trace), "--formula", "always[50,100](x >= 0)", "--json"]) == 0
    out = _last_json(capsys.readouterr().out)
    assert out["robustness"] == "inf" and out["satisfied"] is True
    # the text output says the same
    assert main(["rules", "eval", "--trace", str(trace), "--formula", "eventually[50,100](x >= 0)"]) == 0
    assert "robustness -inf" in capsys.readouterr().out


def test_rules_eval_json_minus_inf_from_the_real_command(tmp_path: Path) -> None:
    trace = _short_trace(tmp_path / "short.csv")
    done = subprocess.run([sys.executable, "-m", "app", "rules", "eval", "--trace", str(trace), "--formula",
                           "eventually[50,100](x >= 0)", "--json"], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr
    assert '"robustness": "-inf"' in done.stdout.strip().splitlines()[-1]


def test_fly_json_robustness_is_minus_inf_or_null() -> None:
    scenario = airfield.Scenario("SW", "R26")
    flown = FlightOutcome(scenario, fl.RESULT_TIMEOUT, 3, np.zeros((2, 6)), "none",
                             robustness={"landing": -math.inf})
    out = json.loads(json_line(outcome_json(flown, "f.mcap")))
    assert out["robustness"] == "-inf" and out["robustness_by_rule"] == {"landing": "-inf"}
    none_apply = FlightOutcome(scenario, fl.RESULT_TIMEOUT, 3, np.zeros((2, 6)), "none", robustness={})
    assert json.loads(json_line(outcome_json(none_apply, None)))["robustness"] is None  # NaN: no rule applies


def _record_flight(path: Path) -> None:
    """A tiny recording: 5 telemetry samples, one decision's robustness with infinities, and the end event."""
    with Recorder(path) as rec:
        rec.config({"scenario": "SW->R26", "rules": "kbtp_rules.toml"})
        start = airfield.start_state("SW")
        for k in range(5):
            rec.state(t.state_message(
                sim_time_s=float(k), x_m=float(start[0]) + 50.0 * k, y_m=float(start[1]), alt_m_msl=610.0,
                lat_deg=40.7, lon_deg=-80.0, heading_deg=45.0, course_deg=45.0, airspeed_m_s=50.0,
                groundspeed_m_s=50.0, vs_m_s=0.0, roll_deg=0.0, pitch_deg=math.nan, mode="GUIDED"))
        rec.robustness(t.robustness_message(0, 0.0, {"landing": -math.inf},
                                            {"landing": np.array([-np.inf, 5.0, np.inf])}))
        rec.event(t.event_message(4.0, fl.EVENT_END, "flight ended: timeout", {
            "result": "timeout", "robustness": {"landing": -math.inf, "other": 12.5}, "satisfied": False}))


def test_recorded_infinities_round_trip_through_the_reader_and_replay_json(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "flight.mcap"
    _record_flight(path)
    with open(path, "rb") as f:  # the file itself, as any MCAP tool reads it
        (written,) = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[t.RULES_ROBUSTNESS.name])]
    assert written["flown"] == {"landing": "-inf"} and written["children"] == {"landing": ["-inf", 5.0, "inf"]}
    jsonschema.validate(written, t.RULES_ROBUSTNESS.schema, cls=jsonschema.Draft202012Validator)
    log = read_flight(path)
    (judged,) = log.payloads(t.RULES_ROBUSTNESS.name)
    assert judged["flown"]["landing"] == -math.inf and judged["children"]["landing"] == [-math.inf, 5.0, math.inf]
    assert log.payloads(t.VEHICLE_STATE.name)[0]["pitch_deg"] is None
    assert main(["replay", str(path), "--json"]) == 0
    out = _last_json(capsys.readouterr().out)
    assert out["robustness_by_rule"] == {"landing": "-inf", "other": 12.5}
    assert out["robustness"] == "-inf" and out["satisfied"] is False
    assert main(["replay", str(path)]) == 0
    assert "-inf m  violated" in capsys.readouterr().out
