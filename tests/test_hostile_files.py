"""Hostile files: property-based mutations of rules files, traces and policy checkpoints, read as the commands read
them (``rules check``, ``rules eval``, ``fly --rules`` / ``--policy``, ``train --data``).

Every case either loads, and then what it gives is usable (finite numbers), or is refused with one of the
project's errors, exit code 2 and one plain sentence naming the file: never a traceback or another exception
type, never a hang (each case runs under a wall-clock alarm). A pickle that would run code is never run: its
payload would create a marker file, which must never appear. A few cases run the real command line as a
subprocess: exit code 2, one line on stderr, no traceback, and no output file written (not even a partial one).

Hypothesis runs derandomised (a fixed seed per test) and without its example database, so a failure reproduces
and the worktree gets no ``.hypothesis`` folder.
"""

from __future__ import annotations

import builtins
import io
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import tomllib
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager, redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from app.output import EXIT_USAGE, exit_code_for
from app.rules_cmd import RulesCheckOptions, RulesEvalOptions, rules_check, rules_eval
from app.setup import build_setup
from app.setup import load_policy as app_load_policy
from core import airfield
from core.errors import ConfigError, DataError, ProjectError, RulesError
from planner import learned
from planner.demos.tracks import read_tracks
from planner.primitives import build_library
from planner.rules import MAX_RULES_FILE_BYTES, MAX_SUMMARY_NUMBERS, load_rules, parse_rules
from planner.stl.syntax import MAX_FORMULA_CHARS, MAX_FORMULA_DEPTH, MAX_FORMULA_NODES, MAX_HORIZON_S

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_RULES = (ROOT / "planner" / "data" / "kbtp_rules.toml").read_text(encoding="utf-8")
SHIPPED_DOC = tomllib.loads(SHIPPED_RULES)
LIB = build_library()
SCENARIO = airfield.Scenario("SW", "R26")
#: Each case must end within this many wall seconds.
CASE_TIMEOUT_S = 10.0
#: Every subprocess of the real command line ends within this many wall seconds at most.
CLI_TIMEOUT_S = 120.0

#: The project's errors a hostile file may end in (each has exit code 2).
REFUSALS = (ConfigError, DataError, RulesError)


def _settings(examples: int) -> settings:
    return settings(max_examples=examples, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much, HealthCheck.large_base_example])


class Hang(BaseException):
    """Raised by the alarm of ``_within``; a BaseException so that no loader's ``except Exception`` takes it."""


