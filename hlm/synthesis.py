"""Synthesis on the HLM: the max-reach meta-policy and the requirement decomposition, both exact.

Requirement decomposition (the reference's bilinear program): choose a
meta-policy and p_c minimising

    sum_c (p_c - phat_c) + M * sum_c slack_c
    s.t. P(reach goal) >= tau = 1 - delta,  phat_c <= p_c <= 1,
         p_c <= phat_c + slack_c, slack_c >= 0   for subtasks whose budget is exhausted.

Why it is solved exactly here:
1. A deterministic meta-policy suffices: for fixed p the max reach is attained by a
   deterministic policy (MDP theory), so any randomised solution can be replaced by a
   deterministic one with the same p, and lowering the p_c it no longer uses only helps.
2. A deterministic policy that reaches the goal follows a simple path of states (a repeated
   state would loop for ever), each subtask at most once, so reach = prod_{c on path} p_c;
   off the path p_c = phat_c costs nothing.
3. For a fixed path, with slack_c = p_c - phat_c on exhausted subtasks, the cost is
   sum w_c (p_c - phat_c) with w_c = 1 (trainable) or 1 + M (exhausted; M = inf pins p_c to
   phat_c). In u = log p this is convex (sum w_c e^u_c s.t. sum u_c >= log tau, box), and the
   KKT conditions give p_c = clip(lambda / w_c, phat_c, 1) for one multiplier lambda: a
   water-filling solution found in closed form by scanning the breakpoints (`solve_path`).
4. Path choice is exact by branch and bound over simple paths from the initial state. Relaxing
   the product constraint with lambda separates it over subtasks:
   h_c(lambda) = min_{phat_c <= p <= 1} w_c (p - phat_c) - lambda log p >= 0, and by weak
   duality f(path) >= lambda log tau + sum_{c on path} h_c(lambda) for every lambda >= 0. For a
   partial path ending in state s the best completion is bounded below by the shortest h-path
   from s to the goal (a relaxation: it may revisit states). The bound of a node is the largest
   over a grid of lambdas (plus the multipliers of good paths). Best-first search stops when the
   smallest open bound reaches the incumbent: that bound is the certificate.

Semantics of `feasible` (the paper: a spent budget adds p_c <= phat_c and re-solves):
- `slack_penalty=inf` (default): exhausted subtasks are pinned to their estimates. Feasible
  iff some meta-policy reaches tau with every trainable subtask at most 1 and every exhausted
  one at its estimate; the best such reach (`best_reach`) comes with a Bellman certificate, so
  an infeasible answer is a proof naming the best reach any meta-policy can get.
- a finite `slack_penalty` M is the reference's relaxed program (it used M = 1e3), always
  solvable when a goal path exists; its exact optimum is returned, `slack` says how far it asks
  exhausted subtasks beyond their estimates, and `feasible` means no slack was needed. (With
  too small an M the relaxed optimum may use slack although `best.reach >= tau`.)
"""

from __future__ import annotations

import heapq
import math
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from vcrl.hlm.model import Hlm, mark_exhausted

REFERENCE_SLACK_PENALTY = 1e3
"""The slack weight M of the reference implementation."""
CERTIFICATE_TOLERANCE = 1e-9
"""An optimum is certified when objective - lower_bound is at most this."""
PRUNE_TOLERANCE = 1e-10
"""Nodes whose bound is within this of the incumbent are not explored (all must be below 1e-9)."""
GAP_TOLERANCE = 1e-12
"""A required p_c more than this above phat_c asks for training."""
FEASIBILITY_TOLERANCE = 1e-12
"""Relative shortfall of a product from tau still accepted (rounding of products and logs)."""
LAMBDA_GRID = 24
"""Multipliers per regime in the branch-and-bound bound."""
PINNED_LAMBDA_MAX = 100.0
"""Largest multiplier pricing the product pinned subtasks lose."""
DIVE_EVERY = 256
"""Every so many nodes, a greedy dive from the best open node looks for a better incumbent."""

FloatArray = npt.NDArray[np.float64]


class PathSolution(NamedTuple):
    probabilities: tuple[float, ...]
    cost: float
    """sum w_c (p_c - phat_c)."""
    level: float
    """The multiplier lambda; 0 when the estimates already reach tau."""


