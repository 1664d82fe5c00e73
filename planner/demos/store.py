"""Demonstration sets on disk: generating one, reading it back, and the embedded default set.

``generate_demos`` draws ``days`` days of traffic from the pilot model (``planner.demos.pilot``: plans, flies,
adds ADS-B-like noise), writes them in TrajAir's format (positions in km to 0.1 m, wind in m/s to 0.01 m/s) and
judges every written (noisy) track under each default rule that applies to it (``planner.rules``). Layout:
``root/processed_data/{train,test}/DDD_SSS.txt`` (day, scene: flights whose times overlap share a scene; the
last ``round(PilotModelConfig.test_fraction * days)`` days go to ``test``) and ``root/manifest.json``
(MANIFEST_NAME: the generator version, seed, days, the pilot model's configuration, every flight's
``FlightInfo``, that is its intent and its verdict under each default rule, and the ``RuleCompliance``
fractions, ``DemoSet.compliance``). ``load_demo_set`` reads a set back; ``DemoSet.tracks`` reads its scenes
(``planner.demos.tracks.read_tracks``).

The embedded default set (``default_demos``) is DEFAULT_DAYS days from DEFAULT_SEED, generated on first use
into a cache directory under the name ``default_demos_name()``, which includes GENERATOR_VERSION so that a
changed generator never reuses an old cache.

Dependencies point one way: this module imports the pilot model (``planner.demos.pilot``) and the track reader
(``planner.demos.tracks``), and neither imports it. ``generate_demos`` lives here rather than with the pilot
model because it builds this module's types (``FlightInfo``, ``DemoSet``) and writes the manifest, and
``default_demos`` calls it.
"""

from __future__ import annotations

import json
import logging
import math
import re
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError, DataError
from planner.demos.pilot import (
    ARRIVAL_INTENTS,
    BREAKING_INTENTS,
    DEPARTURE_INTENTS,
    PilotModelConfig,
    _ar1_noise,
    _fly,
    _Plan,
    _plan_day,
    _wind_at,
)
from planner.demos.tracks import Track, read_tracks, track_goal
from planner.traces import states_from_positions

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


#: Seed and size of the embedded default set, and the generator's version (part of the cache directory name,
#: so that a changed generator never reuses an old cache).
DEFAULT_SEED: Final = 8026
DEFAULT_DAYS: Final = 20
GENERATOR_VERSION: Final = 3
MANIFEST_NAME: Final = "manifest.json"


@dataclass(frozen=True)
class FlightInfo:
    """What the generator meant a flight to do, and what it did.

    ``file`` is relative to the set's root; ``aircraft`` its id in that file; ``kind`` "arrival" or
    "departure"; ``intent`` one of ARRIVAL_INTENTS / DEPARTURE_INTENTS; ``runway`` "08" or "26"; ``start`` and
    ``goal`` the scenario names (an arrival's start is the sector of its entry bearing, a departure's the
    runway); ``reached`` the goal label of the written track (``track_goal``, "none" if none); ``samples`` its
    length (s). ``satisfied`` maps each default rule that applies to the flight to its verdict on the written
    (noisy) track.
    """

    file: str
    aircraft: str
    kind: str
    intent: str
    runway: str
    start: str
    goal: str
    reached: str
    samples: int
    day: int
    satisfied: dict[str, bool] = field(default_factory=dict)

    @property
    def breaks_rules(self) -> bool:
        return self.intent in BREAKING_INTENTS

    @property
    def scenario(self) -> airfield.Scenario:
        return airfield.Scenario(self.start, self.goal)


@dataclass(frozen=True)
class RuleCompliance:
    """How many of the flights of one intent (or "all") to which a rule applies satisfy it."""

    rule: str
    intent: str
    flights: int
    satisfied: int

    @property
    def fraction(self) -> float:
        return self.satisfied / self.flights if self.flights else float("nan")


