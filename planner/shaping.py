"""How the search turns the rules' robustness into its STL term H: search-side shaping, documented in the README.

The robustness of a rule stays exactly rtamt's (``planner.stl``); the search only decides how to *weigh* it:

- **Stage credit.** A rule with sequenced eventualities (``planner.stl.stages``: downwind, then base, then final)
  is scored by all its stage prefixes, so that a partial trace earns credit for the stages it has already flown:
  a compliant aircraft on downwind (prefix 1 satisfied) scores above a straight-in 4 km out on final (no prefix
  satisfied), although the rule's own robustness can be the same for both. A rule without stages has one prefix,
  itself.
- **Normalisation without saturation.** Each prefix's robustness rho becomes a credit in (0, 1]:
  ``credit(rho) = 1 / (1 + max(-rho, 0) / scale)``, 1 once the prefix holds, 1/2 at rho = -scale, about
  scale / |rho| far away: it never saturates (at 10 km with a 1 km scale a kilometre still changes it by 10 %),
  and it is continuous in rho, so H is continuous in the trace. ``scale`` is the rule's ``robustness_scale``
  (the search's ``robustness_scale_m`` when the file gives none).
- A rule's term is ``2 * mean(credit over its K prefixes) - 1`` in (-1, 1]: it rises by 2 / K with each stage
  flown, is 1 exactly when the rule holds, and H is the mean over the scenario's rules.

The other two pieces of shaping live in ``planner.search``: a child that meets an event (the goal, the ground,
the boundary) is scored on its samples up to the event, and in STL mode reaching the wanted goal with a rule
violated backs up ``SearchConfig.violated_goal_value`` instead of the goal value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planner.rules import CompiledRule

Array = NDArray[np.float64]


def credit(rho: Array, scale: float | Array) -> Array:
    """Credit in (0, 1] of robustness ``rho`` (any shape): 1 where rho >= 0, 1 / (1 + |rho| / scale) below."""
    return 1.0 / (1.0 + np.maximum(-np.asarray(rho, dtype=float), 0.0) / scale)


@dataclass(frozen=True)
class Shaping:
    """The terms the search evaluates for a scenario's rules and how they combine into H.

    ``terms`` are every rule's stage prefixes, rule by rule (``CompiledRule.stages``); ``rule_of`` (T,) the rule
    index of each term; ``full`` (R,) the index of each rule's last term (the rule itself); ``scales`` (T,) the
    normalisation scale of each term; ``weights`` (T,) 1 / (K_r * R), so that H = 2 * sum(weights * credit) - 1.
    """

    terms: tuple[CompiledRule, ...]
    rule_of: NDArray[np.int64]
    full: NDArray[np.int64]
    scales: Array
    weights: Array

    @classmethod
    def of(cls, rules: Sequence[CompiledRule], default_scale: float) -> Shaping:
        terms: list[CompiledRule] = []
        rule_of: list[int] = []
        full: list[int] = []
        weights: list[float] = []
        for r, rule in enumerate(rules):
            stages = rule.stages
            terms.extend(stages)
            rule_of.extend([r] * len(stages))
            weights.extend([1.0 / (len(stages) * len(rules))] * len(stages))
            full.append(len(terms) - 1)
        scales = [t.robustness_scale or default_scale for t in terms]
        return cls(tuple(terms), np.array(rule_of, dtype=np.int64), np.array(full, dtype=np.int64),
                   np.array(scales, dtype=float), np.array(weights, dtype=float))

    def h(self, by_term: Array) -> Array:
        """H (...) in (-1, 1] from the robustness of every term, ``by_term`` (T, ...)."""
        shape = (-1,) + (1,) * (np.ndim(by_term) - 1)
        c = credit(by_term, self.scales.reshape(shape))
        return 2.0 * np.tensordot(self.weights, c, axes=1) - 1.0