def solve_path(p_hat: Sequence[float], weights: Sequence[float], threshold: float) -> PathSolution | None:
    """Closed-form optimum of min sum w (p - phat) s.t. prod p >= threshold, phat <= p <= 1.

    A weight of inf pins p to phat. Returns None when even p = 1 on every free subtask falls short.
    """
    if threshold <= 0.0 or math.fsum(_log(p) for p in p_hat) >= math.log(threshold):
        return PathSolution(tuple(p_hat), 0.0, 0.0)
    log_tau = math.log(threshold)
    fixed = math.fsum(_log(p) for p, w in zip(p_hat, weights, strict=True) if math.isinf(w))
    if fixed < log_tau + math.log1p(-FEASIBILITY_TOLERANCE):
        return None
    free = [i for i, w in enumerate(weights) if not math.isinf(w)]
    if not free:  # all pinned, short of tau by no more than rounding
        return PathSolution(tuple(p_hat), 0.0, 0.0)
    # G(lam) = fixed + sum_free log clip(lam / w, phat, 1) is continuous and nondecreasing; between
    # breakpoints it is C + m log lam with m subtasks strictly inside their box.
    events = sorted([(weights[i] * p_hat[i], 0, i) for i in free] + [(weights[i], 1, i) for i in free])
    low_sum = math.fsum(math.log(p_hat[i]) for i in free if p_hat[i] > 0.0)
    zeros_low = sum(1 for i in free if p_hat[i] == 0.0)
    inside = 0
    log_w_sum = 0.0
    level = max(weights[i] for i in free)
    for at, kind, i in events:
        if inside and not zeros_low and at > 0.0:
            g = fixed + low_sum + inside * math.log(at) - log_w_sum
            if g >= log_tau:
                level = math.exp((log_tau - fixed - low_sum + log_w_sum) / inside)
                break
        if kind == 0:
            inside += 1
            log_w_sum += math.log(weights[i])
            if p_hat[i] > 0.0:
                low_sum -= math.log(p_hat[i])
            else:
                zeros_low -= 1
        else:
            inside -= 1
            log_w_sum -= math.log(weights[i])
    probabilities = list(p_hat)
    cost = 0.0
    for i in free:
        probabilities[i] = min(1.0, max(p_hat[i], level / weights[i]))
        cost += weights[i] * (probabilities[i] - p_hat[i])
    return PathSolution(tuple(probabilities), cost, level)


def _log(p: float) -> float:
    return math.log(p) if p > 0.0 else -math.inf


@dataclass(frozen=True)
class MaxReach:
    """The optimal deterministic meta-policy for fixed p, with its Bellman certificate."""

    probabilities: Mapping[str, float]
    """The p_c it was computed for."""
    meta_policy: Mapping[str, str]
    """State -> subtask, for every state that reaches the goal with positive probability."""
    path: tuple[str, ...]
    """Subtasks the meta-policy runs from the initial state (a fewest-subtask path if reach is 0)."""
    reach: float
    """prod of p_c along the path: the max reach probability."""
    values: Mapping[str, float]
    """V(s): the max reach from each state. V(goal) = 1 and V(s) >= p_c V(succ(c)) for every
    available c, so V bounds every (even randomised, history-dependent) meta-policy."""


def optimistic_probabilities(hlm: Hlm) -> dict[str, float]:
    """The best p any training can give: 1 for trainable subtasks, phat for exhausted ones."""
    return {c.id: c.p_hat if c.exhausted else 1.0 for c in hlm.subtasks}