@dataclass(frozen=True)
class DemoSet:
    """A generated demonstration set on disk: ``root`` holds ``processed_data/train`` and ``processed_data/test``
    (TrajAir layout) and MANIFEST_NAME (the flights and the compliance report)."""

    root: Path
    seed: int
    days: int
    flights: tuple[FlightInfo, ...]
    compliance: tuple[RuleCompliance, ...]

    @property
    def train_dir(self) -> Path:
        return self.root / "processed_data" / "train"

    @property
    def test_dir(self) -> Path:
        return self.root / "processed_data" / "test"

    def tracks(self, split: str = "train", **kwargs: Any) -> list[Track]:
        """``read_tracks`` of "train", "test" or "all" (the whole root); kwargs go to ``read_tracks``."""
        where = {"train": self.train_dir, "test": self.test_dir, "all": self.root / "processed_data"}
        if split not in where:
            raise ValueError(f"split must be train, test or all, got {split!r}")
        return read_tracks(where[split], **kwargs)

    def compliance_table(self) -> list[tuple[str, str, int, int, float]]:
        """(rule, intent, flights, satisfied, fraction) rows, for printing."""
        return [(c.rule, c.intent, c.flights, c.satisfied, c.fraction) for c in self.compliance]


ProgressFn = Callable[[int, int], None]


#: Written precision: km with 4 decimals (0.1 m), wind m/s with 2 decimals.
_POS_DECIMALS: Final = 4
_WIND_DECIMALS: Final = 2


def _format_rows(frames: IntArray, ids: IntArray, pos_m: Array, wind: Array) -> str:
    km = pos_m / 1000.0
    lines = [f"{f:d}.0 {i:d}.0 {x:.{_POS_DECIMALS}f} {y:.{_POS_DECIMALS}f} {z:.{_POS_DECIMALS}f} "
             f"{hw:.{_WIND_DECIMALS}f} {cw:.{_WIND_DECIMALS}f}"
             for f, i, (x, y, z), (hw, cw) in zip(frames.tolist(), ids.tolist(), km.tolist(), wind.tolist(),
                                                  strict=True)]
    return "\n".join(lines) + "\n"


def _scenes(t0: IntArray, t1: IntArray) -> list[list[int]]:
    """Groups of flight indices whose time intervals [t0, t1] overlap (transitively), in time order."""
    order = np.argsort(t0, kind="stable")
    groups: list[list[int]] = []
    end = -1
    for i in order.tolist():
        if groups and t0[i] <= end:
            groups[-1].append(i)
            end = max(end, int(t1[i]))
        else:
            groups.append([i])
            end = int(t1[i])
    return groups


def _default_rule_verdicts(plan: _Plan, positions: Array, compiled: dict[tuple[str, str], Any]) -> dict[str, bool]:
    from planner.rules import load_rules

    scenario = airfield.Scenario(plan.start, plan.goal)
    key = (plan.start, plan.goal)
    if key not in compiled:
        compiled[key] = load_rules().compile_scenario(scenario).rules
    states = states_from_positions(positions)
    return {r.name: bool(float(r.robustness(states)) > 0.0) for r in compiled[key]}


def _compliance(flights: Sequence[FlightInfo]) -> tuple[RuleCompliance, ...]:
    counts: dict[tuple[str, str], list[int]] = {}
    for f in flights:
        for rule, ok in f.satisfied.items():
            for intent in ("all", f.intent):
                c = counts.setdefault((rule, intent), [0, 0])
                c[0] += 1
                c[1] += int(ok)
    rules = sorted({r for r, _ in counts})
    intents = ("all",) + ARRIVAL_INTENTS + tuple(i for i in DEPARTURE_INTENTS if i not in ARRIVAL_INTENTS)
    return tuple(RuleCompliance(r, i, counts[r, i][0], counts[r, i][1])
                 for r in rules for i in intents if (r, i) in counts)


