"""Monte Carlo tree search over motion primitives with an STL-robustness term (the paper's Algorithm 2).

Selection maximises

    U(s, a) = Q(s, a) + c1 * P(s, a) * sqrt(N(s)) / (1 + N(s, a)) + c2 * H(s, a)

where P is the policy's prior, Q the running mean of the values backed up through (s, a) (an unvisited edge
counts as its node's own value), and H the running mean of the shaped robustness of the traces through (s, a):
the flown history + the path to s + the child's samples, scored by ``planner.shaping`` (stage credit for the
rules' sequenced eventualities, a normalisation that does not saturate far from the regions, the mean over the
scenario's rules), in (-1, 1] whatever the trace, so that c2 weighs the rules against values in
[fail_value, goal_value] the same way at every step. A child that meets an event (the wanted goal, another goal,
the ground, the boundary) is scored on its samples up to the event; in STL mode (c2 > 0) reaching the wanted
goal with a rule violated backs up ``violated_goal_value``, not the goal value, unless the flown history has
already violated that rule whatever follows (``CompiledFormula.best_case``): then no path can mend it and the
goal is worth its full value again, so a planner that broke a rule still lands instead of wandering. A hard rule
(``hard = true`` in the rules file, always(phi) with phi read one sample at a time: the separation from other
traffic) is more than a term: in STL mode a child whose own samples violate it is a terminal failure,
``BROKE_HARD_RULE``, backing up the fail value as the ground does, so the search treats a predicted loss of
separation as it treats a crash; judged on the child's samples alone, so neither a loss already flown nor one
predicted on the primitive in flight switches it off (a path to a node kept it on every primitive before). A
child fails already when its robustness under the hard rule is at most the rule's ``hard_margin`` (0 unless the
file gives one): the flight, off its predicted path by the wind and the autopilot, must still keep the rule.

The search knows the flight's endurance when told it (``steps_left``, the primitives the flight may still fly,
this decision's included): a child that would be the flight's last primitive and meets no event is
``OUT_OF_TIME``, a failure as the ground is, because the flight ends there without its goal. Far from the end the
tree never reaches that depth and nothing changes; near it, a violated landing (``violated_goal_value``, between
the fail and the goal value) beats running out of time, so an aircraft that cannot fly another compliant circuit
in the time it has left lands. Because the tree seldom sees that far ahead, a violated landing that would leave
the flight fewer than ``mend_steps`` primitives is worth the goal value outright: no time is left to mend the rule.

Rules that read a separation signal (``planner.rules.Separation``) are scored against the other traffic's
positions at each sample's time (``core.traffic.TrafficForecast``, on the history's clock: sample k of the history
is at k s, and a node at depth d ends at len(history) - 1 + d * (samples per primitive) s): where they were along
the history, where their reports predict them along the tree.

The tree is preallocated arrays (mctx-style), per node (N,) and per edge (N, A); node 0 is the root and nodes are
numbered in the order they are created (a batch's new nodes get consecutive numbers), so with ``batch=1`` node i
is the one created by simulation i. Two histories that end at one point are different nodes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from core import airfield
from core.errors import ConfigError
from core.kinematic import STATE_DIM, X, Y, Z
from core.traffic import TrafficForecast
from planner.policy import Policy, ValueFunction
from planner.primitives import PrimitiveLibrary
from planner.rules import CompiledRule, LeafBank
from planner.shaping import Shaping
from planner.stl import Summary
from planner.stl.stages import exact_when_padded

Array = NDArray[np.float64]

ROOT_INDEX: Final = 0
NO_PARENT: Final = -1
UNEXPANDED: Final = -1
#: Node count used when only a wall-clock budget bounds the search.
DEFAULT_MAX_NODES: Final = 100_001
#: The tree's event code of a child whose trace violates a hard rule (beside ``core.airfield``'s codes).
BROKE_HARD_RULE: Final = 100
#: The tree's event code of a child that is the flight's last primitive and meets no event (``steps_left``).
OUT_OF_TIME: Final = 101


@dataclass(frozen=True)
class SearchConfig:
    """Everything that shapes one search; validated on construction.

    simulations: number of simulations (None: only the wall-clock budget bounds it); budget_s: wall-clock
    deadline in seconds (anytime: the visit counts at the deadline are the answer); c1: exploration weight;
    c2: weight of the STL term (0 = "without STL"); robustness_scale_m: the shaping's scale for rules whose file
    gives none (``planner.shaping``: a prefix violated by this much gets half its credit);
    value_scale: multiplies the value function's [0, 1]; goal_value / fail_value: backed up for the wanted goal
    and for any other goal, leaving the area, the ground or running out of time; violated_goal_value: backed up
    in STL mode for the wanted goal reached with a rule violated (not a win: below any flight still going, whose
    values are >= 0, above a failure); mend_steps: with the flight's endurance known, a violated landing that
    leaves fewer primitives than this after it is worth the goal value (too little time to fly another circuit and
    mend the rule; 0: never); temperature: 0 takes the most visited primitive (ties:
    the higher Q), 1 samples in proportion to the root visit counts (the paper); batch: simulations selected one
    after another with a virtual loss and then expanded together in one vectorised call (1 = strictly one at a
    time, the paper's Algorithm 2; larger batches trade a little search quality for a lot of speed).
    """

    simulations: int | None = 200
    budget_s: float | None = None
    c1: float = 0.5
    c2: float = 0.3
    robustness_scale_m: float = 1000.0
    value_scale: float = 1.0
    goal_value: float = 1.0
    fail_value: float = -1.0
    violated_goal_value: float = -0.5
    mend_steps: int = 8
    temperature: float = 0.0
    batch: int = 8
    max_nodes: int = DEFAULT_MAX_NODES

    def __post_init__(self) -> None:
        if self.simulations is None and self.budget_s is None:
            raise ConfigError("search needs a number of simulations or a wall-clock budget")
        if self.simulations is not None and (not isinstance(self.simulations, int) or self.simulations < 1):
            raise ConfigError(f"simulations must be a positive integer, got {self.simulations!r}")
        if self.budget_s is not None and not (math.isfinite(self.budget_s) and self.budget_s > 0):
            raise ConfigError(f"budget must be a positive number of seconds, got {self.budget_s!r}")
        for name in ("c1", "c2", "value_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.robustness_scale_m) and self.robustness_scale_m > 0):
            raise ConfigError(f"robustness_scale_m must be > 0, got {self.robustness_scale_m!r}")
        if not self.fail_value < self.goal_value:
            raise ConfigError("fail_value must be below goal_value")
        if not self.fail_value <= self.violated_goal_value <= self.goal_value:
            raise ConfigError("violated_goal_value must lie between fail_value and goal_value")
        if not isinstance(self.mend_steps, int) or self.mend_steps < 0:
            raise ConfigError(f"mend_steps must be an integer >= 0, got {self.mend_steps!r}")
        if self.temperature not in (0.0, 1.0):
            raise ConfigError(f"temperature must be 0 (most visited) or 1 (proportional), got {self.temperature}")
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ConfigError(f"batch must be a positive integer, got {self.batch!r}")
        if self.max_nodes < 2:
            raise ConfigError("max_nodes must be at least 2")

    @property
    def n_nodes(self) -> int:
        """Nodes to preallocate: one per simulation plus the root."""
        if self.simulations is not None:
            return min(self.simulations + 1, self.max_nodes) if self.budget_s is not None else self.simulations + 1
        return self.max_nodes


class RuleTrack:
    """The prefix summaries of one rule for every node: arrays coef (N, K) and tail (L, N, W) (a
    ``planner.stl.Summary`` with the node as batch axis) when the formula is incremental and the history long
    enough, else one Summary object per node."""

    def __init__(self, rule: CompiledRule, history: Array, n_nodes: int, traffic: Array | None = None) -> None:
        self.rule = rule
        root = rule.summarize(history, traffic)
        #: the highest robustness any continuation of the history can reach (<= 0: decided violated)
        self.best_case = float(rule.compiled.best_case(root))
        self.arrays = root.coef is not None
        self.objects: list[Summary | None] = []
        if root.coef is not None:
            self.coef = np.zeros((n_nodes,) + root.coef.shape)
            self.tail = np.zeros((root.leaves.shape[0], n_nodes) + root.leaves.shape[1:])
            self.coef[ROOT_INDEX] = root.coef
            self.tail[:, ROOT_INDEX] = root.leaves
        else:
            self.objects = [None] * n_nodes
            self.objects[ROOT_INDEX] = root

    def _batch(self, idx: NDArray[np.int64]) -> Summary:
        return Summary(0, self.coef[idx], self.tail[:, idx])

    def extend(self, parents: NDArray[np.int64], idx: NDArray[np.int64], leaves: Array) -> None:
        """Summaries of the new nodes ``idx`` (B,): their parents' followed by segments whose leaf values are
        ``leaves`` (L, B, T)."""
        compiled = self.rule.compiled
        if self.arrays:
            new = compiled.extend(self._batch(parents), leaves)
            assert new.coef is not None
            self.coef[idx] = new.coef
            self.tail[:, idx] = new.leaves
            return
        for b, (p, i) in enumerate(zip(parents, idx, strict=True)):
            parent = self.objects[int(p)]
            assert parent is not None
            self.objects[int(i)] = compiled.extend(parent, leaves[:, b])

    def children(self, idx: NDArray[np.int64], leaves: Array) -> Array:
        """(B, A) robustness of each node's trace followed by each child's samples, whose leaf values are
        ``leaves`` (L, B, A, T)."""
        compiled = self.rule.compiled
        if self.arrays:
            return compiled.children(self._batch(idx), leaves)
        out = np.empty(leaves.shape[1:3])
        for b, i in enumerate(idx):
            summary = self.objects[int(i)]
            assert summary is not None
            out[b] = compiled.children(summary, leaves[:, b])
        return out


@dataclass
class Tree:
    """The search tree as arrays. N nodes, A actions.

    state (N, 6): node states (end of the primitive that led there); parent, action, depth (N,): links
    (NO_PARENT / -1 at the root); node_value (N,): value estimate of the node; node_visits (N,);
    visits (N, A), value_sum (N, A), prior (N, A), h_init (N, A) (normalised robustness of each child's trace),
    h_sum (N, A), rho (N, A) (raw robustness of each child's trace, metres), rules_kept (N, A) (every rule the
    flown history has not already decided violated holds on the child's trace), child (N, A) (node index or
    UNEXPANDED), child_event (N, A) (event code of the child's samples, airfield.EVENT_NONE when none),
    child_state (N, A, 6); tiebreak (N, A): tiny seeded noise that breaks ties in U; base (N, A) = Q + c2 * H +
    tiebreak and explore (N, A) = c1 * P / (1 + N(s, a)), both kept up to date by the backup (and the virtual
    loss) so that selection is two vector operations. ``tracks`` keep, per rule, the prefix summary of the trace
    ending at each node. ``edge_visits``, ``edge_value_sum``, ``edge_h_sum``, ``edge_h_init``, ``edge_prior``,
    ``edge_tiebreak``, ``edge_base`` and ``edge_explore`` are flat (N * A,) views of those arrays, indexed by
    ``edges`` (node * A + action): the backup and the virtual loss read and write a path's edges through them,
    with one index array instead of two (which numpy handles several times faster).
    """

    state: Array
    parent: NDArray[np.int64]
    action: NDArray[np.int64]
    depth: NDArray[np.int64]
    node_value: Array
    node_visits: NDArray[np.int64]
    visits: NDArray[np.int64]
    value_sum: Array
    prior: Array
    h_init: Array
    h_sum: Array
    rho: Array
    rules_kept: NDArray[np.bool_]
    child: NDArray[np.int64]
    child_event: NDArray[np.int64]
    child_state: Array
    tiebreak: Array
    base: Array
    explore: Array
    tracks: list[RuleTrack] = field(default_factory=list)
    size: int = 0
    edge_visits: NDArray[np.int64] = field(init=False, repr=False)
    edge_value_sum: Array = field(init=False, repr=False)
    edge_h_sum: Array = field(init=False, repr=False)
    edge_h_init: Array = field(init=False, repr=False)
    edge_prior: Array = field(init=False, repr=False)
    edge_tiebreak: Array = field(init=False, repr=False)
    edge_base: Array = field(init=False, repr=False)
    edge_explore: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("visits", "value_sum", "h_sum", "h_init", "prior", "tiebreak", "base", "explore"):
            setattr(self, f"edge_{name}", getattr(self, name).reshape(-1))  # a view: the arrays are contiguous

    @classmethod
    def allocate(cls, n_nodes: int, n_actions: int) -> Tree:
        na = (n_nodes, n_actions)
        return cls(
            state=np.zeros((n_nodes, STATE_DIM)),
            parent=np.full(n_nodes, NO_PARENT, dtype=np.int64),
            action=np.full(n_nodes, -1, dtype=np.int64),
            depth=np.zeros(n_nodes, dtype=np.int64),
            node_value=np.zeros(n_nodes),
            node_visits=np.zeros(n_nodes, dtype=np.int64),
            visits=np.zeros(na, dtype=np.int64),
            value_sum=np.zeros(na),
            prior=np.zeros(na),
            h_init=np.zeros(na),
            h_sum=np.zeros(na),
            rho=np.zeros(na),
            rules_kept=np.zeros(na, dtype=bool),
            child=np.full(na, UNEXPANDED, dtype=np.int64),
            child_event=np.full(na, airfield.EVENT_NONE, dtype=np.int64),
            child_state=np.zeros(na + (STATE_DIM,)),
            tiebreak=np.zeros(na),
            base=np.zeros(na),
            explore=np.zeros(na),
        )

    def edges(self, nodes: NDArray[np.int64], actions: NDArray[np.int64]) -> NDArray[np.int64]:
        """Flat edge indices (node * A + action) into the ``edge_*`` views."""
        return nodes * self.visits.shape[1] + actions

    def q(self, node: int) -> Array:
        """(A,) mean backed-up value per edge; unvisited edges count as the node's own value."""
        n = self.visits[node]
        return np.where(n > 0, self.value_sum[node] / np.maximum(n, 1), self.node_value[node])

    def h(self, node: int) -> Array:
        """(A,) mean normalised robustness per edge; unvisited edges use their own child's value."""
        n = self.visits[node]
        return np.where(n > 0, self.h_sum[node] / np.maximum(n, 1), self.h_init[node])


@dataclass(frozen=True)
class TreeSnapshot:
    """A plain record of a tree for logs and plots. n nodes.

    position (n, 3): x, y, z (m, runway frame, MSL); parent, action (n,) (-1 at the root); visits (n,);
    q, prior, h (n,): of the edge into each node (0 at the root); root_u (A,): the selection score of each root
    action at the end; root_visits, root_q, root_h, root_prior, root_rho (A,).
    """

    position: Array
    parent: NDArray[np.int64]
    action: NDArray[np.int64]
    visits: NDArray[np.int64]
    q: Array
    prior: Array
    h: Array
    root_u: Array
    root_visits: NDArray[np.int64]
    root_q: Array
    root_h: Array
    root_prior: Array
    root_rho: Array

    def to_dict(self) -> dict[str, Any]:
        def clean(a: NDArray[Any]) -> list[Any]:
            return [None if isinstance(v, float) and not math.isfinite(v) else v for v in a.tolist()]

        return {k: (clean(v) if v.ndim == 1 else [clean(r) for r in v]) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class SearchResult:
    """What one decision produced. A = number of primitives.

    action: the chosen primitive; visits, q, h, prior, rho (A,) at the root (rho: raw robustness of each root
    child's trace under the conjunction of the rules, metres; nan without rules); rho_by_rule: rule name ->
    (A,) the same per rule; simulations run; elapsed_s wall time; tree: the arrays.
    """

    action: int
    visits: NDArray[np.int64]
    q: Array
    h: Array
    prior: Array
    rho: Array
    rho_by_rule: dict[str, Array]
    simulations: int
    elapsed_s: float
    tree: Tree
    config: SearchConfig

    def snapshot(self) -> TreeSnapshot:
        t = self.tree
        n = t.size
        par = t.parent[:n]
        act = t.action[:n]
        has_parent = par >= 0
        pi = np.where(has_parent, par, 0)
        ai = np.where(has_parent, act, 0)
        edge_visits = np.where(has_parent, t.visits[pi, ai], t.node_visits[:n])
        q = np.where(has_parent, t.value_sum[pi, ai] / np.maximum(t.visits[pi, ai], 1), 0.0)
        h = np.where(has_parent, t.h_sum[pi, ai] / np.maximum(t.visits[pi, ai], 1), 0.0)
        prior = np.where(has_parent, t.prior[pi, ai], 0.0)
        return TreeSnapshot(
            position=t.state[:n, [X, Y, Z]].copy(), parent=par.copy(), action=act.copy(), visits=edge_visits,
            q=q, prior=prior, h=h, root_u=selection_scores(t, ROOT_INDEX, self.config),
            root_visits=self.visits.copy(), root_q=self.q.copy(), root_h=self.h.copy(),
            root_prior=self.prior.copy(), root_rho=self.rho.copy(),
        )


#: What a virtual loss changed on one path, to undo it: nodes, edges (``Tree.edges``), and the edges' visits, value
#: sums, robustness sums, selection bases and exploration terms before it.
_Undo = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], Array, Array, Array, Array]


def _up_to_event(kids: Array, at: NDArray[np.int64]) -> tuple[Array, NDArray[np.int64] | None]:
    """Children's samples (B, A, T, 6) scored up to their first event: each sample after index ``at`` (B, A) (-1
    for no event) repeats the event sample. For formulas whose intervals all start at 0 this gives exactly the
    robustness of the trace cut at the event (``planner.stl.stages.exact_when_padded``); the shipped rules are
    such formulas, and ``Search`` does not cut when a rule is not. Also returns which sample each one repeats
    (B, A, T), None when nothing was cut (the traffic is taken at the same times)."""
    if not np.any(at >= 0):
        return kids, None
    t = np.arange(kids.shape[2])
    last = np.where(at >= 0, at, kids.shape[2] - 1)
    src = np.minimum(t[None, None, :], last[..., None])  # (B, A, T)
    return np.take_along_axis(kids, src[..., None], axis=2), src


def selection_scores(tree: Tree, node: int, config: SearchConfig) -> Array:
    """U(s, a) for every action of ``node``, exactly as selection maximises it: (A,).

    ``tree.base`` holds Q + c2 H + tiebreak and ``tree.explore`` c1 P / (1 + N(s, a)) per edge (kept up to date
    by the backup, see ``Tree``), so this is base + c1 P sqrt(N(s)) / (1 + N(s, a)); ``Search`` selects with
    this function and the snapshot logs it."""
    return tree.base[node] + math.sqrt(max(int(tree.node_visits[node]), 1)) * tree.explore[node]


class Search:
    """One search problem: a scenario with its policy, value, rules and primitive library.

    ``rules`` may be empty (no STL term); with ``config.c2 == 0`` the rules are not evaluated inside the search
    but the root children's robustness is still reported.
    """

    def __init__(self, scenario: airfield.Scenario, policy: Policy, value: ValueFunction,
                 library: PrimitiveLibrary, rules: Sequence[CompiledRule], config: SearchConfig,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.scenario = scenario
        self.policy = policy
        self.value_fn = value
        self.library = library
        self.rules = tuple(rules)
        self.config = config
        self.clock = clock
        self.goal_code = scenario.goal_index
        self.shaping = Shaping.of(self.rules, config.robustness_scale_m)
        self._bank = LeafBank(self.shaping.terms)
        #: Children meeting an event are scored up to it only where that is exact (see ``_up_to_event``); a rule
        #: with a delayed interval ("eventually[5,10]") is scored on all the child's samples instead.
        self._cut_at_events = all(exact_when_padded(r.compiled.formula) for r in self.rules)
        #: (R,) rules still open at the root of the current search (not decided violated by the history).
        self._open = np.ones(len(self.rules), dtype=bool)
        #: The shaping terms of the hard rules (``CompiledRule.hard``: each is its rule's only term).
        self._hard_terms = [(int(self.shaping.full[k]), r.hard_margin) for k, r in enumerate(self.rules) if r.hard]
        self._reads_traffic = self._bank.reads_traffic
        #: The other traffic of the current search (when a rule reads it), and the time the root's history ends at.
        self._traffic: TrafficForecast | None = None
        self._t_root = 0
        #: The primitives the flight may still fly from the root of the current search (None: no limit).
        self._steps_left: int | None = None

    def _traffic_at(self, tree: Tree, nodes: NDArray[np.int64], n_samples: int,
                    src: NDArray[np.int64] | None = None) -> Array | None:
        """(K, B, 1 or A, T, 4) the traffic at the times of the samples that follow each of ``nodes`` (B,) (``src``
        (B, A, T): the sample each one repeats, see ``_up_to_event``); None when no rule reads it."""
        if self._traffic is None:
            return None
        end = self._t_root + n_samples * tree.depth[nodes]  # (B,) the time each node's trace ends at
        offset = np.arange(n_samples)[None, None, :] if src is None else src
        return self._traffic.positions(end[:, None, None] + 1 + offset)

    # -- the steps ------------------------------------------------------------------------------------------
    def _leaf_value(self, event: int, rules_kept: bool, use_stl: bool, depth: int) -> float:
        """The value a terminal child at ``depth`` backs up: the goal value for the wanted goal (in STL mode only
        when its trace keeps every rule still open, ``rules_kept``, or leaves the flight fewer than ``mend_steps``
        primitives; else ``violated_goal_value``), the fail value for any other event."""
        cfg = self.config
        if event != self.goal_code:
            return cfg.fail_value
        if not use_stl or cfg.c2 == 0 or rules_kept:
            return cfg.goal_value
        if self._steps_left is not None and self._steps_left - depth < cfg.mend_steps:
            return cfg.goal_value
        return cfg.violated_goal_value

    def _expand(self, tree: Tree, idx: NDArray[np.int64], states: Array, histories: Array,
                rng: np.random.Generator, use_stl: bool) -> Array | None:
        """Fill the nodes ``idx`` (B,) at ``states`` (B, 6): their children's samples and events, the children's
        robustness (from the nodes' prefix summaries in ``tree.tracks``, one per shaping term), the prior from
        ``histories`` (B, T, 6) and the value. Returns the (R, B, A) robustness per rule when ``use_stl``."""
        cfg = self.config
        relative = self.library.relative(states)  # shared by the rollout and the prior
        kids = self.library.rollout(states, relative=relative)  # (B, A, T, 6)
        events, at = airfield.first_event(kids)
        tree.state[idx] = states
        tree.child_event[idx] = events
        ends = kids[:, :, -1, :]
        tree.child_state[idx] = ends
        by_rule = None
        if use_stl and tree.tracks:
            scored, src = _up_to_event(kids, at) if self._cut_at_events else (kids, None)
            traffic = self._traffic_at(tree, idx, kids.shape[2], src)
            bank = self._bank.values(scored, traffic)
            by_term = np.stack([track.children(idx, leaves) for track, leaves
                                in zip(tree.tracks, bank, strict=True)])  # (T, B, A)
            by_rule = by_term[self.shaping.full]
            if self.config.c2 > 0 and self._hard_terms:
                broke = np.zeros(events.shape, dtype=bool)
                for k, margin in self._hard_terms:  # always(phi) on the child's own samples
                    broke |= self.shaping.terms[k].compiled.robustness_leaves(bank[k]) <= margin
                tree.child_event[idx] = np.where(broke & (events == airfield.EVENT_NONE), BROKE_HARD_RULE, events)
            tree.rho[idx] = by_rule.min(axis=0)
            tree.rules_kept[idx] = np.all((by_rule > 0) | ~self._open[:, None, None], axis=0)
            tree.h_init[idx] = self.shaping.h(by_term)
        else:
            tree.rho[idx] = np.nan
        if self._steps_left is not None:  # the flight's last primitive: ending without an event is a failure
            last = tree.depth[idx] + 1 >= self._steps_left
            if np.any(last):
                ev = tree.child_event[idx]
                tree.child_event[idx] = np.where(last[:, None] & (ev == airfield.EVENT_NONE), OUT_OF_TIME, ev)
        tree.prior[idx] = self.policy.prior(histories, self.scenario, ends=ends, relative=relative)
        tree.explore[idx] = cfg.c1 * tree.prior[idx]
        tree.node_value[idx] = cfg.value_scale * self.value_fn.value(states, self.scenario)
        tree.tiebreak[idx] = rng.random((idx.size, self.library.n_actions)) * 1e-9
        base = tree.node_value[idx][:, None] + tree.tiebreak[idx]
        if use_stl and cfg.c2 > 0:
            base = base + cfg.c2 * tree.h_init[idx]
        tree.base[idx] = base
        return by_rule

    def _simulate(self, tree: Tree) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Walk down by U from the root to an unexpanded or terminal edge: the path's nodes and actions (L,),
        ending at that edge."""
        cfg = self.config
        child, child_event = tree.child, tree.child_event
        node = ROOT_INDEX
        nodes: list[int] = []
        acts: list[int] = []
        while True:
            a = int(selection_scores(tree, node, cfg).argmax())
            nodes.append(node)
            acts.append(a)
            if child_event[node, a] != airfield.EVENT_NONE:
                break
            nxt = int(child[node, a])
            if nxt == UNEXPANDED:
                break
            node = nxt
        return np.array(nodes, dtype=np.int64), np.array(acts, dtype=np.int64)

    def _backup(self, tree: Tree, nodes: NDArray[np.int64], acts: NDArray[np.int64], value: float,
                h: float) -> None:
        """Add one visit with ``value`` and robustness term ``h`` to every edge of a path (its nodes are
        distinct, so the edges can be updated as one vector)."""
        e = tree.edges(nodes, acts)
        n = tree.edge_visits[e] + 1
        tree.edge_visits[e] = n
        tree.edge_explore[e] = self.config.c1 * tree.edge_prior[e] / (1.0 + n)
        vs = tree.edge_value_sum[e] + value
        hs = tree.edge_h_sum[e] + h
        tree.edge_value_sum[e] = vs
        tree.edge_h_sum[e] = hs
        tree.edge_base[e] = vs / n + self.config.c2 * hs / n + tree.edge_tiebreak[e]
        tree.node_visits[nodes] += 1

    def _virtual_loss(self, tree: Tree, nodes: NDArray[np.int64], acts: NDArray[np.int64], undo: list[_Undo]) -> None:
        """Count a path as visited once more, with its current mean values, until the batch is expanded, so
        that the next selections of the batch see a smaller exploration bonus there; remember how to undo."""
        e = tree.edges(nodes, acts)
        n = tree.edge_visits[e]
        vs = tree.edge_value_sum[e]
        hs = tree.edge_h_sum[e]
        undo.append((nodes, e, n, vs, hs, tree.edge_base[e], tree.edge_explore[e]))
        seen = n > 0
        grow = (n + 1) / np.where(seen, n, 1)
        # an unvisited edge keeps the values it is selected with (node value, own robustness)
        tree.edge_value_sum[e] = np.where(seen, vs * grow, tree.node_value[nodes])
        tree.edge_h_sum[e] = np.where(seen, hs * grow, tree.edge_h_init[e])
        tree.edge_visits[e] = n + 1
        tree.edge_explore[e] = self.config.c1 * tree.edge_prior[e] / (2.0 + n)
        tree.node_visits[nodes] += 1

    @staticmethod
    def _undo(tree: Tree, undo: list[_Undo]) -> None:
        for nodes, e, n, vs, hs, base, explore in reversed(undo):
            tree.edge_visits[e] = n
            tree.edge_explore[e] = explore
            tree.edge_value_sum[e] = vs
            tree.edge_h_sum[e] = hs
            tree.edge_base[e] = base
            tree.node_visits[nodes] -= 1

    # -- the loop -------------------------------------------------------------------------------------------
    def run(self, history: Array, seed: int | None = None, stop: Callable[[], bool] | None = None,
            traffic: TrafficForecast | None = None, steps_left: int | None = None) -> SearchResult:
        """Search from the last state of ``history`` (T, 6) 1 Hz flown samples (T >= 1). ``stop``, checked
        between batches, ends the search early (e.g. when someone else takes control of the aircraft);
        ``traffic``: the other aircraft on the history's clock, for the rules that read a separation signal
        (without it they see none); ``steps_left``: the primitives the flight may still fly, this one included
        (None: no limit; see ``OUT_OF_TIME``)."""
        history = np.asarray(history, dtype=float)
        if history.ndim != 2 or history.shape[1] != STATE_DIM or history.shape[0] < 1:
            raise ConfigError(f"history must be (T >= 1, {STATE_DIM}) samples, got shape {history.shape}")
        if steps_left is not None and (not isinstance(steps_left, int) or steps_left < 1):
            raise ConfigError(f"steps_left must be a positive integer, got {steps_left!r}")
        self._steps_left = steps_left
        cfg = self.config
        rng = np.random.default_rng(seed)
        start = self.clock()
        deadline = None if cfg.budget_s is None else start + cfg.budget_s
        limit = cfg.simulations if cfg.simulations is not None else cfg.max_nodes - 1
        limit = min(limit, cfg.n_nodes - 1)
        tree = Tree.allocate(cfg.n_nodes, self.library.n_actions)
        use_stl_inside = cfg.c2 > 0 and bool(self.rules)
        self._traffic = traffic if self._reads_traffic else None
        self._t_root = history.shape[0] - 1
        past = None if self._traffic is None else self._traffic.positions(np.arange(history.shape[0]), False)
        tree.tracks = [RuleTrack(term, history, cfg.n_nodes, past if term.reads_traffic else None)
                       for term in self.shaping.terms]
        self._open = np.array([tree.tracks[i].best_case > 0 for i in self.shaping.full], dtype=bool)
        # The root's children are always scored, so that a run without the STL term still reports robustness.
        root_rho = self._expand(tree, np.array([ROOT_INDEX]), history[-1][None], history[None, -20:], rng,
                                bool(self.rules))
        if not use_stl_inside:
            tree.h_init[ROOT_INDEX] = 0.0
            tree.base[ROOT_INDEX] = tree.node_value[ROOT_INDEX] + tree.tiebreak[ROOT_INDEX]
        tree.size = 1
        sims = 0
        while sims < limit:
            if deadline is not None and sims > 0 and self.clock() >= deadline:
                break
            if stop is not None and stop():
                break
            sims += self._batch(tree, min(cfg.batch, limit - sims), rng, use_stl_inside)
        elapsed = self.clock() - start
        visits = tree.visits[ROOT_INDEX].copy()
        action = self._act(tree, visits, rng)
        rho_by_rule = ({r.name: root_rho[k, 0].copy() for k, r in enumerate(self.rules)}
                       if root_rho is not None else {})
        return SearchResult(action=action, visits=visits, q=tree.q(ROOT_INDEX), h=tree.h(ROOT_INDEX),
                            prior=tree.prior[ROOT_INDEX].copy(), rho=tree.rho[ROOT_INDEX].copy(),
                            rho_by_rule=rho_by_rule, simulations=sims, elapsed_s=elapsed, tree=tree, config=cfg)

    def _batch(self, tree: Tree, k: int, rng: np.random.Generator, use_stl: bool) -> int:
        """Run ``k`` simulations: select k paths (virtual loss in between), expand their new nodes together,
        then back every path up. Returns k."""
        paths: list[tuple[NDArray[np.int64], NDArray[np.int64]]] = []
        pending: dict[tuple[int, int], int] = {}
        undo: list[_Undo] = []
        for j in range(k):
            nodes, acts = self._simulate(tree)
            paths.append((nodes, acts))
            node, a = int(nodes[-1]), int(acts[-1])
            if tree.child_event[node, a] == airfield.EVENT_NONE and (node, a) not in pending:
                pending[(node, a)] = tree.size + len(pending)
            if j < k - 1:
                self._virtual_loss(tree, nodes, acts, undo)
        self._undo(tree, undo)
        if pending:
            parents = np.array([na[0] for na in pending], dtype=np.int64)
            actions = np.array([na[1] for na in pending], dtype=np.int64)
            idx = np.array(list(pending.values()), dtype=np.int64)
            tree.size += idx.size
            tree.child[parents, actions] = idx
            tree.parent[idx] = parents
            tree.action[idx] = actions
            tree.depth[idx] = tree.depth[parents] + 1
            segments = self.library.rollout_each(tree.state[parents], actions)  # (B, T, 6)
            if use_stl:
                traffic = self._traffic_at(tree, parents, segments.shape[1])
                if traffic is not None:
                    traffic = traffic[:, :, 0]  # (K, B, T, 4), like the segments
                for track, leaves in zip(tree.tracks, self._bank.values(segments, traffic), strict=True):
                    track.extend(parents, idx, leaves)
            self._expand(tree, idx, tree.child_state[parents, actions], segments, rng, use_stl)
        for nodes, acts in paths:
            node, a = int(nodes[-1]), int(acts[-1])
            event = int(tree.child_event[node, a])
            h_leaf = float(tree.h_init[node, a]) if use_stl else 0.0
            if event != airfield.EVENT_NONE:
                value = self._leaf_value(event, bool(tree.rules_kept[node, a]), use_stl, int(tree.depth[node]) + 1)
            else:
                value = float(tree.node_value[tree.child[node, a]])
            self._backup(tree, nodes, acts, value, h_leaf)
        return k

    def _act(self, tree: Tree, visits: NDArray[np.int64], rng: np.random.Generator) -> int:
        if visits.sum() == 0:
            weights = tree.prior[ROOT_INDEX]
        else:
            weights = visits.astype(float)
        if self.config.temperature == 0.0:
            best = np.flatnonzero(weights == weights.max())
            q = tree.q(ROOT_INDEX)[best]
            return int(best[int(np.argmax(q))])
        return int(rng.choice(weights.size, p=weights / weights.sum()))