def max_reach(hlm: Hlm, probabilities: Mapping[str, float] | None = None) -> MaxReach:
    """The reference's `solve_max_reach_prob_policy`, exactly: a most-reliable-path Dijkstra.

    `probabilities` defaults to the estimates phat_c.
    """
    p = dict(probabilities) if probabilities is not None else {c.id: c.p_hat for c in hlm.subtasks}
    order = {s: i for i, s in enumerate(hlm.states)}
    into: dict[str, list[tuple[str, str]]] = {s: [] for s in hlm.states}
    for c in hlm.subtasks:
        for source in c.sources:
            into[c.target].append((source, c.id))
    values = dict.fromkeys(hlm.states, 0.0)
    values[hlm.goal] = 1.0
    choice: dict[str, str] = {}
    done: set[str] = set()
    heap = [(-1.0, order[hlm.goal], hlm.goal)]
    # Products of numbers in [0, 1] only shrink along a path: Dijkstra applies as to -log p.
    while heap:
        _, _, state = heapq.heappop(heap)
        if state in done:
            continue
        done.add(state)
        for source, subtask_id in into[state]:
            candidate = p[subtask_id] * values[state]
            if source not in done and candidate > values[source]:
                values[source] = candidate
                choice[source] = subtask_id
                heapq.heappush(heap, (-candidate, order[source], source))
    target = {c.id: c.target for c in hlm.subtasks}
    if hlm.initial not in choice:
        # Reach 0: the fewest subtasks to a state that does reach the goal (or to the goal);
        # the states before it reach nothing, so choosing there costs no optimality.
        for state, subtask_id in _fewest_subtasks_to(hlm, set(choice) | {hlm.goal}):
            choice[state] = subtask_id
    path = []
    state = hlm.initial
    while state != hlm.goal:
        path.append(choice[state])
        state = target[choice[state]]
    reach = math.prod(p[c] for c in path)
    return MaxReach(p, choice, tuple(path), reach, values)


def _fewest_subtasks_to(hlm: Hlm, ends: set[str]) -> list[tuple[str, str]]:
    """(state, subtask) steps of a shortest path from the initial state into `ends`."""
    parent: dict[str, tuple[str, str] | None] = {hlm.initial: None}
    queue = deque([hlm.initial])
    end = hlm.goal  # Hlm guarantees the goal is reachable in the graph
    while queue:
        state = queue.popleft()
        if state in ends:
            end = state
            break
        for c in hlm.available(state):
            if c.target not in parent:
                parent[c.target] = (state, c.id)
                queue.append(c.target)
    steps: list[tuple[str, str]] = []
    step = parent[end]
    while step is not None:
        steps.append(step)
        step = parent[step[0]]
    return steps[::-1]


def best_reach(hlm: Hlm) -> MaxReach:
    """The best reach any meta-policy can get if every trainable subtask became perfect."""
    return max_reach(hlm, optimistic_probabilities(hlm))


@dataclass(frozen=True)
class Decomposition:
    """A meta-policy and subtask specifications, with the evidence that they are optimal."""

    threshold: float
    slack_penalty: float
    feasible: bool
    meta_policy: Mapping[str, str]
    """State -> subtask along the path."""
    path: tuple[str, ...]
    required: Mapping[str, float]
    """The specification p_c of each subtask on the path; none when infeasible."""
    slack: Mapping[str, float]
    """p_c - phat_c of exhausted subtasks asked beyond their estimates (finite penalty only)."""
    objective: float | None
    """sum (p_c - phat_c) + M sum slack_c; None when infeasible."""
    lower_bound: float | None
    """Proven lower bound on the objective of every meta-policy."""
    predicted_reach: float
    """HLM reach of the meta-policy with p = required (when infeasible: the best reach)."""
    best: MaxReach
    """The best reach with trainable subtasks perfect: the infeasibility proof when below tau."""
    next_to_train: str | None
    nodes: int
    """Branch-and-bound nodes expanded."""

    @property
    def gap(self) -> float | None:
        if self.objective is None or self.lower_bound is None:
            return None
        return self.objective - self.lower_bound

    @property
    def certified(self) -> bool:
        """The answer is proven: optimal within 1e-9, or infeasible with best reach below tau."""
        if self.objective is None:
            return self.best.reach < self.threshold
        gap = self.gap
        return gap is not None and gap <= CERTIFICATE_TOLERANCE


def next_to_train(hlm: Hlm, path: Sequence[str], required: Mapping[str, float]) -> str | None:
    """The paper's rule: the trainable subtask on the path with the largest p_c - phat_c
    (ties: the earliest on the path); None when every specification is met."""
    best_id, best_gap = None, GAP_TOLERANCE
    for subtask_id in path:
        c = hlm.subtask(subtask_id)
        gap = required[subtask_id] - c.p_hat
        if not c.exhausted and gap > best_gap:
            best_id, best_gap = subtask_id, gap
    return best_id