@contextmanager
def _within(seconds: float) -> Iterator[None]:
    """Fail with Hang if the block runs longer than ``seconds`` of wall time."""
    def on_alarm(_signum: int, _frame: Any) -> None:
        raise Hang(f"a case ran longer than {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _assert_refusal(exc: BaseException, path: Path) -> None:
    """``exc`` is one of the project's errors, exit code 2, with one plain sentence that names ``path``."""
    assert isinstance(exc, REFUSALS), f"{type(exc).__name__}: {exc}"
    assert exit_code_for(exc) == EXIT_USAGE
    message = str(exc)
    assert message and message.isprintable(), repr(message)  # one line: no newline, tab or control character
    assert len(message) <= 400, message
    assert str(path) in message or path.name in message, message
    assert "Traceback" not in message and "weights_only=False" not in message, message


def _outcome(path: Path, load: Callable[[], Any]) -> Any:
    """``load()`` within the case timeout: its value, or None after checking that it refused ``path`` properly."""
    try:
        with _within(CASE_TIMEOUT_S):
            value = load()
    except ProjectError as exc:
        _assert_refusal(exc, path)
        event(f"refused: {_cause(str(exc))}")
        return None
    event("loaded")
    return value


def _cause(message: str) -> str:
    """A message's cause with the file, names and numbers taken out (the statistics' categories)."""
    cause = message.split(": ", 1)[-1]
    return "".join(c for c in cause.split(" (")[0][:50] if not c.isdigit())


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """The real command line, ``python -m app ARGS``, on this worktree's code."""
    return subprocess.run([sys.executable, "-m", "app", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=CLI_TIMEOUT_S, env={**os.environ, "PYTHONPATH": str(ROOT)})


def _assert_cli_refused(done: subprocess.CompletedProcess[str], name: str) -> None:
    assert done.returncode == EXIT_USAGE, (done.returncode, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and name in lines[0], done.stderr
    assert "Traceback" not in done.stderr


def _json_robustness(text: str) -> float:
    """The robustness of a ``rules eval --json`` line: a number, or "inf" / "-inf", never NaN."""
    rho = json.loads(text.strip().splitlines()[-1])["robustness"]
    assert isinstance(rho, int | float) or rho in ("inf", "-inf"), rho
    return float(rho)


def _trace_csv(samples: int = 40) -> str:
    """A 1 Hz CSV trace: a turning descent south-west of the field (s, m, m, m MSL)."""
    rows = ["t,x,y,alt"]
    for i in range(samples):
        a = 0.02 * i
        rows.append(f"{i},{-2000.0 + 1500.0 * math.cos(a):.3f},{-1500.0 + 1500.0 * math.sin(a):.3f},"
                    f"{650.0 - 1.5 * i:.3f}")
    return "\n".join(rows) + "\n"


@pytest.fixture(scope="module")
def trace_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("trace") / "trace.csv"
    path.write_text(_trace_csv())
    return path


# --------------------------------------------------------------------------------------------------------------
# (a) rules files
# --------------------------------------------------------------------------------------------------------------

_TOML_BARE_KEY = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def _toml_key(key: str) -> str:
    return key if key and set(key) <= _TOML_BARE_KEY else json.dumps(key)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (JSON's escapes are TOML's, but for \u007f, left raw)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _toml(doc: dict[str, Any]) -> str:
    """A rules document as TOML: [TABLE.NAME] sections for the tables of tables, inline values below."""
    out: list[str] = []
    for top, value in doc.items():
        if isinstance(value, dict) and all(isinstance(t, dict) for t in value.values()):
            for name, table in value.items():
                out.append(f"[{_toml_key(top)}.{_toml_key(str(name))}]")
                out.extend(f"{_toml_key(str(k))} = {_toml_value(v)}" for k, v in table.items())
                out.append("")
        else:
            out.insert(0, f"{_toml_key(top)} = {_toml_value(value)}")
    return "\n".join(out) + "\n"


_HOSTILE_NUMBERS = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 10**30, -(10**30), 10**400, 0,
                                    -0.0, 5e-324, 1e6, 2 ** 63, -1, 3.5])
_HOSTILE_STRINGS = st.sampled_from(["", " ", "é", "\x00", "\n", "a\nb", "{runway}", "{", "}", "x" * 5000,
                                    "landing", "W->Q", "*->*", "all", "eventually(", "\x7f", "\u202e", "G", "time"])
_HOSTILE_VALUES = st.recursive(
    st.one_of(_HOSTILE_NUMBERS, _HOSTILE_STRINGS, st.booleans()),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.sampled_from(["a", "x_m", "formula"]),
                                                                         inner, max_size=2)),
    max_leaves=6)
_HOSTILE_NAMES = st.sampled_from(["always", "G", "F", "U", "time", "x", "heading", "é", "1abc", "a b", "a.b", "",
                                  "a" * 65, "and", "true", "ps", "downwind_26", "r\nx", "TRUE", "final_26"])

_GOOD_ATOMS = ["x", "y", "alt", "agl", "speed", "vs", "heading", "ux", "downwind_{runway}", "final_26", "gate_{goal}",
               "abs(heading - {runway_heading_deg})", "10 * vs", "x / y"]
_BAD_ATOMS = ["nosuch", "1e400", "nan", "time", "G", "{oops}", "é", "x;y", "@x", "'x'", "sqrt(x)"]
_GOOD_NUMBERS = ["0", "1e5", "-3", "213.36", "0.5", "x"]
_BAD_NUMBERS = ["nan", "1e400", "9" * 40, "1e"]
_GOOD_INTERVALS = ["", "", "[0,20]", "[5,50]", "[0,3600]"]
_BAD_INTERVALS = ["[-1,2]", "[5,1]", "[0,3601]", "[0,1000000000]", "[1000000000000,10**40]", "[0.5,2]", "[0,1ms]"]