def generate_demos(out_dir: str | Path, *, days: int = DEFAULT_DAYS, seed: int = DEFAULT_SEED,
                   config: PilotModelConfig | None = None, progress: ProgressFn | None = None) -> DemoSet:
    """Generate ``days`` days of KBTP traffic into ``out_dir`` and return the set. ``out_dir`` is created; a set
    generated there before is replaced; other scene files there are refused (ConfigError). Reproducible: the
    same (days, seed, config) give byte-identical files, and day d's traffic does not depend on ``days``.

    Layout: ``out_dir/processed_data/{train,test}/DDD_SSS.txt`` (day, scene), TrajAir rows with Frame = seconds
    since the start of the day, ID unique within the day; ``out_dir/manifest.json`` the flights and compliance.
    ``progress(done, total)`` is called as days are planned, flown and written (total = 3 * days).
    """
    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise ConfigError(f"days must be a whole number >= 1, got {days!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a whole number >= 0, got {seed!r}")
    cfg = config or PilotModelConfig()
    root = Path(out_dir)
    train_dir, test_dir = _prepare_out_dir(root)
    total = 3 * days
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    plans: list[_Plan] = []
    day_winds: list[Array] = []
    for d in range(days):
        day_plans, w = _plan_day(seed, d, cfg)
        plans.extend(day_plans)
        day_winds.append(w)
        tick()
    t_rel = np.arange(cfg.max_flight_s, dtype=float)
    winds = np.stack([_wind_at(day_winds[p.day], p.t0 + t_rel) for p in plans])
    # fly in chunks so that progress moves (and memory stays bounded)
    per_chunk = max(1, int(math.ceil(len(plans) / days)) * 4)
    flown: list[Array] = []
    lengths: list[IntArray] = []
    flown_days = 0
    for c0 in range(0, len(plans), per_chunk):
        pos, ln = _fly(plans[c0:c0 + per_chunk], winds[c0:c0 + per_chunk], cfg.max_flight_s)
        flown.extend(pos[i, :ln[i]] for i in range(len(ln)))
        lengths.append(ln)
        new_days = plans[min(c0 + per_chunk, len(plans)) - 1].day + 1
        for _ in range(new_days - flown_days):
            tick()
        flown_days = new_days
    n_short = int(np.sum(np.concatenate(lengths) >= cfg.max_flight_s))
    if n_short:
        log.warning("%d flights were cut at %d s before finishing", n_short, cfg.max_flight_s)
    n_test = int(round(cfg.test_fraction * days))
    sigma = np.array([cfg.noise_horizontal_m, cfg.noise_horizontal_m, cfg.noise_vertical_m])
    compiled: dict[tuple[str, str], Any] = {}
    flights: list[FlightInfo] = []
    by_day: dict[int, list[int]] = {}
    for i, p in enumerate(plans):
        by_day.setdefault(p.day, []).append(i)
    for d in range(days):
        idx = by_day.get(d, [])
        rng = np.random.default_rng([seed, d, 1])
        noisy = []
        for i in idx:
            pos = flown[i] + _ar1_noise(rng, len(flown[i]), sigma, cfg.noise_correlation)
            noisy.append(np.round(pos / 1000.0, _POS_DECIMALS) * 1000.0)  # exactly what the file holds
        t0 = np.array([plans[i].t0 for i in idx], dtype=np.int64)
        t1 = t0 + np.array([len(flown[i]) for i in idx], dtype=np.int64) - 1
        split_dir = test_dir if d >= days - n_test else train_dir
        for s, group in enumerate(_scenes(t0, t1)):
            path = split_dir / f"{d:03d}_{s:03d}.txt"
            chunks = []
            for j in group:
                i = idx[j]
                n = len(flown[i])
                frames = plans[i].t0 + np.arange(n, dtype=np.int64)
                aircraft = j + 1
                wind = np.round(winds[i, :n], _WIND_DECIMALS)
                chunks.append((frames, np.full(n, aircraft, dtype=np.int64), noisy[j], wind))
                verdicts = _default_rule_verdicts(plans[i], noisy[j], compiled)
                reached = track_goal(noisy[j])
                flights.append(FlightInfo(
                    str(path.relative_to(root)), str(aircraft), plans[i].kind, plans[i].intent, plans[i].runway,
                    plans[i].start, plans[i].goal, airfield.GOAL_NAMES[reached] if reached >= 0 else "none", n, d,
                    verdicts))
            frames = np.concatenate([c[0] for c in chunks])
            order = np.lexsort((np.concatenate([c[1] for c in chunks]), frames))
            text = _format_rows(frames[order], np.concatenate([c[1] for c in chunks])[order],
                                np.concatenate([c[2] for c in chunks])[order],
                                np.concatenate([c[3] for c in chunks])[order])
            path.write_text(text, encoding="utf-8")
        tick()
    demo = DemoSet(root, seed, days, tuple(flights), _compliance(flights))
    _write_manifest(demo, cfg)
    return demo