class _Graph:
    """The HLM as arrays: edges (source state, subtask) sorted by source."""

    def __init__(self, hlm: Hlm, slack_penalty: float) -> None:
        self.index = {s: i for i, s in enumerate(hlm.states)}
        self.initial = self.index[hlm.initial]
        self.goal = self.index[hlm.goal]
        self.ids = [c.id for c in hlm.subtasks]
        self.position = {subtask_id: k for k, subtask_id in enumerate(self.ids)}
        self.p_hat = np.array([c.p_hat for c in hlm.subtasks], dtype=np.float64)
        penalty = 1.0 + slack_penalty
        self.weights = np.array([penalty if c.exhausted else 1.0 for c in hlm.subtasks], dtype=np.float64)
        rows = sorted(
            (self.index[s], self.index[c.target], k) for k, c in enumerate(hlm.subtasks) for s in c.sources
        )
        self.src = np.array([r[0] for r in rows], dtype=np.intp)
        self.tgt = np.array([r[1] for r in rows], dtype=np.intp)
        self.sub = np.array([r[2] for r in rows], dtype=np.intp)
        self.n_states = len(hlm.states)
        # Edge block [first[s], first[s + 1]) leaves state s.
        self.first = np.searchsorted(self.src, np.arange(self.n_states + 1)).astype(np.intp)
        self.sources_with_edges = np.unique(self.src)
        self.reverse_topological = self._reverse_topological()

    def _reverse_topological(self) -> list[int] | None:
        """The states, each after every state it leads to; None when the graph has a cycle."""
        indegree = np.bincount(self.tgt, minlength=self.n_states)
        ready = [int(s) for s in np.flatnonzero(indegree == 0)]
        order: list[int] = []
        while ready:
            state = ready.pop()
            order.append(state)
            a, b = self.first[state], self.first[state + 1]
            for target in self.tgt[a:b].tolist():
                indegree[target] -= 1
                if indegree[target] == 0:
                    ready.append(target)
        return order[::-1] if len(order) == self.n_states else None

    def block(self, state: int) -> tuple[int, int]:
        return int(self.first[state]), int(self.first[state + 1])


def _dual_terms(lams: FloatArray, p_hat: FloatArray, weights: FloatArray) -> FloatArray:
    """h_c(lambda) = min_{phat <= p <= 1} w (p - phat) - lambda log p, shape (lambdas, subtasks)."""
    finite = np.isfinite(weights)
    ratio = lams[:, None] / weights[None, :]
    p = np.minimum(1.0, np.maximum(ratio, p_hat[None, :]))
    raise_cost = np.where(finite, weights, 0.0)[None, :] * (p - p_hat[None, :])
    with np.errstate(divide="ignore"):
        log_p = np.log(p)
    with np.errstate(invalid="ignore"):
        h = raise_cost - lams[:, None] * log_p
    return np.where(np.isnan(h), np.inf, h)


def _distances(graph: _Graph, h_edges: FloatArray) -> FloatArray:
    """Shortest h-distance from every state to the goal, per lambda (one pass over an acyclic graph,
    else Bellman-Ford, vectorised)."""
    k = h_edges.shape[0]
    d = np.full((k, graph.n_states), np.inf)
    d[:, graph.goal] = 0.0
    if graph.src.size == 0:
        return d
    order = graph.reverse_topological
    if order is not None:
        # Acyclic: one pass, targets first; the same sums and minima as Bellman-Ford reaches.
        first, tgt = graph.first, graph.tgt
        for state in order:
            a, b = int(first[state]), int(first[state + 1])
            if b - a == 1:  # one way out (a chain's every state): no reduction to set up
                d[:, state] = np.minimum(d[:, state], h_edges[:, a] + d[:, tgt[a]])
            elif a < b:
                best = np.min(h_edges[:, a:b] + d[:, tgt[a:b]], axis=1)
                d[:, state] = np.minimum(d[:, state], best)
        return d
    starts = graph.first[graph.sources_with_edges]
    for _ in range(graph.n_states):
        candidate = h_edges + d[:, graph.tgt]
        best = np.minimum.reduceat(candidate, starts, axis=1)
        updated = np.minimum(d[:, graph.sources_with_edges], best)
        if np.array_equal(updated, d[:, graph.sources_with_edges]):
            break
        d[:, graph.sources_with_edges] = updated
    return d


