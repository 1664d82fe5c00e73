"""``evaluate --report DIR``: the paper's Table I as a Markdown report, with 95% intervals and plots.

``DIR/report.md`` holds the set-up (rules, simulator, wind, seeds, simulations, the command), the totals of every
planner beside the paper's numbers, success / STL score per cell, the flight-quality measures (``planner.quality``)
and the plots: ``DIR/totals.png`` (success and STL score per planner with their 95% Wilson intervals, the paper's
numbers as marks) and ``DIR/paths_<policy>.png`` (a few flown paths per cell, with and without the STL term, over
the rule regions). ``DIR/results.json`` keeps every episode's outcome and the command, written before the plots,
so that ``evaluate --rebuild DIR`` (``read_results``) rebuilds the report without flying again.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from app.evaluate import (
    EpisodeJob,
    EpisodeOutcome,
    EvaluateOptions,
    mean_interval,
    planner_name,
    summarise,
)
from app.output import json_line
from core import airfield
from core.errors import ConfigError, DataError
from core.jsonfloat import from_json
from planner.quality import LOS_HORIZONTAL_M, LOS_VERTICAL_M

#: The paper's Table I totals (success rate, STL score).
PAPER_TOTALS: Final = {
    ("bc", False): (0.1, 0.2), ("goalgail", False): (0.1, 0.4),
    ("bc", True): (0.5, 0.6), ("goalgail", True): (0.7, 0.8),
}
#: Every constant of the method (c2, scales, region bounds, the value) was tuned on seeds from this one up.
TUNING_SEEDS_FROM: Final = 1000
#: The episodes' outcomes in a report's directory (``read_results`` rebuilds the report from them).
RESULTS_FILE: Final = "results.json"
#: Paths drawn per cell and planner in the path plots.
PATHS_PER_CELL: Final = 3
#: A satisfied landing "flies a pattern" when it flew no 360 once in the pattern and a straight aligned final of at
#: least this (m): the acceptance's 1 km (the rule's final_entry box, 1.1 km within 12 degrees, is where the rule
#: wants it joined; this measure counts from where the course is within 10 degrees).
GOOD_FINAL_M: Final = 1000.0


def _pct(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.2f}"


def _ci(ci: tuple[float, float]) -> str:
    lo, hi = ci
    return "" if not (math.isfinite(lo) and math.isfinite(hi)) else f"[{lo:.2f}, {hi:.2f}]"


def _mean(values: Sequence[float | None]) -> str:
    m, lo, hi = mean_interval([float(v) for v in values if v is not None])
    if not math.isfinite(m):
        return "n/a"
    return f"{m:.1f}" + (f" ± {(hi - lo) / 2:.1f}" if math.isfinite(lo) else "")


def _share(k: int, n: int) -> str:
    return f"{k}/{n}" + (f" ({k / n:.2f})" if n else "")


def _planner_of(o: EpisodeOutcome) -> str:
    """The planner's name in the table (with "+sep" when it kept the separation rule in traffic)."""
    return planner_name(o.job.policy, o.job.stl, o.job.keeps_separation)


def quality_rows(outcomes: Sequence[EpisodeOutcome]) -> list[dict[str, Any]]:
    """Per planner: mean 360s, reversals, straight final (km, landings that reached the goal), time to the goal
    (s), path length (km), and the share of the landings that reached the goal with every rule satisfied which flew
    a straight final >= GOOD_FINAL_M and no 360 once in the pattern (``pattern_share``) or none at all
    (``strict_share``)."""
    out = []
    for name in dict.fromkeys(_planner_of(o) for o in outcomes):
        mine = [o for o in outcomes if _planner_of(o) == name]
        landings = [o for o in mine if airfield.Scenario.parse(o.job.scenario).is_landing]
        landed = [o for o in landings if o.success]
        good = [o for o in landings if o.satisfied and o.success]
        long_final = [o for o in good if o.quality["straight_final_m"] >= GOOD_FINAL_M]
        # results written before pattern_full_turns existed: the circles anywhere (the stricter count)
        flew = [o for o in long_final if o.quality.get("pattern_full_turns", o.quality["full_turns"]) == 0]
        strict = [o for o in long_final if o.quality["full_turns"] == 0]
        out.append({
            "planner": name, "episodes": len(mine),
            "full_turns": _mean([o.quality["full_turns"] for o in mine]),
            "turn_reversals": _mean([o.quality["turn_reversals"] for o in mine]),
            "straight_final_km": _mean([o.quality["straight_final_m"] / 1000.0 for o in landed]),
            "time_to_goal_s": _mean([o.quality["time_to_goal_s"] for o in mine]),
            "path_km": _mean([o.quality["path_length_m"] / 1000.0 for o in mine]),
            "pattern_share": _share(len(flew), len(good)),
            "strict_share": _share(len(strict), len(good)),
        })
    return out


