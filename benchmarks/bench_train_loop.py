"""The compositional training loop end to end: scenario 1 (warthog from scratch) and scenario 2
(barricade, reusing scenario 1), plus the barricade from scratch for the steps reuse saves.

Figures per run: wall time, env steps trained, rounds, solves, final route, predicted and
empirical success. Full mode uses the missions' real budgets (the issue's goal: scenario 1
under 30 minutes on this 2-core machine, against the paper's 1,000,000 steps per subtask);
quick mode scales every budget by 0.02 with 20 rollouts per estimate, which exercises the
whole loop but ends without a reliable plan (policies that small do not reach 0.95).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

NAME = "train_loop"
ROOT = Path(__file__).resolve().parent.parent
PAPER_STEPS_PER_SUBTASK = 1_000_000


def _scenario(mission: str, out: Path, quick: bool, reuse: Path | None = None) -> dict[str, Any]:
    from vcrl.core.executor import available_cores
    from vcrl.core.rundir import RunDir
    from vcrl.training.errors import NoReliablePlan
    from vcrl.training.loop import TrainConfig, run_training

    config = TrainConfig(
        mission=ROOT / "missions" / mission,
        out=out,
        seed=0,
        budget_scale=0.02 if quick else 1.0,
        workers=min(2, available_cores()),
        rollouts=20 if quick else None,
        composition_rollouts=20 if quick else 100,
        reuse=reuse,
    )
    started = time.perf_counter()
    try:
        result = run_training(config)
        status, final = result.status, result.final or {}
    except NoReliablePlan:
        status, final = "failed", {}
    wall = time.perf_counter() - started
    state = RunDir(out).load_state()
    assert state is not None
    trained = sorted({e.subtask for e in state.schedule})
    figures: dict[str, Any] = {
        "status": status,
        "wall_s": round(wall, 1),
        "env_steps": sum(e.steps for e in state.schedule),
        "rounds": state.round,
        "solves": state.solves,
        "trained": " ".join(trained),
        "reused_steps": sum(s.reused.steps for s in state.subtasks.values() if s.reused is not None),
    }
    if final:
        composition = final["composition"]
        figures.update(
            route=" ".join(final["plan"]["path"]),
            predicted_success=round(final["plan"]["predicted_reach"], 4),
            guarantee_lower_bound=round(final["plan"]["guarantee"]["lower_bound"], 4),
            empirical_success=composition["successes"] / composition["rollouts"],
        )
    certification = final.get("certification") if final else None
    if certification:
        # The certification phase's own cost, and its share of the run (docs/certification.md).
        last = certification["last"] or {}
        figures.update(
            certified=bool(last.get("certified")),
            certified_lower_bound=round(last.get("lower_bound", 0.0), 4),
            certification_attempts=certification["attempts"],
            certification_env_steps=certification["env_steps"],
            certification_wall_s=certification["wall_s"],
            certification_share_env_steps=round(
                certification["env_steps"] / (certification["env_steps"] + figures["env_steps"]), 3
            ),
            certification_share_wall=round(certification["wall_s"] / wall, 3) if wall > 0 else None,
        )
    return figures


def run(quick: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-train-loop-") as tmp:
        root = Path(tmp)
        scenario1 = _scenario("warthog.yaml", root / "warthog", quick)
        scenario2 = _scenario("warthog-barricade.yaml", root / "barricade", quick, reuse=root / "warthog")
        scratch = _scenario("warthog-barricade.yaml", root / "barricade-scratch", quick)
    subtasks = 10
    return {
        "scenario1": scenario1,
        "scenario2_reuse": scenario2,
        "scenario2_scratch": scratch,
        "steps_saved_by_reuse": scratch["env_steps"] - scenario2["env_steps"],
        "reuse_steps_ratio": round(scenario2["env_steps"] / scratch["env_steps"], 3) if scratch["env_steps"] else None,
        "paper_steps_all_subtasks": PAPER_STEPS_PER_SUBTASK * subtasks,
        "scenario1_steps_vs_paper": round(scenario1["env_steps"] / (PAPER_STEPS_PER_SUBTASK * subtasks), 4),
    }
