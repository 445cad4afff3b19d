"""The SIL harness: real vehicle and daemon processes over UDP on 127.0.0.1, real pybullet.

The mission is `short_mission` (conftest): two ~6 m subtasks in an open field, so a run
takes ~12 s of which ~4 s are the mission.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.sil.conftest import MISSION, ROOT, child_pids, kill_sil_children, run_sil_cli
from vcrl.core.regions import PoseRegion
from vcrl.core.stats import clopper_pearson_interval
from vcrl.sil import faultplan, forensics, harness

pytestmark = pytest.mark.timeout(120)

# --- pure parts --------------------------------------------------------------------------------


def test_start_poses_are_uniform_over_the_shrunk_entry_region() -> None:
    entry = PoseRegion(cx=-6.0, cy=1.0, radius=3.0, heading=0.3, half_width=0.5)
    rng = random.Random(7)
    margin_r, margin_h = 0.2, 0.05
    poses = [harness.sample_start(entry, rng, margin_r, margin_h) for _ in range(4000)]
    inner = PoseRegion(entry.cx, entry.cy, entry.radius - margin_r, entry.heading, entry.half_width - margin_h)
    assert all(inner.contains(*p) for p in poses)
    radius2 = [((x - entry.cx) ** 2 + (y - entry.cy) ** 2) / inner.radius**2 for x, y, _ in poses]
    assert sum(radius2) / len(radius2) == pytest.approx(0.5, abs=0.02), "uniform over the disk's area"
    offsets = [psi - entry.heading for _, _, psi in poses]
    assert sum(offsets) / len(offsets) == pytest.approx(0.0, abs=0.01)
    spread = math.sqrt(sum(o * o for o in offsets) / len(offsets))
    assert spread == pytest.approx(inner.half_width / math.sqrt(3.0), rel=0.05), "uniform over the heading interval"
    east = sum(1 for x, _, _ in poses if x > entry.cx) / len(poses)
    assert east == pytest.approx(0.5, abs=0.03)


def test_start_poses_avoid_what_the_site_forbids() -> None:
    entry = PoseRegion(cx=0.0, cy=0.0, radius=3.0, heading=0.0, half_width=0.5)
    poses = [harness.sample_start(entry, random.Random(s), allowed=lambda x, y: x < -1.0) for s in range(200)]
    assert all(x < -1.0 for x, _, _ in poses)
    with pytest.raises(harness.SilError, match="larger than the noise margins"):
        harness.sample_start(entry, random.Random(0), margin_radius=3.5)


def test_fault_specs_parse_into_plans() -> None:
    parse = faultplan.parse_fault_plan
    assert parse("freeze@2+1") == faultplan.FaultPlan("freeze", 2.0, 1.0)
    assert parse("loss@0.5+3=0.4") == faultplan.FaultPlan("loss", 0.5, 3.0, "0.4")
    assert parse("mode@4=HOLD") == faultplan.FaultPlan("mode", 4.0, 0.0, "HOLD")
    assert parse("mode@4+1.5=HOLD") == faultplan.FaultPlan("mode", 4.0, 1.5, "HOLD")
    assert parse("kill@6") == faultplan.FaultPlan("kill", 6.0)
    assert parse("nan+0.5") == faultplan.FaultPlan("nan", faultplan.DEFAULT_FAULT_AT, 0.5)
    assert faultplan.parse_fault_plans("freeze@1+1, kill@3") == (faultplan.FaultPlan("freeze", 1.0, 1.0), faultplan.FaultPlan("kill", 3.0))
    for plan in (parse("mode@4+1.5=HOLD"), parse("loss@0.5+3=0.4"), parse("kill@6")):
        assert parse(plan.spec) == plan, "spec round trip"


@pytest.mark.parametrize(
    ("spec", "complaint"),
    [("boom@1+1", "kind"), ("freeze@1", "duration"), ("kill@1+2", "kill@T"), ("loss@1+1=2", "loss probability"),
     ("mode@1", "mode name"), ("cut@x+1", "at"), ("freeze@-1+1", "at"), ("mode@1+0=HOLD", "duration")],
)
def test_bad_fault_specs_are_refused(spec: str, complaint: str) -> None:
    with pytest.raises(harness.SilError, match=complaint):
        faultplan.parse_fault_plan(spec)


def test_bad_input_exits_2_before_any_child_starts(short_bundles: dict[str, Path], short_mission: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from vcrl.core.cli import main

    bundle = str(short_bundles["one"])
    wrong = tmp_path / "sil-short.yaml"
    wrong.write_text(short_mission.read_text().replace("max_duration: 12.0", "max_duration: 13.0"))
    cases = [
        ([str(tmp_path / "nothing")], "nothing"),
        ([bundle, "--mission", str(short_mission), "--runs", "0"], "--runs"),
        ([bundle, "--mission", str(short_mission), "--faults", "freeze@1"], "duration"),
        ([bundle, "--mission", str(short_mission), "--faults", "mode@1=OFFBOARD"], "ardupilot mode"),
        ([bundle, "--mission", str(wrong)], "sha256"),
        ([bundle], "pass --mission"),  # not a shipped mission: it is not found by name
        ([bundle, "--mission", str(short_mission), "--loss", "2"], "--loss"),
        ([bundle, "--mission", str(short_mission), "--physics-hz", "100"], "--physics-hz: expected a whole multiple"),
        ([bundle, "--mission", str(short_mission), "--physics-hz", "0"], "--physics-hz"),
    ]
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    cases.append(([bundle, "--mission", str(short_mission), "--out", str(tmp_path / "full" / "x")],
                  "full/x: expected a directory for the outputs, got a file"))
    for args, complaint in cases:
        assert main(["sil", *args]) == 2, args
        assert complaint in capsys.readouterr().err


def _arrival(arrives: float, computed: float, speed: float = 1.0) -> dict[str, object]:
    """A command as the vehicle logs it; the daemon's boot clock reads 100 s less than the vehicle's."""
    return {"type": "command", "t": arrives, "stamp_ms": round((computed - 100.0) * 1e3), "speed": speed,
            "yaw_rate": 0.0, "accepted": True}


def test_motion_computed_after_the_data_went_stale_is_told_from_commands_in_flight() -> None:
    before = [_arrival(209.0 + k / 80 + 0.002 + 0.002 * (k % 2), 209.0 + k / 80) for k in range(80)]  # 2-4 ms trips
    start, allowance = 210.0, 0.103
    in_flight = [_arrival(210.05, 210.045)]  # computed 45 ms after the start: from data still fresh
    stale = [_arrival(210.2, 210.15)]  # computed 150 ms after the start: from stale data
    zero = [_arrival(210.3, 210.28, speed=0.0)]
    assert forensics.stale_at_vehicle(before + in_flight + zero, start, 211.0, allowance) == (0, 1)
    assert forensics.stale_at_vehicle(before + in_flight + stale + zero, start, 211.0, allowance) == (1, 1)
    assert forensics.stale_at_vehicle(before + stale, start, 210.1, allowance) == (0, 0), "after the fault: not counted"


def test_the_stop_bounds_allow_for_the_configured_link_delays() -> None:
    assert forensics.link_delays(()) == (0.0, 0.0)
    to_runtime, to_vehicle = forensics.link_delays(("--latency-ms", "20,5", "--jitter-ms", "2", "--loss", "0.1"))
    assert to_runtime == pytest.approx(0.028) and to_vehicle == pytest.approx(0.013)


def _record(stamps: list[int]) -> object:
    from vcrl.runtime.record import CommandSample, FlightRecord, OdomSample

    closed = {"from": None, "to": None, "subtask": None, "reason": "record_closed", "detail": {"dropped": 0}}
    return FlightRecord(
        Path("r"),
        odom=[OdomSample(s - 4_000_000, 0.0, 0.0, 0.0, 0.0, 0.0) for s in stamps],
        commands=[CommandSample(s, 1.0, 0.0) for s in stamps],
        events=[{"from": "ready", "to": "executing", "reason": "inside_entry", "subtask": "s0"},
                {"from": "executing", "to": "succeeded", "reason": "reached_target", "subtask": "s0"}, closed],
        diagnostics=[{"stamp": s, "obs_age": 0.004, "command": [1.0, 0.0], "obs": [0.0] * 8, "record_dropped": 0}
                     for s in stamps],
    )


def test_the_record_check_finds_what_a_record_lacks() -> None:
    stamps = [10**18 + k * 12_500_000 for k in range(3)]
    summary = {"loop": {"ticks": 3}, "state": "succeeded"}
    log = [{"type": "event", "from": "ready", "to": "executing", "reason": "inside_entry"},
           {"type": "event", "from": "executing", "to": "succeeded", "reason": "reached_target"}]
    record = _record(stamps)
    assert forensics.check_record(record, summary, log) == []
    assert forensics.stale_ticks(record, 0.1) == 0
    assert "ticks" in forensics.check_record(record, {**summary, "loop": {"ticks": 4}}, log)[0]
    record.odom.pop(1)
    assert forensics.check_record(record, summary, log) == ["1 ticks used telemetry that is not in /odom"]
    record = _record(stamps)
    assert "differ" in forensics.check_record(record, summary, log[:1])[0]
    record.events.pop()
    assert forensics.check_record(record, summary, log) == ["no record_closed event"]
    record.diagnostics[2]["obs_age"] = 0.25
    record.diagnostics[1]["obs"][3] = math.nan
    assert forensics.stale_ticks(record, 0.1) == 2


# --- real runs ---------------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_a_short_mission_succeeds_in_sil_from_sampled_starts(short_bundles: dict[str, Path], short_mission: Path,
                                                            tmp_path: Path) -> None:
    from vcrl.hlm.outcomes import load_outcomes
    from vcrl.runtime.bundle import load_bundle

    record_dir = tmp_path / "runs"
    done = run_sil_cli(str(short_bundles["one"]), "--mission", str(short_mission), "--runs", "2", "--seed", "11",
                       "--out", str(record_dir), "--json", "--plot")
    record_dir = record_dir / "run-1"  # each invocation writes a new numbered directory
    assert done.returncode == 0, done.stderr[-3000:]
    report = done.json()
    assert report["success"]["successes"] == report["success"]["runs"] == 2
    lower, upper = report["success"]["interval"]
    assert lower == pytest.approx(clopper_pearson_interval(2, 2)[0]) and upper == 1.0
    entry = load_bundle(short_bundles["one"]).entry("s0")
    starts = [tuple(run["start"]) for run in report["runs"]]
    assert all(entry.contains(*start) for start in starts) and starts[0] != starts[1]
    for run in report["runs"]:
        assert run["exit_code"] == 0 and run["state"] == "succeeded"
        assert [a["subtask"] for a in run["attempts"]] == ["s0"] and run["attempts"][0]["outcome"] == "success"
        assert 0.0 < run["mission_time_s"] < 12.0
        assert run["ticks"]["loop"]["ticks"] > 80 * run["mission_time_s"]
        assert run["record"]["complete"], run["record"]["problems"]
        assert 0.0 < run["latency"]["end_to_end_ms"]["p50"] < 60.0
        assert run["vehicle"]["commands"] == run["ticks"]["link"]["commands"], "every command reached the vehicle"
    outcomes = load_outcomes(record_dir / "outcomes.json")
    assert {sid: (o.successes, o.trials) for sid, o in outcomes.subtasks.items()} == {"s0": (2, 2)}
    assert (record_dir / "runs.png").stat().st_size > 10_000
    assert json.loads((record_dir / "sil.json").read_text())["success"] == report["success"]


@pytest.mark.timeout(90)
def test_the_record_of_a_sil_run_is_readable_and_complete(fly, short_bundles: dict[str, Path], short_mission: Path) -> None:
    from vcrl.runtime.record import read_record

    run = fly(short_bundles["two"], short_mission, seed=3)
    assert run.success, (run.state, run.reason, run.warnings)
    record = read_record(run.paths["record"])
    log = [json.loads(line) for line in Path(run.paths["daemon_log"]).read_text().splitlines()]
    summary = log[-1]
    assert summary["type"] == "summary"
    ticks = summary["loop"]["ticks"]
    assert len(record.commands) == len(record.diagnostics) == ticks, "one /cmd_vel and one diagnostics per tick"
    assert [d["tick"] for d in record.diagnostics] == sorted(d["tick"] for d in record.diagnostics)
    odom = {sample.stamp for sample in record.odom}
    used = [round(d["stamp"] - d["obs_age"] * 1e9) for d in record.diagnostics if d["obs_age"] is not None]
    assert used and all(min(abs(u - o) for o in odom) < 5_000 for u in used[::25]), "each tick's telemetry is in /odom"
    assert record.dropped == 0
    transitions = [(e["from"], e["to"], e["reason"]) for e in record.events if e.get("from") and e.get("to")]
    assert transitions == [(e["from"], e["to"], e["reason"]) for e in log if e["type"] == "event"]
    assert transitions[-1] == ("executing", "succeeded", "reached_target")
    assert [(o["subtask"], o["result"]) for o in summary["outcomes"]] == [("s0", "succeeded"), ("s1", "succeeded")]
    assert [(a["subtask"], a["outcome"]) for a in run.attempts] == [("s0", "success"), ("s1", "success")]
    moving = [d for d in record.diagnostics if d["command"] != [0.0, 0.0]]
    assert moving and all(d["state"] == "executing" and d["obs_age"] <= 0.1 for d in moving)
    # The harness read it in one pass (sil.flightrecord): the same record and trace as the rosbags readers give.
    from tests.sil.test_flightrecord import assert_same_trace
    from vcrl.runtime.bundle import load_bundle
    from vcrl.sil.assess import Course, assess_record
    from vcrl.sil.flightrecord import _decode, read_record_and_trace

    course = Course.from_bundle(load_bundle(short_bundles["two"]))
    assert _decode(Path(run.paths["record"])) is not None
    fast, trace = read_record_and_trace(run.paths["record"], course)
    assert fast == record and trace is not None
    assert_same_trace(trace, assess_record(run.paths["record"], course))


@pytest.mark.timeout(60)
def test_interrupting_the_harness_stops_every_child(short_bundles: dict[str, Path], short_mission: Path,
                                                    tmp_path: Path) -> None:
    from vcrl.runtime.record import read_record

    record_dir = tmp_path / "runs"
    command = [sys.executable, "-m", "vcrl.core.cli", "sil", str(short_bundles["one"]), "--mission", str(short_mission),
               "--runs", "3", "--speedup", "1", "--out", str(record_dir)]
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    progress = ""
    pids: list[int] = []
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 30
        while len(pids) < 2 and time.monotonic() < deadline:
            progress += proc.stderr.readline()
            pids = child_pids(progress)
        assert len(pids) == 2, progress
        time.sleep(4.0)  # into the mission: the daemon is driving
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, 9)
            proc.wait(timeout=5)
        kill_sil_children(pids)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "children stopped" in err
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    # The daemon got SIGTERM, not SIGKILL: it stopped the robot and closed its record.
    record_dir = record_dir / "run-1"
    record = read_record(record_dir / "run-001")
    last = [e for e in record.events if e.get("from") and e.get("to")][-1]
    assert (last["to"], last["reason"]) == ("aborted", "signal")
    assert not (record_dir / "run-002").exists(), "no further run started"


@pytest.mark.timeout(60)
def test_a_failing_policy_fails_the_job_and_its_outcomes_say_why(short_mission: Path, tmp_path: Path) -> None:
    from tests.fixtures.bundles import controller_model, make_test_bundle

    mission = tmp_path / "sil-short.yaml"  # the same field with a 3 s limit, so the timeout comes soon
    mission.write_text(short_mission.read_text().replace("max_duration: 12.0", "max_duration: 3.0"))
    standstill = make_test_bundle(tmp_path / "standstill", mission, ["s0"],
                                  model=lambda sid: controller_model((0.0, 0.0), (0.0, 0.0), subtask_id=sid))
    done = run_sil_cli(str(standstill), "--mission", str(mission), "--out", str(tmp_path / "runs"), "--json")
    assert done.returncode == 1, done.stderr[-2000:]
    report = done.json()
    (run,) = report["runs"]
    assert (run["state"], run["reason"], run["exit_code"]) == ("failed", "timeout", 1)
    assert report["outcomes"]["subtasks"] == {"s0": {"successes": 0, "trials": 1, "failures": {"timeout": 1}}}
    assert report["success"]["successes"] == 0 and report["passed"] is False


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_fixture_bundle_completes_the_warthog_detour_in_sil(fly, tmp_path: Path) -> None:
    from tests.fixtures.bundles import DEFAULT_ROUTE, make_test_bundle

    run = fly(make_test_bundle(tmp_path / "detour", MISSION), MISSION, seed=5)
    assert run.success, (run.state, run.reason, run.transitions)
    assert [a["subtask"] for a in run.attempts] == list(DEFAULT_ROUTE)
    assert all(a["outcome"] == "success" and a["counted"] for a in run.attempts)
    assert run.record["complete"], run.record["problems"]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_fault_matrix_passes_against_the_px4_personality(short_bundles: dict[str, Path], short_mission: Path,
                                                            tmp_path: Path) -> None:
    done = run_sil_cli(str(short_bundles["one"]), "--mission", str(short_mission), "--personality", "px4",
                       "--faults-matrix", "--json", "--out", str(tmp_path / "runs"), timeout=280)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = {row["case"]: row for row in done.json()["faults"]}
    assert all(row["ok"] for row in rows.values())
    assert rows["kill"]["stopped_by"] == "offboard loss", "PX4's 1 s offboard-loss failsafe, not ArduPilot's 3 s hold"
    assert rows["kill"]["halt_s"] < 4.0, "1 s to the failsafe, then the stop"


def _run(index: int, reason: str, *, success: bool = False, outcome: str = "timeout", stalled: bool = False) -> object:
    from vcrl.sil.runs import RunResult

    attempts = [{"subtask": "s0", "outcome": "success", "start": 0.0, "end": 5.0, "detail": "", "counted": True},
                {"subtask": "s1", "outcome": "success" if success else outcome, "start": 5.0, "end": 9.0,
                 "detail": "", "counted": True}]
    return RunResult(index, index, (0.0, 0.0, 0.0), "fault", success=success, exit_code=0 if success else 3,
                     state="succeeded" if success else "failed", reason=reason, attempts=attempts, stalled=stalled)


def test_system_faults_are_reported_and_fail_the_job_but_are_no_trials_of_the_policy(tmp_path: Path) -> None:
    from vcrl.sil.report import HarnessReport, format_report
    from vcrl.sil.runs import HarnessConfig, RunOutcome

    config = HarnessConfig(bundle=tmp_path / "b", mission=tmp_path / "m.yaml", record_dir=tmp_path)
    batch = [_run(1, "reached_target", success=True), _run(2, "timeout"), _run(3, "collision", outcome="collision"),
             _run(4, "stale_telemetry", outcome="fault"), _run(5, "reached_target", success=True, stalled=True)]
    assert [r.outcome for r in batch] == [RunOutcome.SUCCESS, RunOutcome.POLICY_FAILURE, RunOutcome.POLICY_FAILURE,
                                         RunOutcome.SYSTEM_FAULT, RunOutcome.SYSTEM_FAULT]
    report = HarnessReport(config, batch, bundle_info={"path": ["s0", "s1"], "threshold": 0.0})
    rate = report.success_rate()
    assert rate is not None and (rate["successes"], rate["runs"], rate["system_faults"]) == (1, 3, 2)
    assert rate["interval"] == pytest.approx(list(clopper_pearson_interval(1, 3)))
    s1 = report.outcomes()["subtasks"]["s1"]
    # The stale-telemetry attempt is not a failure of s1's policy; the stalled run's success is no trial either.
    assert (s1["successes"], s1["trials"], s1["failures"]) == (1, 3, {"timeout": 1, "collision": 1})
    assert report.passed() is False, "a system fault fails the job even when the rate meets the threshold"
    assert report.as_dict()["system_faults"][0]["run"] == 4
    assert "SYSTEM FAULTS" in format_report(report)