@st.composite
def _formula_trees(draw: st.DrawFn, hostile: bool) -> str:
    """A random formula of the accepted operators over known signals, or (``hostile``) with refused operators,
    unknown names, bad numbers and bad intervals among them."""
    atoms = _GOOD_ATOMS + (_BAD_ATOMS if hostile else [])
    numbers = _GOOD_NUMBERS + (_BAD_NUMBERS if hostile else [])
    intervals = _GOOD_INTERVALS + (_BAD_INTERVALS if hostile else [])
    unary = ["eventually", "always"] + (["next", "once", "historically", "rise"] if hostile else [])
    binary = ["and", "or", "->", "until"] + (["xor", "iff", "since"] if hostile else [])
    leaves = st.builds(lambda a, op, b: f"({a} {op} {b})", st.sampled_from(atoms),
                       st.sampled_from([">", ">=", "<", "<=", "=="] + (["!==", "="] if hostile else [])),
                       st.sampled_from(numbers))

    def grow(inner: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
        return st.one_of(
            st.builds(lambda op, iv, a: f"{op}{iv}({a})", st.sampled_from(unary), st.sampled_from(intervals), inner),
            st.builds(lambda a, op, b: f"({a} {op} {b})", inner, st.sampled_from(binary), inner),
            st.builds(lambda a: f"not {a}", inner),
            st.builds(lambda a, iv, b: f"({a} until{iv} {b})", inner, st.sampled_from(intervals), inner))

    return draw(st.recursive(leaves, grow, max_leaves=10))


@st.composite
def hostile_formulas(draw: st.DrawFn) -> str:
    kind = draw(st.sampled_from(["valid", "valid", "valid", "hostile", "hostile", "deep", "chain", "long", "junk"]))
    if kind == "deep":  # nesting far past the bound, with and without brackets
        k = draw(st.integers(MAX_FORMULA_DEPTH - 2, 400))
        op = draw(st.sampled_from(["always(", "eventually[0,1](", "not (", "("]))
        if draw(st.booleans()):
            return op * k + "x > 0" + ")" * k
        return "not " * k + "(x > 0)"
    if kind == "chain":  # a long left-deep chain
        n = draw(st.integers(2, 2 * MAX_FORMULA_NODES))
        return draw(st.sampled_from([" and ", " or ", " + "])).join(["x"] * n) + " > 0"
    if kind == "long":
        return "(x > 0) and " * (MAX_FORMULA_CHARS // 10) + "(x > 0)"
    if kind == "junk":
        return draw(st.text(max_size=60))
    return draw(_formula_trees(kind == "hostile"))


@st.composite
def mutated_rules_docs(draw: st.DrawFn) -> str:
    """The shipped rules file with one to three structural mutations, written back as TOML."""
    doc = json.loads(json.dumps(SHIPPED_DOC))  # a deep copy of plain types
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.sampled_from(["value", "delete", "unknown", "bounds", "formula", "formula", "rename",
                                     "scale", "applies", "top"]))
        if draw(st.integers(0, 39)) == 0:
            what = "many"
        table_kind = draw(st.sampled_from(["regions", "rules"]))
        tables = doc.get(table_kind)
        if not isinstance(tables, dict) or not tables:
            doc[table_kind] = draw(_HOSTILE_VALUES)
            continue
        name = draw(st.sampled_from(sorted(tables)))
        table = tables[name]
        if not isinstance(table, dict):
            tables[name] = draw(_HOSTILE_VALUES)
            continue
        keys = sorted(table)
        if what == "value" and keys:
            table[draw(st.sampled_from(keys))] = draw(_HOSTILE_VALUES)
        elif what == "delete" and keys:
            del table[draw(st.sampled_from(keys))]
        elif what == "unknown":
            table[draw(st.sampled_from(["z_m", "formula2", "when", "x_km", "é"]))] = draw(_HOSTILE_VALUES)
        elif what == "bounds" and table_kind == "regions" and keys:
            key = draw(st.sampled_from(keys))
            lo, hi = table[key] if isinstance(table[key], list) and len(table[key]) == 2 else (0, 1)
            table[key] = draw(st.sampled_from([[hi, lo], [lo, lo], [lo], [lo, hi, hi], [math.nan, hi], [lo, math.inf],
                                               [-1e307, 1e307], [str(lo), hi], [], [lo * 1e6, hi * 1e6]]))
        elif what == "formula" and table_kind == "rules":
            table["formula"] = draw(hostile_formulas())
        elif what == "rename":
            tables[draw(_HOSTILE_NAMES)] = tables.pop(name)
        elif what == "scale" and table_kind == "rules":
            table["robustness_scale"] = draw(_HOSTILE_NUMBERS)
        elif what == "applies" and table_kind == "rules":
            table["applies_to"] = draw(st.one_of(_HOSTILE_STRINGS, st.lists(_HOSTILE_STRINGS, max_size=3)))
        elif what == "top":
            doc[draw(st.sampled_from(["meta", "rule", "region", "settings"]))] = draw(_HOSTILE_VALUES)
        elif what == "many":  # more regions than a file may hold (1000)
            doc["regions"] = {f"r{i}": {"x_m": [0, 1]} for i in range(1001)}
    return _toml(doc)


@st.composite
def mutated_rules_texts(draw: st.DrawFn) -> str:
    """The shipped rules file with one to four mutations of its text (TOML syntax broken or not)."""
    text = SHIPPED_RULES
    junk = st.text(alphabet=st.sampled_from(list("[]{}=\".,'#\n\\ 0123456789-+eE_x") + ["\x00", "é", "\u2028"]),
                   min_size=1, max_size=8)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(text)))
        j = min(len(text), i + draw(st.integers(0, 40)))
        op = draw(st.sampled_from(["delete", "insert", "replace", "duplicate", "nest"]))
        if op == "delete":
            text = text[:i] + text[j:]
        elif op == "insert":
            text = text[:i] + draw(junk) + text[i:]
        elif op == "replace":
            text = text[:i] + draw(junk) + text[j:]
        elif op == "duplicate":
            text = text[:j] + text[i:j] + text[j:]
        else:  # a deeply nested array, past what tomllib recurses through
            k = draw(st.integers(10, 3000))
            text = text + "\n[meta]\ndeep = " + "[" * k + "]" * k + "\n"
    return text