class _Search:
    """Best-first branch and bound over simple paths (see the module docstring, point 4)."""

    def __init__(self, graph: _Graph, threshold: float, lams: FloatArray) -> None:
        self.graph = graph
        self.threshold = threshold
        self.log_tau = math.log(threshold)
        self.best_cost = math.inf
        self.best_edges: tuple[int, ...] = ()
        self.best_solution: PathSolution | None = None
        self.min_pruned = math.inf
        self.nodes = 0
        self.evaluated: set[tuple[int, ...]] = set()
        # Feasibility: log of the best product of caps (1, or phat when pinned) from each
        # state to the goal, and the log cap of each edge; a prefix whose caps times the best
        # completion fall short of tau has no feasible completion.
        pinned = np.isinf(graph.weights)
        with np.errstate(divide="ignore"):
            self.log_cap_edges = np.where(pinned, np.log(graph.p_hat), 0.0)[graph.sub]
        self.log_best = _best_log_caps(graph, self.log_cap_edges)
        self.log_tau_floor = self.log_tau + math.log1p(-FEASIBILITY_TOLERANCE)
        self.set_lambdas(lams)

    def set_lambdas(self, lams: FloatArray) -> None:
        """Bound with these multipliers: h per edge and the h-distances to the goal."""
        g = self.graph
        self.lams = lams
        self.lam_log_tau = lams * self.log_tau
        self.h_edges = _dual_terms(lams, g.p_hat, g.weights)[:, g.sub]
        self.d = _distances(g, self.h_edges)

    def evaluate(self, edges: tuple[int, ...]) -> None:
        if edges in self.evaluated:
            return
        self.evaluated.add(edges)
        subs = [int(self.graph.sub[e]) for e in edges]
        solution = solve_path(
            [float(self.graph.p_hat[s]) for s in subs], [float(self.graph.weights[s]) for s in subs], self.threshold
        )
        if solution is not None and solution.cost < self.best_cost:
            self.best_cost, self.best_edges, self.best_solution = solution.cost, edges, solution

    def seed(self) -> None:
        """Incumbents: the shortest h-path for each lambda, when it is simple."""
        g = self.graph
        scores = self.h_edges + self.d[:, g.tgt]
        # Per state, the best edge for every lambda at once: the first edge of its block scoring the
        # block's minimum (np.argmin's pick), over all blocks in two reductions instead of a loop.
        sources = g.sources_with_edges.tolist()
        picks = np.full((self.lams.size, len(sources)), -1, dtype=np.intp)
        if sources:
            starts = g.first[g.sources_with_edges]
            lowest = np.minimum.reduceat(scores, starts, axis=1)
            block_of = np.repeat(np.arange(starts.size), np.diff(np.append(starts, g.src.size)))
            at_lowest = (scores == lowest[:, block_of]) | np.isnan(scores)
            edge_ids = np.broadcast_to(np.arange(g.src.size), scores.shape)
            picks = np.minimum.reduceat(np.where(at_lowest, edge_ids, g.src.size), starts, axis=1)
            picks[~np.isfinite(lowest)] = -1
        column = {state: j for j, state in enumerate(sources)}
        targets = g.tgt.tolist()
        # Lambdas that pick the same edge everywhere walk the same path: each choice once, in lambda order.
        _, first = np.unique(picks, axis=0, return_index=True)
        for k in sorted(first.tolist()):
            choice = picks[k].tolist()
            state, edges, seen = g.initial, [], {g.initial}
            while state != g.goal and state in column:
                e = choice[column[state]]
                if e < 0 or targets[e] in seen:
                    break
                edges.append(e)
                state = targets[e]
                seen.add(state)
            if state == g.goal:
                self.evaluate(tuple(edges))

    def _children(
        self, state: int, h_sum: FloatArray, log_caps: float, visited: int
    ) -> list[tuple[float, int, FloatArray, float]]:
        """(bound, edge, h sum, log caps) of the children that are simple and can still be feasible."""
        g = self.graph
        lo, hi = g.block(state)
        if lo == hi:
            return []
        child_sums = h_sum[:, None] + self.h_edges[:, lo:hi]
        targets = g.tgt[lo:hi]
        bounds = np.max(self.lam_log_tau[:, None] + child_sums + self.d[:, targets], axis=0)
        child_caps = log_caps + self.log_cap_edges[lo:hi]
        feasible = child_caps + self.log_best[targets] >= self.log_tau_floor
        return [
            (float(bounds[j]), lo + j, child_sums[:, j], float(child_caps[j]))
            for j in range(hi - lo)
            if feasible[j] and not visited >> int(targets[j]) & 1
        ]

    def dive(self, state: int, h_sum: FloatArray, log_caps: float, visited: int, chain: _Chain) -> None:
        """Greedy descent along the lowest bounds to the goal: a quick incumbent."""
        g = self.graph
        while True:
            children = self._children(state, h_sum, log_caps, visited)
            if not children:
                return
            _, edge, h_sum, log_caps = min(children, key=lambda child: child[0])
            chain = (edge, chain)
            state = int(g.tgt[edge])
            if state == g.goal:
                self.evaluate(_unchain(chain))
                return
            visited |= 1 << state

    def run(self, node_limit: int | None, deadline: float | None) -> float:
        """Search; returns the proven lower bound on the optimum."""
        g = self.graph
        root_bound = float(np.max(self.lam_log_tau + self.d[:, g.initial]))
        counter = 0
        # (bound, tie, state, sum of h along the prefix, log caps of the prefix, visited states, edges)
        heap: list[tuple[float, int, int, FloatArray, float, int, _Chain]] = [
            (root_bound, counter, g.initial, np.zeros(self.lams.size), 0.0, 1 << g.initial, None)
        ]
        while heap:
            bound, _, state, h_sum, log_caps, visited, chain = heap[0]
            if bound >= self.best_cost - PRUNE_TOLERANCE:
                break
            if (node_limit is not None and self.nodes >= node_limit) or (
                deadline is not None and time.perf_counter() > deadline
            ):
                break
            heapq.heappop(heap)
            if self.nodes % DIVE_EVERY == 0:
                self.dive(state, h_sum, log_caps, visited, chain)
            self.nodes += 1
            for child_bound, edge, child_sum, child_caps in self._children(state, h_sum, log_caps, visited):
                if child_bound >= self.best_cost - PRUNE_TOLERANCE:
                    self.min_pruned = min(self.min_pruned, child_bound)
                    continue
                target = int(g.tgt[edge])
                child_chain = (edge, chain)
                if target == g.goal:
                    self.evaluate(_unchain(child_chain))
                    continue
                counter += 1
                heapq.heappush(
                    heap, (child_bound, counter, target, child_sum, child_caps, visited | 1 << target, child_chain)
                )
        open_bound = heap[0][0] if heap else math.inf
        return min(self.best_cost, self.min_pruned, open_bound)


