"""`vcrl sil --certify`: the sequential stopping logic driven by scripted runs, and one tiny real job.

The unit tests feed `sil.certify.certify` a scripted run source (the outcomes chosen, no
processes) and check which batches it asks for and what it concludes. The end-to-end test runs
`vcrl sil --certify` on the short fixture bundle, certified at 0.5 with 80% confidence (looks at
4, 8, 16, 32 missions), in lockstep.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pytest

from vcrl.core.certificate import Certificate, Count
from vcrl.core.stats import clopper_pearson_lower
from vcrl.runtime.mission import EndReason
from vcrl.sil.certify import CertifyVerdict, certify
from vcrl.sil.runs import RunOutcome, RunResult

from .conftest import certified_half_bundle, run_sil_cli

SHA = "ab" * 32


def _certificate(required: float = 0.95, confidence: float = 0.95) -> Certificate:
    return Certificate.derive(confidence=confidence, attempt=1, required=required, mission_sha256=SHA, eval_hz=10.0,
                              missions=Count(944, 944, 1), per_subtask={"c0": Count(2000, 2000, 2)})


def _run(index: int, outcome: str) -> RunResult:
    reasons = {"s": EndReason.REACHED_TARGET, "f": EndReason.TIMEOUT, "x": "stale_telemetry"}
    return RunResult(index=index, seed=index - 1, start=(0.0, 0.0, 0.0), on_stale="fault", success=outcome == "s",
                     state="done" if outcome == "s" else "failed", reason=reasons[outcome])


class Script:
    """A run source that plays `outcomes` ('s' success, 'f' policy failure, 'x' system fault) in order."""

    def __init__(self, outcomes: str) -> None:
        self.outcomes = outcomes
        self.asked: list[tuple[int, int]] = []

    def __call__(self, first: int, count: int) -> Sequence[RunResult]:
        self.asked.append((first, count))
        return [_run(i, self.outcomes[i - 1]) for i in range(first, first + count)]


def test_the_scripted_runs_have_the_outcome_classes_the_rule_counts() -> None:
    assert [_run(1, o).outcome for o in "sfx"] == [RunOutcome.SUCCESS, RunOutcome.POLICY_FAILURE,
                                                   RunOutcome.SYSTEM_FAULT]


def test_all_successes_confirm_at_the_first_look_after_72_missions() -> None:
    script = Script("s" * 576)
    result = certify(_certificate(), script)
    assert result.verdict is CertifyVerdict.CONFIRMED
    assert script.asked == [(1, 72)]
    assert (result.successes, result.trials) == (72, 72)
    assert result.last is not None and result.last.lower == pytest.approx(clopper_pearson_lower(72, 72, 1 - 0.025))
    assert result.last.lower >= 0.95


def test_a_few_failures_go_on_to_later_looks_in_batches_up_to_each() -> None:
    # 3 failures among the first 72: look 1 neither confirms nor refutes; 144 with 3 failures does not
    # confirm at alpha 0.0125 either, 288 with 3 failures does.
    script = Script("fff" + "s" * 573)
    result = certify(_certificate(), script)
    assert script.asked == [(1, 72), (73, 72), (145, 144)]
    assert [look.trials for look in result.looks] == [72, 144, 288]
    assert [look.verdict.value for look in result.looks] == ["continue", "continue", "confirmed"]
    assert result.verdict is CertifyVerdict.CONFIRMED
    assert (result.successes, result.trials) == (285, 288)


def test_a_policy_that_fails_often_is_refuted_at_the_first_look() -> None:
    script = Script("sf" * 288)  # half the missions fail: far below 0.95
    result = certify(_certificate(), script)
    assert result.verdict is CertifyVerdict.REFUTED
    assert script.asked == [(1, 72)]
    assert result.last is not None and result.last.upper is not None and result.last.upper < 0.95
    assert not result.passed()


def test_a_policy_near_the_target_is_undecided_at_the_cap() -> None:
    # 29 failures in 576 (p_hat 0.9497) settle neither side: every look continues, the cap ends it.
    outcomes = "".join("f" if i % 20 == 10 else "s" for i in range(576))[:576]
    script = Script(outcomes)
    result = certify(_certificate(), script)
    assert result.verdict is CertifyVerdict.UNDECIDED
    assert [n for _, n in script.asked] == [72, 72, 144, 288]
    assert result.trials == 576
    assert not result.passed()


def test_a_system_fault_stops_the_check_with_no_verdict_and_is_no_trial() -> None:
    script = Script("s" * 10 + "x" + "s" * 565)
    result = certify(_certificate(), script)
    assert result.verdict is CertifyVerdict.FAULTED
    assert script.asked == [(1, 72)]
    assert result.looks == ()
    assert (result.successes, result.trials, len(result.runs)) == (71, 71, 72)
    assert [r.index for r in result.system_faults()] == [11]
    assert not result.passed()


def test_a_short_changing_source_is_an_error_not_a_verdict() -> None:
    with pytest.raises(RuntimeError, match="expected 72 runs, got 3"):
        certify(_certificate(), lambda first, count: [_run(i, "s") for i in range(first, first + 3)])


@pytest.mark.timeout(300)
def test_vcrl_sil_certify_confirms_a_certified_fixture_bundle(tmp_path: Path) -> None:
    # The short SIL mission asking only 0.5 (delta 0.5): a certificate must state the mission's threshold.
    bundle, mission = certified_half_bundle(tmp_path)
    out = tmp_path / "out"
    result = run_sil_cli(str(bundle), "--mission", str(mission), "--certify", "--jobs", "2",
                         "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr[-3000:]
    tree = result.json()["certify"]
    # 0.5 at 80%: the first look is at 4 missions (0.5^4 <= 0.1); the fixture policy succeeds every time.
    assert tree["schedule"] == [4, 8, 16, 32]
    assert (tree["verdict"], tree["successes"], tree["trials"]) == ("confirmed", 4, 4)
    assert tree["sil_lower_bound"] == pytest.approx(clopper_pearson_lower(4, 4, 0.9))
    shipped = json.loads((bundle / "manifest.json").read_text(encoding="utf-8"))["certificate"]
    assert tree["lowfi_certificate"]["lower_bound"] == pytest.approx(shipped["lower_bound"])
    out = out / "run-1"  # each invocation writes a new numbered directory
    outcomes = json.loads((out / "outcomes.json").read_text(encoding="utf-8"))
    assert outcomes["subtasks"]["s0"] == {"successes": 4, "trials": 4, "failures": {}}
    assert json.loads((out / "sil.json").read_text(encoding="utf-8"))["certify"]["verdict"] == "confirmed"
    assert "certify look 1/4" in result.stderr


def test_vcrl_sil_certify_refuses_a_bundle_without_a_certificate(short_bundles: dict[str, Path],
                                                                short_mission: Path, tmp_path: Path) -> None:
    result = run_sil_cli(str(short_bundles["one"]), "--mission", str(short_mission), "--certify",
                         "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "error: --certify:" in result.stderr and "certificate" in result.stderr
    assert result.child_pids == []


def test_vcrl_sil_certify_refuses_faults(short_bundles: dict[str, Path], short_mission: Path, tmp_path: Path) -> None:
    result = run_sil_cli(str(short_bundles["one"]), "--mission", str(short_mission), "--certify",
                         "--faults", "freeze@1+1", "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "--certify: expected lockstep runs without faults" in result.stderr