def _rules_commands(path: Path, trace: Path) -> None:
    """What ``rules eval --rules``, ``fly --rules`` (its set-up) and ``rules check`` do with a rules file."""
    ruleset = load_rules(str(path))
    rule = next(iter(ruleset.rules))
    out = io.StringIO()
    with redirect_stdout(out):
        rules_eval(RulesEvalOptions(trace=str(trace), rule=rule, rules=str(path), scenario="SW->R26", json=True))
    _json_robustness(out.getvalue())
    setup = build_setup(SCENARIO, "heuristic", str(path), simulations=10, value="progress")
    states = np.array([[-2000.0 + 50.0 * k, -1500.0, 650.0, 0.3, 50.0, -1.0] for k in range(3)])
    for r in setup.rules.rules:  # no signal is 0 here, so not even x / y is NaN
        assert not math.isnan(float(r.robustness(states)))
    with redirect_stdout(io.StringIO()):
        rules_check(RulesCheckOptions(file=str(path)))


def _check_rules_text(tmp_path: Path, trace: Path, text: str) -> None:
    path = tmp_path / "hostile_rules.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    _outcome(path, lambda: _rules_commands(path, trace))


@_settings(250)
@given(text=mutated_rules_texts())
def test_rules_files_with_broken_text_load_or_are_refused_plainly(tmp_path_factory: pytest.TempPathFactory,
                                                                  text: str) -> None:
    tmp = tmp_path_factory.mktemp("rules_text", numbered=True)
    (tmp / "trace.csv").write_text(_trace_csv())
    _check_rules_text(tmp, tmp / "trace.csv", text)


@_settings(300)
@given(text=mutated_rules_docs())
def test_rules_files_with_wrong_structure_load_or_are_refused_plainly(tmp_path_factory: pytest.TempPathFactory,
                                                                      text: str) -> None:
    tmp = tmp_path_factory.mktemp("rules_doc", numbered=True)
    (tmp / "trace.csv").write_text(_trace_csv())
    _check_rules_text(tmp, tmp / "trace.csv", text)


def _filled(formula: str) -> str:
    """A rule's formula as ``rules eval --formula`` takes it: its placeholders filled for SW->R26."""
    for key, value in {"{runway}": "26", "{goal}": "N", "{runway_heading_deg}": "251.9"}.items():
        formula = formula.replace(key, value)
    return formula


@_settings(200)
@given(formula=hostile_formulas())
def test_hostile_formulas_are_compiled_or_refused_plainly(tmp_path_factory: pytest.TempPathFactory,
                                                          trace_csv: Path, formula: str) -> None:
    """``rules eval --formula`` (no rules file: the formula is the hostile input; the message names it)."""
    out = io.StringIO()
    try:
        with _within(CASE_TIMEOUT_S), redirect_stdout(out):
            rules_eval(RulesEvalOptions(trace=str(trace_csv), formula=_filled(formula), json=True))
    except ProjectError as exc:
        assert isinstance(exc, RulesError), f"{type(exc).__name__}: {exc}"
        assert str(exc).startswith("formula: ") and str(exc).isprintable() and len(str(exc)) <= 400, str(exc)
        event(f"refused: {_cause(str(exc))}")
        return
    _json_robustness(out.getvalue())
    event("evaluated")


def _balanced(parts: list[str]) -> str:
    """The conjunction of ``parts`` as a balanced tree (rtamt parses a long flat chain as a deep one)."""
    if len(parts) == 1:
        return parts[0]
    half = len(parts) // 2
    return f"({_balanced(parts[:half])} and {_balanced(parts[half:])})"