_Chain = tuple[int, "_Chain"] | None
"""A path prefix as a linked list (last edge, rest): children share their parent's prefix."""


def _unchain(chain: _Chain) -> tuple[int, ...]:
    edges = []
    while chain is not None:
        edges.append(chain[0])
        chain = chain[1]
    return tuple(reversed(edges))


def _best_log_caps(graph: _Graph, log_cap_edges: FloatArray) -> FloatArray:
    """max over paths to the goal of the sum of log caps, per state (Bellman-Ford on -log caps)."""
    longest: FloatArray = -_distances(graph, -log_cap_edges[None, :])[0]
    return longest


def _lambda_grid(threshold: float, slack_penalty: float, has_penalised: bool) -> FloatArray:
    # The multiplier of a path is its water level: in [tau, 1] while only trainable subtasks
    # rise, in (1 + M) [tau, 1] once exhausted ones do (a raised p_c bounds the product).
    # Between the two (or above 1 when exhausted subtasks are pinned) every trainable subtask
    # is at 1 and lambda prices the product the exhausted ones lose: those multipliers bound
    # prefixes that spent the product on exhausted subtasks, the knapsack-like hard cases.
    t = (np.arange(LAMBDA_GRID) / (LAMBDA_GRID - 1)) ** 2
    grid = threshold**t
    upper = (1.0 + slack_penalty) * threshold if has_penalised else PINNED_LAMBDA_MAX
    if upper > 1.0:
        grid = np.concatenate([grid, np.geomspace(1.0, upper, LAMBDA_GRID // 2)[1:]])
    if has_penalised:
        grid = np.concatenate([grid, (1.0 + slack_penalty) * threshold**t])
    return np.unique(grid)


def decompose(
    hlm: Hlm,
    *,
    slack_penalty: float = math.inf,
    threshold: float | None = None,
    node_limit: int | None = None,
    time_limit: float | None = None,
) -> Decomposition:
    """The global optimum of the requirement decomposition (module docstring), with its certificate.

    `threshold` overrides hlm.threshold. With a node or time limit the search may stop early:
    the answer is then the best found and `lower_bound` / `gap` say how far from proven it is.
    """
    tau = hlm.threshold if threshold is None else threshold
    if not 0.0 <= tau <= 1.0:
        msg = f"threshold: expected a probability in [0, 1], got {tau!r}"
        raise ValueError(msg)
    if not slack_penalty >= 0.0:
        msg = f"slack_penalty: expected >= 0 (or inf), got {slack_penalty!r}"
        raise ValueError(msg)
    best = best_reach(hlm)
    estimates = max_reach(hlm)
    if estimates.reach >= tau:
        # The estimates already reach tau: the objective's floor, 0, is attained.
        required = {c: estimates.probabilities[c] for c in estimates.path}
        return _decomposition(hlm, tau, slack_penalty, estimates.path, required, 0.0, 0.0, best, 0)
    if math.isinf(slack_penalty) and best.reach < tau * (1.0 - FEASIBILITY_TOLERANCE):
        policy = _policy_along(hlm, best.path)
        return Decomposition(
            tau, slack_penalty, False, policy, best.path, {}, {}, None, None, best.reach, best, None, 0
        )
    graph = _Graph(hlm, slack_penalty)
    has_penalised = bool(np.any(np.isfinite(graph.weights) & (graph.weights > 1.0)))
    search = _Search(graph, tau, _lambda_grid(tau, slack_penalty, has_penalised))
    search.seed()
    # The best-reach path is feasible (with slack if the penalty is finite): an incumbent always.
    search.evaluate(_edges_of(graph, hlm, best.path))
    if search.best_solution is not None and search.best_solution.level > 0.0:
        # Add the multiplier of the best path found: the bound is then tight along it.
        search.set_lambdas(np.unique(np.append(search.lams, search.best_solution.level)))
    deadline = None if time_limit is None else time.perf_counter() + time_limit
    lower_bound = search.run(node_limit, deadline)
    solution = search.best_solution
    if solution is None:  # unreachable: the best-reach path was evaluated above and is feasible
        msg = "decompose: the best-reach path was found infeasible"
        raise AssertionError(msg)
    path = tuple(graph.ids[int(graph.sub[e])] for e in search.best_edges)
    required = dict(zip(path, solution.probabilities, strict=True))
    return _decomposition(
        hlm, tau, slack_penalty, path, required, solution.cost, min(lower_bound, solution.cost), best, search.nodes
    )


def _edges_of(graph: _Graph, hlm: Hlm, path: Sequence[str]) -> tuple[int, ...]:
    edges = []
    state = hlm.initial
    for subtask_id in path:
        k = graph.position[subtask_id]
        lo, hi = graph.block(graph.index[state])
        edges.append(next(e for e in range(lo, hi) if int(graph.sub[e]) == k))
        state = hlm.subtask(subtask_id).target
    return tuple(edges)


def _policy_along(hlm: Hlm, path: Sequence[str]) -> dict[str, str]:
    policy = {}
    state = hlm.initial
    for subtask_id in path:
        policy[state] = subtask_id
        state = hlm.subtask(subtask_id).target
    return policy


def _decomposition(
    hlm: Hlm,
    tau: float,
    slack_penalty: float,
    path: tuple[str, ...],
    required: dict[str, float],
    objective: float,
    lower_bound: float,
    best: MaxReach,
    nodes: int,
) -> Decomposition:
    slack = {}
    for subtask_id in path:
        c = hlm.subtask(subtask_id)
        if c.exhausted and required[subtask_id] - c.p_hat > GAP_TOLERANCE:
            slack[subtask_id] = required[subtask_id] - c.p_hat
    return Decomposition(
        threshold=tau,
        slack_penalty=slack_penalty,
        feasible=not slack,
        meta_policy=_policy_along(hlm, path),
        path=path,
        required=required,
        slack=slack,
        objective=objective,
        lower_bound=lower_bound,
        predicted_reach=math.prod(required.values()),
        best=best,
        next_to_train=next_to_train(hlm, path, required),
        nodes=nodes,
    )


def route_around(hlm: Hlm, exhausted: Sequence[str], *, slack_penalty: float = math.inf) -> Decomposition:
    """Re-solve after these subtasks' budgets ran out (the paper's barricade re-plan)."""
    return decompose(mark_exhausted(hlm, exhausted), slack_penalty=slack_penalty)
