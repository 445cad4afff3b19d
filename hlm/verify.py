"""Independent verification of every planner answer.

Shares no code with `hlm.synthesis`: it rebuilds the Markov chain a meta-policy induces on
the HLM and solves its linear system (I - P_TT) x = b for the reach probabilities, after the
usual model-checking precomputation of the states that cannot reach the goal (x = 0 there,
which keeps the system nonsingular). A meta-policy picks one subtask per state, so each row
of the system has one off-diagonal entry, and the states that reach the goal form a tree
into it: ordered as the precomputation finds them (goal outward), the system is triangular
and is solved exactly by substitution, x_s = p_s x_next(s). A failed check raises
`VerificationError`, never a silent answer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from vcrl.hlm.errors import VerificationError
from vcrl.hlm.model import Hlm

if TYPE_CHECKING:
    from vcrl.hlm.synthesis import Decomposition, MaxReach

TOLERANCE = 1e-9
"""Slack allowed for rounding in every comparison."""
BOUND_TOLERANCE = 1e-12
"""Rounding allowed on the box phat <= p <= 1."""


def _fail(what: str) -> VerificationError:
    msg = f"verification failed: {what}"
    return VerificationError(msg)


def _policy_edges(hlm: Hlm, meta_policy: Mapping[str, str]) -> dict[str, tuple[str, str]]:
    """State -> (subtask, its successor), checking each choice is available there."""
    by_id = {c.id: c for c in hlm.subtasks}
    edges = {}
    for state, subtask_id in meta_policy.items():
        c = by_id.get(subtask_id)
        if c is None or state not in c.sources:
            raise _fail(f"the meta-policy runs {subtask_id!r} in state {state!r}, where it is not available")
        edges[state] = (subtask_id, c.target)
    return edges


def induced_reach(hlm: Hlm, meta_policy: Mapping[str, str], probabilities: Mapping[str, float]) -> dict[str, float]:
    """P(reach goal) from every state of the Markov chain the meta-policy induces (linear system)."""
    edges = _policy_edges(hlm, meta_policy)
    # Prob0: states with no positive-probability route to the goal reach it with probability 0.
    into: dict[str, list[str]] = {}
    for state, (subtask_id, target) in edges.items():
        if probabilities[subtask_id] > 0.0:
            into.setdefault(target, []).append(state)
    reach = dict.fromkeys(hlm.states, 0.0)
    reach[hlm.goal] = 1.0
    # Each state is found from its one successor, which is solved already: back substitution.
    solved, frontier = {hlm.goal}, [hlm.goal]
    while frontier:
        target = frontier.pop()
        for state in into.get(target, ()):
            if state not in solved:
                solved.add(state)
                reach[state] = probabilities[edges[state][0]] * reach[target]
                frontier.append(state)
    return reach


def _follow(hlm: Hlm, meta_policy: Mapping[str, str]) -> list[str]:
    edges = _policy_edges(hlm, meta_policy)
    path, seen, state = [], {hlm.initial}, hlm.initial
    while state != hlm.goal and state in edges:
        subtask_id, state = edges[state]
        path.append(subtask_id)
        if state in seen:
            raise _fail(f"the meta-policy loops back to state {state!r}")
        seen.add(state)
    return path


def _check_path(hlm: Hlm, meta_policy: Mapping[str, str], path: Sequence[str]) -> None:
    followed = _follow(hlm, meta_policy)
    if followed != list(path):
        raise _fail(f"the meta-policy runs {followed} from the initial state, the answer says {list(path)}")


def optimistic(hlm: Hlm) -> dict[str, float]:
    """p_c = 1 for trainable subtasks, phat_c for exhausted ones (recomputed here on purpose)."""
    return {c.id: (c.p_hat if c.exhausted else 1.0) for c in hlm.subtasks}


def verify_max_reach(hlm: Hlm, result: MaxReach, probabilities: Mapping[str, float] | None = None) -> None:
    """The policy reaches `result.reach`, and the values are a Bellman upper bound equal to it."""
    p = dict(probabilities) if probabilities is not None else {c.id: c.p_hat for c in hlm.subtasks}
    if any(abs(result.probabilities[c] - p[c]) > 0.0 for c in p):
        raise _fail("the max-reach answer was computed for other probabilities")
    v = result.values
    if v[hlm.goal] != 1.0 or any(not 0.0 <= v[s] <= 1.0 for s in hlm.states):
        raise _fail("the max-reach values are not probabilities with V(goal) = 1")
    for c in hlm.subtasks:
        for source in c.sources:
            if v[source] + TOLERANCE < p[c.id] * v[c.target]:
                raise _fail(f"V({source}) < p({c.id}) V({c.target}): the values are no upper bound")
    _check_path(hlm, result.meta_policy, result.path)
    reach = induced_reach(hlm, result.meta_policy, p)[hlm.initial]
    if abs(reach - result.reach) > TOLERANCE or reach < v[hlm.initial] - TOLERANCE:
        raise _fail(
            f"the max-reach policy reaches {reach!r}, the answer says {result.reach!r} "
            f"and the bound {v[hlm.initial]!r}"
        )


def verify_decomposition(hlm: Hlm, result: Decomposition) -> None:
    """Re-check a requirement decomposition from the HLM alone."""
    verify_max_reach(hlm, result.best, optimistic(hlm))
    _check_path(hlm, result.meta_policy, result.path)
    if set(result.meta_policy) - set(_states_along(hlm, result.path)):
        raise _fail("the meta-policy chooses in states off its path")
    tau = result.threshold
    if result.objective is None:
        if result.best.reach >= tau or result.feasible or result.required:
            raise _fail(f"called infeasible although the best reach {result.best.reach!r} meets {tau!r}")
        reach = induced_reach(hlm, result.meta_policy, optimistic(hlm))[hlm.initial]
        if abs(reach - result.predicted_reach) > TOLERANCE:
            raise _fail(f"the best meta-policy reaches {reach!r}, the answer says {result.predicted_reach!r}")
        return
    if set(result.required) != set(result.path):
        raise _fail(f"specifications for {sorted(result.required)}, the path is {list(result.path)}")
    by_id = {c.id: c for c in hlm.subtasks}
    total = 0.0
    total_slack = 0.0
    for subtask_id, p in result.required.items():
        c = by_id[subtask_id]
        if not c.p_hat - BOUND_TOLERANCE <= p <= 1.0 + BOUND_TOLERANCE:
            raise _fail(f"required p({subtask_id}) = {p!r} lies outside [{c.p_hat!r}, 1]")
        total += p - c.p_hat
        excess = max(0.0, p - c.p_hat) if c.exhausted else 0.0
        if abs(result.slack.get(subtask_id, 0.0) - excess) > TOLERANCE:
            raise _fail(f"slack of {subtask_id!r} is {result.slack.get(subtask_id, 0.0)!r}, expected {excess!r}")
        total_slack += excess
    if math.isinf(result.slack_penalty):
        if total_slack > BOUND_TOLERANCE:
            raise _fail(f"exhausted subtasks asked beyond their estimates: {dict(result.slack)}")
        objective = total
    else:
        objective = total + result.slack_penalty * total_slack
    if abs(objective - result.objective) > TOLERANCE * max(1.0, abs(objective)):
        raise _fail(f"the objective recomputes to {objective!r}, the answer says {result.objective!r}")
    if result.lower_bound is None or result.lower_bound > result.objective + TOLERANCE:
        raise _fail(f"lower bound {result.lower_bound!r} above the objective {result.objective!r}")
    if result.feasible != (not result.slack):
        raise _fail("feasible must mean: met without asking exhausted subtasks beyond their estimates")
    p_all = {c.id: c.p_hat for c in hlm.subtasks}
    p_all.update(result.required)
    reach = induced_reach(hlm, result.meta_policy, p_all)[hlm.initial]
    if abs(reach - result.predicted_reach) > TOLERANCE:
        raise _fail(f"the plan reaches {reach!r}, the answer predicts {result.predicted_reach!r}")
    if reach < tau - TOLERANCE:
        raise _fail(f"the plan reaches {reach!r} < the threshold {tau!r}")


def _states_along(hlm: Hlm, path: Sequence[str]) -> list[str]:
    by_id = {c.id: c for c in hlm.subtasks}
    states = [hlm.initial]
    for subtask_id in path[:-1]:
        states.append(by_id[subtask_id].target)
    return states