def _totals_plot(outcomes: Sequence[EpisodeOutcome], path: Path) -> None:
    from matplotlib.figure import Figure

    totals = [r for r in summarise(outcomes) if r.scenario == "total"]
    planners = [t.planner for t in totals]
    fig = Figure(figsize=(7.5, 3.6), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(planners))
    for k, (label, value, ci, colour) in enumerate((
            ("success", [t.success_rate for t in totals], [t.success_ci95 for t in totals], "#2e86c1"),
            ("STL score", [t.stl_score for t in totals], [t.stl_score_ci95 for t in totals], "#c0392b"))):
        off = (k - 0.5) * 0.36
        err = np.clip(np.array([[v - c[0], c[1] - v] for v, c in zip(value, ci, strict=True)]).T, 0.0, None)
        ax.bar(x + off, value, 0.34, yerr=err, capsize=3, color=colour, alpha=0.85, label=label)
        paper = [PAPER_TOTALS.get((t.policy, t.stl), (math.nan, math.nan))[k] if not t.separation else math.nan
                 for t in totals]
        ax.scatter(x + off, paper, marker="_", s=420, color="black", zorder=5,
                   label="paper (Table I)" if k == 0 else None)
    ax.set_xticks(x, planners, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("rate (95% Wilson interval)")
    ax.legend(fontsize=8, loc="upper left", ncols=3)
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=110)


def _paths_plot(outcomes: Sequence[EpisodeOutcome], policy: str, rules: str | None, path: Path) -> None:
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    from planner.rules import load_rules

    ruleset = load_rules(rules)
    cells = list(dict.fromkeys(o.job.scenario for o in outcomes if o.job.policy == policy))
    cols = 4
    rows = math.ceil(len(cells) / cols)
    fig = Figure(figsize=(3.1 * cols, 3.1 * rows), layout="constrained")
    for i, cell in enumerate(cells):
        ax = fig.add_subplot(rows, cols, i + 1)
        sc = airfield.Scenario.parse(cell)
        runway = airfield.runway_in_use(sc)
        for name, reg in ruleset.regions.items():
            if not (name.endswith("_" + runway) or name == f"gate_{sc.goal}"):
                continue
            (x0, y0, _), (x1, y1, _) = reg.lower, reg.upper
            ax.add_patch(Rectangle((x0 / 1e3, y0 / 1e3), (x1 - x0) / 1e3, (y1 - y0) / 1e3,
                                   facecolor=(0.2, 0.5, 0.8, 0.08), edgecolor=(0.2, 0.5, 0.8, 0.5), linewidth=0.6))
        ax.plot([0, airfield.RUNWAY_LENGTH_M / 1e3], [0, 0], color="black", linewidth=2.5)
        for stl, colour in ((False, "#c0392b"), (True, "#2e86c1")):
            mine = [o for o in outcomes if o.job.policy == policy and o.job.scenario == cell and o.job.stl == stl]
            for o in mine[:PATHS_PER_CELL]:
                p = np.asarray(o.path, dtype=float).reshape(-1, 2) / 1e3
                ax.plot(p[:, 0], p[:, 1], color=colour, linewidth=0.9, alpha=0.8,
                        linestyle="-" if o.satisfied else "--")
        ax.set_title(cell, fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(-9.5, 11)
        ax.set_ylim(-10, 10)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"{policy}: flown paths, without (red) and with (blue) the STL term; dashed: rules violated "
                 "(km, runway frame)", fontsize=10)
    fig.savefig(path, dpi=90)