def test_the_bounds_hold_for_the_shipped_rules_and_refuse_above(tmp_path: Path) -> None:
    from planner.stl import compile_formula
    from planner.stl.syntax import _measure

    for name in ("pattern", "paper"):  # the shipped files are far inside every bound
        rs = load_rules(name)
        for sc in [airfield.Scenario("SW", "R26"), airfield.Scenario("R26", "N")]:
            rules = rs.compile_scenario(sc).rules
            assert sum(st.compiled.summary_size for r in rules for st in r.stages) * 20 < MAX_SUMMARY_NUMBERS
            for r in rules:
                nodes, depth, horizon = _measure(r.compiled.formula)
                assert nodes * 10 < MAX_FORMULA_NODES and depth * 3 < MAX_FORMULA_DEPTH
                assert horizon * 100 < MAX_HORIZON_S and len(r.text) * 20 < MAX_FORMULA_CHARS
    signals = ["x", "y"]
    cases = {
        "(x > 0) and " * 1000 + "(x > 0)": "characters, more than the 10,000",
        "always(" * 41 + "x > 0" + ")" * 41: "brackets nested more than 40 deep",
        "not " * 60 + "(x > 0)": "nested",
        _balanced(["(x > 0)"] * 256): "1,023 nodes",
        " and ".join(["(x > 0)"] * 400): "chains operators too deeply",
        "eventually[0,3601](x > 0)": "more than the 3,600 s",
        "always[0,2000](eventually[0,2000](x > 0))": "looks 4,000 s ahead",
        "x > 1e400": "too large to be a finite number",
        "x > 0; y > 0": "the character ';'",
        "1 > 0": "reads no signal",
    }
    for text, cause in cases.items():
        with pytest.raises(RulesError, match="formula: ") as err:
            compile_formula(text, signals)
        assert cause in str(err.value) and str(err.value).isprintable(), str(err.value)
    # the prefix summaries of a scenario: leaves x window + 2^M per node, over every stage of every rule
    wide = " and ".join(f"always[0,3000](x > {i})" for i in range(8))
    with pytest.raises(RulesError, match=r"prefix summaries would hold 24,\d{3} numbers per search node"):
        parse_rules(f"[rules.wide]\nformula = '{wide}'\n", "wide.toml").compile_scenario(SCENARIO)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * MAX_RULES_FILE_BYTES + "\n")
    with pytest.raises(RulesError, match="big.toml: the rules file is larger than"):
        load_rules(str(big))


def test_a_pipe_is_not_read_as_a_rules_file(tmp_path: Path) -> None:
    fifo = tmp_path / "rules.fifo"
    os.mkfifo(fifo)
    with _within(CASE_TIMEOUT_S), pytest.raises(RulesError, match="not a regular file"):
        load_rules(str(fifo))


# --------------------------------------------------------------------------------------------------------------
# (b) traces: CSV (rules eval --trace) and TrajAir scenes (rules eval --trace --id, read_tracks)
# --------------------------------------------------------------------------------------------------------------

def _trajair_scene(samples: int = 30) -> str:
    rows = ["Frame ID x y z headwind crosswind"]
    for i in range(samples):
        rows.append(f"{i} 7 {-2.0 + 0.05 * i:.5f} {-1.5:.5f} {0.65:.5f} 1.5 -0.5")
        rows.append(f"{i} 9.0 {1.0:.5f} {0.01 * i:.5f} {0.60:.5f} 1.5 -0.5")
    return "\n".join(rows) + "\n"


_BAD_FIELDS = st.sampled_from(["", " ", "abc", "nan", "NaN", "inf", "-Infinity", "1e308", "-1e308", "1e400", "1_000",
                               "\uff11\uff12", "0x1F", "1,5", "1e", ".", "-", "+.5", "1e5", "9" * 400, "\x00", "é",
                               "1.0.0", "--1", "١٢"])


@st.composite
def mutated_traces(draw: st.DrawFn) -> tuple[str, bytes]:
    """("csv" or "trajair", the bytes of a mutated trace file)."""
    kind = draw(st.sampled_from(["csv", "trajair"]))
    sep = "," if kind == "csv" else " "
    lines = (_trace_csv() if kind == "csv" else _trajair_scene()).splitlines()
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["field", "field", "delete", "duplicate", "swap", "header", "columns", "huge",
                                   "truncate", "junk", "empty", "long"]))
        i = draw(st.integers(0, max(len(lines) - 1, 0)))
        if not lines:
            lines = [""]
        if op == "field":
            parts = lines[i].split(sep)
            parts[draw(st.integers(0, len(parts) - 1))] = draw(_BAD_FIELDS)
            lines[i] = sep.join(parts)
        elif op == "delete":  # a gap in the frames, or the header gone
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "header":
            lines[0] = draw(st.sampled_from(["t,x,y", "x,y,alt,t", "t,x,y,alt,extra", "time,x,y,alt", "\ufefft,x,y,alt",
                                             "Frame ID x y z", "t x y alt", "t,x,y,alt"]))
        elif op == "columns":
            parts = lines[i].split(sep)
            lines[i] = sep.join(parts[:draw(st.integers(0, len(parts)))] if draw(st.booleans()) else parts + ["1"])
        elif op == "huge":
            parts = lines[i].split(sep)
            parts[draw(st.integers(0, len(parts) - 1))] = draw(st.sampled_from(["1e300", "-9e307", "1e15", "2e6",
                                                                                "1000.5", "-1e6"]))
            lines[i] = sep.join(parts)
        elif op == "truncate":
            lines = lines[:i]
        elif op == "empty":
            lines = []
        elif op == "long":  # a field past the csv module's limit (131072 characters)
            lines[i] = lines[i] + sep + '"' + "9" * 140_000
        else:
            lines.insert(i, draw(st.binary(min_size=1, max_size=40)).decode("latin-1"))
    data = ("\n".join(lines) + ("\n" if lines else "")).encode("utf-8", errors="surrogateescape")
    if draw(st.integers(0, 9)) == 0:  # raw binary junk, sometimes behind a valid header
        data = draw(st.sampled_from([b"", b"t,x,y,alt\n"])) + draw(st.binary(max_size=200))
    return kind, data