_SCENE_NAME: Final = re.compile(r"\d{3,}_\d{3,}\.txt")


def _prepare_out_dir(root: Path) -> tuple[Path, Path]:
    """Create root/processed_data/{train,test}. A previous generated set there (it has a manifest) has its scene
    files removed, so that no stale scene survives; scene files without a manifest are not ours: ConfigError."""
    data = root / "processed_data"
    existing = sorted(data.rglob("*.txt")) if data.is_dir() else []
    if existing:
        if not (root / MANIFEST_NAME).is_file():
            raise ConfigError(f"{root}: already holds scene files ({existing[0]}) that are not a generated set; "
                              "choose an empty directory")
        for f in existing:
            if f.parent.parent == data and _SCENE_NAME.fullmatch(f.name):
                f.unlink()
        (root / MANIFEST_NAME).unlink()
    dirs = (data / "train", data / "test")
    for d in dirs:
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{root}: cannot create the output directory ({exc.strerror or exc})") from None
    return dirs


def _write_manifest(demo: DemoSet, cfg: PilotModelConfig) -> None:
    doc = {
        "generator_version": GENERATOR_VERSION,
        "seed": demo.seed,
        "days": demo.days,
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "flights": [{k: getattr(f, k) for k in f.__dataclass_fields__} for f in demo.flights],
        "compliance": [{"rule": c.rule, "intent": c.intent, "flights": c.flights, "satisfied": c.satisfied,
                        "fraction": c.fraction} for c in demo.compliance],
    }
    tmp = demo.root / (MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    tmp.replace(demo.root / MANIFEST_NAME)


def load_demo_set(root: str | Path) -> DemoSet:
    """A set written by ``generate_demos`` (reads its manifest); DataError when it is missing or malformed."""
    r = Path(root)
    path = r / MANIFEST_NAME
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        flights = tuple(FlightInfo(**f) for f in doc["flights"])
        compliance = tuple(RuleCompliance(c["rule"], c["intent"], int(c["flights"]), int(c["satisfied"]))
                           for c in doc["compliance"])
        return DemoSet(r, int(doc["seed"]), int(doc["days"]), flights, compliance)
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: not a demonstration-set manifest ({exc})") from None


def default_demos_name(seed: int | None = None, days: int | None = None) -> str:
    """Directory name of a generated set inside a cache directory (default: the embedded set's seed and days)."""
    seed = DEFAULT_SEED if seed is None else seed
    days = DEFAULT_DAYS if days is None else days
    return f"kbtp-synthetic-v{GENERATOR_VERSION}-seed{seed}-days{days}"


def default_demos(cache_dir: str | Path, progress: ProgressFn | None = None) -> DemoSet:
    """The embedded default set (DEFAULT_DAYS days from DEFAULT_SEED) in ``cache_dir``, generated on first use.

    The caller chooses ``cache_dir`` (the CLI uses ~/.cache/follow-the-rules or its --data option); generation
    writes to a temporary sibling directory and renames it into place, so an interrupted run leaves no
    half-written set behind.
    """
    cache = Path(cache_dir)
    root = cache / default_demos_name()
    if (root / MANIFEST_NAME).is_file():
        return load_demo_set(root)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=root.name + ".tmp-", dir=cache))
    try:
        generate_demos(tmp, days=DEFAULT_DAYS, seed=DEFAULT_SEED, progress=progress)
        try:
            tmp.rename(root)
        except OSError:
            if not (root / MANIFEST_NAME).is_file():
                # not a concurrent winner but a leftover without a manifest (sets are only ever renamed into
                # place complete, so it is garbage): replace it
                shutil.rmtree(root, ignore_errors=True)
                tmp.rename(root)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return load_demo_set(root)