def command_of(options: EvaluateOptions) -> str:
    """The ``evaluate`` command line that asks for ``options`` (the options that differ from the defaults)."""
    defaults = EvaluateOptions()
    flags = {"policies": "--policy", "max_steps": "--max-steps"}
    words = ["python", "-m", "app", "evaluate"]
    for f in dataclasses.fields(EvaluateOptions):
        value = getattr(options, f.name)
        if value == getattr(defaults, f.name):
            continue
        flag = flags.get(f.name, "--" + f.name.replace("_", "-"))
        if isinstance(value, bool):
            words += [flag] if value else []
        else:
            words += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    return shlex.join(words)


def read_results(directory: str | os.PathLike[str]) -> tuple[EvaluateOptions, list[EpisodeOutcome], float, str]:
    """The options, outcomes, wall time and command kept in ``directory``/results.json by ``write_report``
    (DataError when the file is missing or is not such a file)."""
    path = Path(directory) / RESULTS_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        options = EvaluateOptions(**data["options"])
        outcomes = [EpisodeOutcome(
            job=EpisodeJob(**o["job"]), result=str(o["result"]), robustness=_number(o["robustness"]),
            robustness_by_rule={str(k): _number(v) for k, v in o["robustness_by_rule"].items()},
            satisfied=bool(o["satisfied"]), steps=int(o["steps"]), wind=str(o["wind"]), quality=dict(o["quality"]),
            path=list(o["path"])) for o in data["outcomes"]]
        wall_s = float(data["wall_s"])
    except OSError as exc:
        raise DataError(f"{path}: cannot read the results ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"{path}: not the results of an evaluate run ({type(exc).__name__}: {exc})") from None
    if not outcomes:
        raise DataError(f"{path}: holds no episode")
    return options, outcomes, wall_s, str(data.get("command") or command_of(options))


def _number(value: object) -> float:
    v = from_json(value)
    return math.nan if v is None else v


def write_report(directory: str | os.PathLike[str], options: EvaluateOptions, outcomes: Sequence[EpisodeOutcome],
                 wall_s: float, command: str | None = None) -> Path:
    """Write the report (see the module docstring) to ``directory``; returns the report's path. ``command``: the
    command line that flew the episodes (default: this process's)."""
    if command is None:
        command = shlex.join(["python", "-m", "app", *sys.argv[1:]]) if sys.argv[1:] else command_of(options)
    root = Path(directory)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{root}: cannot create the report directory ({exc.strerror or exc})") from None
    rows = summarise(outcomes)
    totals = [r for r in rows if r.scenario == "total"]
    cells = [r for r in rows if r.scenario != "total"]
    rules_name = options.rules or "pattern"
    seeds = sorted({o.job.seed for o in outcomes})
    lines = [f"# Table I: {rules_name} rules, {options.sim} simulator, {options.wind} wind", ""]
    lines += [
        f"- Episodes: {options.episodes} per cell, planner and mode; seeds {seeds[0]}..{seeds[-1]}, the same for every "
        "planner and mode (so they meet the same winds).",
        f"- Tuning: the search's constants, the rules' bounds and scales and the value were tuned on seeds "
        f"{TUNING_SEEDS_FROM} and up, " + ("never on the seeds reported here." if seeds[-1] < TUNING_SEEDS_FROM else
                                           "**which this report's seeds overlap**."),
        f"- Search: {options.simulations} simulations per decision, c1 {options.c1:g}, c2 {options.c2:g} (with the "
        f"term), at most {options.max_steps} decisions, value "
        f"`{options.value}`, acting {'most visited' if options.temperature == 0 else 'in proportion to the visits'}.",
        f"- Domain: in-process {options.sim} aircraft with its autopilot flying each primitive's GUIDED setpoint, "
        f"wind `{options.wind}` drawn from each episode's seed; the planner predicts with its calm kinematic model.",
        f"- {len(outcomes)} episodes in {wall_s / 60:.1f} min of wall time on {os.cpu_count()} cores.",
        f"- Command: `{command}`",
        "",
        "## Totals", "",
        "| planner | episodes | success | 95% CI | STL score | 95% CI | paper (success / STL) |",
        "| --- | ---: | ---: | --- | ---: | --- | --- |",
    ]
    for t in totals:
        paper = PAPER_TOTALS.get((t.policy, t.stl))
        lines.append(f"| {t.planner} | {t.episodes} | {_pct(t.success_rate)} | {_ci(t.success_ci95)} | "
                     f"{_pct(t.stl_score)} | {_ci(t.stl_score_ci95)} | "
                     f"{'' if paper is None else f'{paper[0]:.1f} / {paper[1]:.1f}'} |")
    lines += ["", "![totals](totals.png)", "", "## Per cell (success / STL score, 95% intervals)", ""]
    planners = [t.planner for t in totals]
    lines.append("| scenario | " + " | ".join(planners) + " |")
    lines.append("| --- |" + " --- |" * len(planners))
    for sc in dict.fromkeys(r.scenario for r in cells):
        row = []
        for name in planners:
            r = next((c for c in cells if c.scenario == sc and c.planner == name), None)
            row.append("" if r is None else f"{_pct(r.success_rate)} / {_pct(r.stl_score)} "
                       f"<sub>{_ci(r.success_ci95)} {_ci(r.stl_score_ci95)}</sub>")
        lines.append(f"| {sc} | " + " | ".join(row) + " |")
    lines += ["", "## Flight quality (means ± 95% half-intervals)", "",
              "360s: circles flown (turning 360 degrees without a straight leg of 15 s); reversals: changes of "
              "turning direction; straight final: from where the aircraft was established on the final (within 10 "
              "degrees and 150 m of the centre line, unbroken to the goal) to the threshold (landings that reached "
              "the goal); pattern: satisfied landings with a straight final of at least "
              f"{GOOD_FINAL_M / 1000:g} km and no 360 once in the pattern (from the start of the first downwind leg: "
              "30 s within 15 degrees of the downwind course, on the traffic side); no 360 at all: the same with no "
              "360 anywhere (a loop flown before joining the pattern counts).", "",
              "| planner | 360s | reversals | straight final (km) | time to goal (s) | path (km) | pattern | "
              "no 360 at all |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for q in quality_rows(outcomes):
        lines.append(f"| {q['planner']} | {q['full_turns']} | {q['turn_reversals']} | {q['straight_final_km']} | "
                     f"{q['time_to_goal_s']} | {q['path_km']} | {q['pattern_share']} | {q['strict_share']} |")
    if any(o.job.traffic for o in outcomes):
        lines += ["", "## Other traffic", "",
                  f"Traffic `{options.traffic}` aircraft flying the pattern of the runway in use (drawn from each "
                  "episode's seed); +sep: the planner keeps the separation rule (without it the planner ignores the "
                  f"traffic). Lost separation: episodes closer than {LOS_HORIZONTAL_M:g} m horizontally and "
                  f"{LOS_VERTICAL_M:g} m vertically to another aircraft at some flown second; closest: the smallest "
                  f"horizontal distance while within {LOS_VERTICAL_M:g} m vertically (episodes that came that "
                  "close).", "",
                  "| planner | episodes | lost separation | 95% CI | closest (m) |",
                  "| --- | ---: | ---: | --- | --- |"]
        for t in totals:
            in_traffic = [o for o in outcomes if _planner_of(o) == t.planner and o.job.traffic]
            closest = [o.quality.get("closest_m") for o in in_traffic]
            lines.append(f"| {t.planner} | {len(in_traffic)} | {_pct(t.loss_of_separation_rate)} | "
                         f"{_ci(t.loss_of_separation_ci95)} | {_mean(closest)} |")
    lines += ["", "## Flown paths", ""]
    # The outcomes first: a failed plot must not lose the episodes.
    (root / RESULTS_FILE).write_text(json_line({
        "options": dataclasses.asdict(options), "wall_s": wall_s, "command": command,
        "outcomes": [dataclasses.asdict(o) for o in outcomes]}) + "\n", encoding="utf-8")
    _totals_plot(outcomes, root / "totals.png")
    for policy in dict.fromkeys(o.job.policy for o in outcomes):
        name = f"paths_{policy.replace('/', '_').replace(':', '_')}.png"
        _paths_plot(outcomes, policy, options.rules, root / name)
        lines += [f"![{policy} paths]({name})", ""]
    report = root / "report.md"
    report.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return report