def _check_states_finite(states: np.ndarray) -> None:
    assert states.ndim == 2 and states.shape[1] == 6 and np.isfinite(states).all()


@_settings(400)
@given(case=mutated_traces())
def test_traces_load_or_are_refused_plainly(tmp_path_factory: pytest.TempPathFactory, case: tuple[str, bytes]) -> None:
    kind, data = case
    path = tmp_path_factory.mktemp("trace", numbered=True) / ("trace.csv" if kind == "csv" else "scene.txt")
    path.write_bytes(data)
    from app.rules_cmd import read_trace

    states = _outcome(path, lambda: read_trace(str(path), "7" if kind == "trajair" else None))
    if states is not None:
        _check_states_finite(states)
        out = io.StringIO()
        with _within(CASE_TIMEOUT_S), redirect_stdout(out):
            rules_eval(RulesEvalOptions(trace=str(path), rule="landing", aircraft="7" if kind == "trajair" else None,
                                        json=True))
        _json_robustness(out.getvalue())
    if kind == "trajair":  # as train --data reads a demonstration set
        tracks = _outcome(path, lambda: read_tracks(path))
        for tr in tracks or []:
            assert np.isfinite(tr.positions).all() and np.isfinite(tr.wind).all()
            assert np.abs(tr.positions).max() <= airfield.MAX_COORDINATE_M
            _check_states_finite(tr.states())


# --------------------------------------------------------------------------------------------------------------
# (c) policy checkpoints (fly --policy PATH.pt)
# --------------------------------------------------------------------------------------------------------------

TINY = learned.ModelArgs(channels=8, levels=3, kernel=3, goal_dim=8, hidden=32)
TINY_D = learned.DiscriminatorArgs(channels=8, levels=3, kernel=3, goal_dim=4, hidden=16)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    learned.save_checkpoint(path, "goalgail", learned.TrajectoryModel(TINY), {"seed": 0},
                            learned.Discriminator(TINY_D))
    return path.read_bytes()


def _policy_works(path: Path) -> None:
    """What ``fly --policy PATH`` does with it: load it as the app does, and take a prior."""
    policy = app_load_policy(str(path), LIB)
    history = np.tile(airfield.start_state("SW"), (1, 12, 1))
    prior = policy.prior(history, SCENARIO)
    assert np.isfinite(prior).all() and abs(float(prior.sum()) - 1.0) < 1e-6


@_settings(250)
@given(data=st.data())
def test_damaged_checkpoints_load_or_are_refused_plainly(tmp_path_factory: pytest.TempPathFactory,
                                                         tiny_checkpoint: bytes, data: st.DataObject) -> None:
    raw = bytearray(tiny_checkpoint)
    op = data.draw(st.sampled_from(["truncate", "truncate", "flip", "flip", "overwrite", "append", "prepend",
                                    "random", "zip_member"]))
    if op == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif op == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] ^= 1 << data.draw(st.integers(0, 7))
    elif op == "overwrite":
        i = data.draw(st.integers(0, len(raw) - 1))
        junk = data.draw(st.binary(min_size=1, max_size=64))
        raw[i:i + len(junk)] = junk
    elif op == "append":
        raw += data.draw(st.binary(min_size=1, max_size=64))
    elif op == "prepend":
        raw = bytearray(data.draw(st.binary(min_size=1, max_size=64))) + raw
    elif op == "random":
        raw = bytearray(data.draw(st.binary(max_size=400)))
    else:  # a zip archive with a member replaced by junk
        with zipfile.ZipFile(io.BytesIO(bytes(raw))) as z:
            members = {n: z.read(n) for n in z.namelist()}
        victim = data.draw(st.sampled_from(sorted(members)))
        members[victim] = data.draw(st.binary(max_size=64))
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
            for n, b in members.items():
                z.writestr(n, b)
        raw = bytearray(buf.getvalue())
    path = tmp_path_factory.mktemp("ckpt_bytes", numbered=True) / "damaged.pt"
    path.write_bytes(bytes(raw))
    _outcome(path, lambda: _policy_works(path))


_BLOB_VALUES = st.one_of(
    st.sampled_from([None, 0, 1, 2, -1, 10**9, 1.5, math.nan, "bc", "goalgail", "", True, b"x", [1, 2], {}]),
    st.builds(lambda: torch.zeros(2, 2)), st.builds(lambda: torch.tensor([1, 2])),
    st.builds(lambda: {"channels": 10**7}), st.builds(lambda: ["format", 1]))


@_settings(200)
@given(data=st.data())
def test_checkpoints_of_a_wrong_format_are_refused_plainly(tmp_path_factory: pytest.TempPathFactory,
                                                           tiny_checkpoint: bytes, data: st.DataObject) -> None:
    blob = torch.load(io.BytesIO(tiny_checkpoint), weights_only=True)
    op = data.draw(st.sampled_from(["top", "key", "delete", "args", "args", "state", "state", "state", "not_dict"]))
    if op == "top":
        blob[data.draw(st.sampled_from(["format", "algo", "metadata", "model_args", "state_dict",
                                        "discriminator_args", "discriminator_state_dict"]))] = data.draw(_BLOB_VALUES)
    elif op == "key":
        blob[data.draw(st.sampled_from(["extra", 3, "Format"]))] = data.draw(_BLOB_VALUES)
    elif op == "delete":
        del blob[data.draw(st.sampled_from(sorted(blob)))]
    elif op == "args":
        which = data.draw(st.sampled_from(["model_args", "discriminator_args"]))
        args = blob[which]
        key = data.draw(st.sampled_from([*sorted(args), "depth"]))
        args[key] = data.draw(st.one_of(st.sampled_from([0, -3, 10**6, 2**70, True, 2.5, "8", None, 4096, 9]),
                                        st.integers(1, 64)))
    elif op == "state":
        which = data.draw(st.sampled_from(["state_dict", "discriminator_state_dict"]))
        state = blob[which]
        key = data.draw(st.sampled_from(sorted(state)))
        change = data.draw(st.sampled_from(["nan", "inf", "shape", "int", "drop", "extra", "value", "huge"]))
        if change in ("nan", "inf"):
            state[key] = state[key].clone()
            state[key].view(-1)[0] = math.nan if change == "nan" else -math.inf
        elif change == "shape":
            state[key] = torch.zeros(tuple(s + 1 for s in state[key].shape))
        elif change == "int":
            state[key] = state[key].to(torch.int64)
        elif change == "drop":
            del state[key]
        elif change == "extra":
            state["extra.weight"] = torch.zeros(3)
        elif change == "huge":
            state[key] = state[key] * 1e30
        else:
            state[key] = data.draw(_BLOB_VALUES)
    else:
        blob = data.draw(st.sampled_from([[blob], (1, 2), "checkpoint", 42, torch.zeros(3), {1: 2}]))
    path = tmp_path_factory.mktemp("ckpt_blob", numbered=True) / "wrong.pt"
    buf = io.BytesIO()
    torch.save(blob, buf)
    path.write_bytes(buf.getvalue())
    _outcome(path, lambda: _policy_works(path))


class _Payload:
    """An object whose unpickling calls ``call(*args)``: each variant would create the marker file."""

    def __init__(self, call: Callable[..., Any], args: tuple[Any, ...]) -> None:
        self.call, self.args = call, args

    def __reduce__(self) -> tuple[Any, ...]:
        return self.call, self.args


def _payloads(marker: Path) -> list[_Payload]:
    return [
        _Payload(os.system, (f"touch {marker}",)),
        _Payload(builtins.exec, (f"open({str(marker)!r}, 'w').close()",)),
        _Payload(builtins.eval, (f"open({str(marker)!r}, 'w')",)),
        _Payload(builtins.open, (str(marker), "w")),
        _Payload(subprocess.call, (["touch", str(marker)],)),
        _Payload(Path.touch, (marker,)),
    ]


def _wrap(payload: _Payload, how: str) -> Any:
    if how == "bare":
        return payload
    if how == "in_checkpoint":  # beside the keys a checkpoint has
        return {"format": learned.CHECKPOINT_FORMAT, "algo": "bc", "model_args": {}, "state_dict": {},
                "metadata": {"note": payload}}
    if how == "as_weight":
        return {"format": learned.CHECKPOINT_FORMAT, "algo": "bc", "model_args": {}, "state_dict": {"w": payload}}
    return [1, {"a": (payload,)}]


def test_a_code_running_pickle_is_live_when_unpickled_unsafely(tmp_path: Path) -> None:
    """The control: the payloads of the next test really do create the marker when loaded without weights_only."""
    marker = tmp_path / "marker"
    for payload in _payloads(marker)[1:4]:  # the ones that need no shell or child process
        pickle.loads(pickle.dumps(payload))
        assert marker.exists()
        marker.unlink()


@_settings(120)
@given(which=st.integers(0, 5), how=st.sampled_from(["bare", "in_checkpoint", "as_weight", "nested"]),
       fmt=st.sampled_from(["zip", "legacy", "pickle0", "pickle2", "pickle5"]))
def test_a_pickle_that_runs_code_is_refused_and_never_runs(tmp_path_factory: pytest.TempPathFactory, which: int,
                                                           how: str, fmt: str) -> None:
    tmp = tmp_path_factory.mktemp("evil", numbered=True)
    marker = tmp / "marker"
    obj = _wrap(_payloads(marker)[which], how)
    path = tmp / "evil.pt"
    if fmt == "zip":
        torch.save(obj, path)
    elif fmt == "legacy":
        torch.save(obj, path, _use_new_zipfile_serialization=False)
    else:
        path.write_bytes(pickle.dumps(obj, protocol=int(fmt[-1])))
    with pytest.raises(DataError) as err:
        with _within(CASE_TIMEOUT_S):
            _policy_works(path)
    _assert_refusal(err.value, path)
    assert not marker.exists(), "loading the checkpoint ran its code"


def test_a_checkpoint_is_written_whole_or_not_at_all(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out.pt"

    def half_then_fail(_obj: Any, f: Any, *args: Any, **kwargs: Any) -> None:
        f.write(b"PK\x03\x04 half a checkpoint")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(learned.torch, "save", half_then_fail)
    with pytest.raises(OSError):
        learned.save_checkpoint(out, "bc", learned.TrajectoryModel(TINY))
    assert list(tmp_path.iterdir()) == []  # neither the checkpoint nor a temporary file


# --------------------------------------------------------------------------------------------------------------
# the real command line: exit code 2, one sentence, no traceback, no output file
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_commands_refuse_hostile_files_with_exit_2_and_write_nothing(tmp_path: Path) -> None:
    rules = tmp_path / "deep.toml"
    deep = 'applies_to = "all"\nformula = "' + "always(" * 60 + "x > 0" + ")" * 60 + '"'
    rules.write_text(SHIPPED_RULES.replace('applies_to = "takeoff"\nformula = "eventually(gate_{goal})"', deep))
    assert deep in rules.read_text()
    nested = tmp_path / "nested.toml"
    nested.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    junk = tmp_path / "junk.csv"
    junk.write_bytes(b"t,x,y,alt\n0,1," + b"9" * 140_000 + b"\n\x00\xff\xfe")
    marker = tmp_path / "marker"
    evil = tmp_path / "evil.pt"
    torch.save({"format": 1, "algo": "bc", "x": _Payload(os.system, (f"touch {marker}",))}, evil)
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "a.txt").write_text(_trajair_scene())
    (scenes / "b.txt").write_text("0 7 1e307 0 0 0 0\n1 7 nan 0 0 0 0\n")
    out = tmp_path / "out"

    _assert_cli_refused(_cli("rules", "check", str(rules), cwd=tmp_path), "deep.toml")
    _assert_cli_refused(_cli("rules", "check", str(nested), cwd=tmp_path), "nested.toml")
    _assert_cli_refused(_cli("rules", "eval", "--trace", str(junk), "--rule", "landing", "--json", cwd=tmp_path),
                        "junk.csv")
    # --connect to a port nobody serves: fly never starts a simulator, and would end with exit 3 at once had it
    # accepted the file
    nowhere = "tcp:127.0.0.1:9"
    _assert_cli_refused(_cli("fly", "--rules", str(rules), "--connect", nowhere, "--log", str(out / "rules.mcap"),
                             cwd=tmp_path), "deep.toml")
    _assert_cli_refused(_cli("fly", "--policy", str(evil), "--connect", nowhere, "--log", str(out / "evil.mcap"),
                             cwd=tmp_path), "evil.pt")
    assert not marker.exists()
    _assert_cli_refused(_cli("train", "--algo", "bc", "--data", str(scenes), "--out", str(out / "bc.pt"),
                             "--epochs", "1", cwd=tmp_path), "b.txt")
    assert not out.exists() or list(out.iterdir()) == []  # no log, no checkpoint, not even half of one
