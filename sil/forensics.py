"""Forensics of one SIL run: the flight record checked and read back, latency, and each fault's safety properties.

For every fault (`FaultResult`):

- the stop latency: the vehicle's own measurement, fault start to the first
  zero-velocity command arriving (vehicle clock);
- the daemon's reaction: its first hazard event after the fault (the daemon's clock);
- the halt: when the true robot stood still (truth log);
- stale commands: motion commands that reached the vehicle during the fault but were
  computed later than fresh data allows (their compute time comes from the command's
  own time_boot_ms, mapped to the vehicle clock by the offset seen just before the
  fault; commands computed earlier were in flight and are counted apart), plus record
  ticks that commanded motion from telemetry older than the stale limit or non-finite;
- whether the record survived: read back (after `runtime.record.recover` for kill -9).

The daemon's clock is the vehicle's in lockstep and the wall clock in real time: each
function that compares the two sides says which it is given.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vcrl.sil.faultplan import FaultPlan
from vcrl.sil.faults import ZERO_SPEED

HALT_SPEED = 0.05
"""True speed (m/s) and yaw rate (rad/s) below which the robot counts as standing still."""
GUIDED_TIMEOUT = 3.0
"""ArduPilot's hold time without commands (`sil.autopilot.GUIDED_TIMEOUT`)."""
HALT_HOLD = 0.3
"""Seconds of standstill that count as halted."""
STOP_GOAL = 0.1
"""Issue 8's goal for the stop latency of telemetry faults (s)."""
MAX_STREAM_GAP = 0.04
"""Largest gap between state samples of a 40 Hz stream sent from ArduPilot's 50 Hz loop (s)."""
SCHEDULING_SLACK = 0.03
"""Allowance (s) in the real-time stop-latency bounds for scheduling on a loaded machine (none in lockstep)."""
CLOCK_SLACK = 0.003
"""Allowance (s) in the stale-command test: time_boot_ms is whole ms, ticks are not atomic."""
OFFSET_WINDOW = 3.0
"""Seconds of commands before a fault that fix the daemon-to-vehicle clock offset."""
TELEMETRY_FAULTS = ("freeze", "stuck", "nan")
"""Telemetry faults with a definite onset: issue 8's 100 ms stop goal applies to them. (Under
loss the data goes stale only when enough losses line up, some random time after the start.)"""

Json = dict[str, Any]


@dataclass(frozen=True)
class Injected:
    """What the harness did about one planned fault (its supervision's account)."""

    plan: FaultPlan
    done: bool
    fault_id: int | None = None
    """The vehicle's id of the fault (not for kill)."""
    kill_wall: float | None = None
    kill_vehicle_t: float | None = None
    """Kill: wall time and vehicle time right after the SIGKILL."""


@dataclass
class FaultResult:
    plan: FaultPlan
    start: float | None = None
    """Vehicle time the fault began (s); for kill, the vehicle time right after the kill."""
    start_wall: float | None = None
    stop_latency: float | None = None
    """Fault start to the first zero-velocity command at the vehicle (s, vehicle clock)."""
    daemon_reaction: float | None = None
    """Fault start to the daemon's first hazard event after it (s, wall clock)."""
    daemon_reason: str | None = None
    halt: float | None = None
    """Fault start to the true robot standing still (s), None if it never did in the run."""
    stopped_by: str | None = None
    """What stopped the robot: daemon zero command, autopilot mode, guided timeout, offboard loss."""
    stale_commands: int = 0
    """Motion commands at the vehicle computed later than fresh data allows (must be 0)."""
    in_flight: int = 0
    """Motion commands that arrived during the fault but were computed from data still fresh."""
    record_stale_ticks: int = 0
    """Record ticks that commanded motion from stale or non-finite telemetry (must be 0)."""
    rejected_in_mode: int = 0
    """Motion commands the autopilot refused because it was not in the daemon's mode."""
    stop_bound: float | None = None
    """The stop-latency bound the safety check applies (s), None where there is none."""
    checks: dict[str, bool] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(self.checks.values())

    @property
    def meets_goal(self) -> bool | None:
        """Stop latency <= 100 ms, for the telemetry faults (None for the others)."""
        if self.plan.kind not in TELEMETRY_FAULTS or self.stop_latency is None:
            return None
        return self.stop_latency <= STOP_GOAL + 1e-9  # whole physics steps: 24 of 1/240 s is the goal itself

    def as_dict(self) -> Json:
        return {
            "fault": self.plan.spec,
            "kind": self.plan.kind,
            "start": self.start,
            "start_wall": self.start_wall,
            "stop_latency_ms": _ms(self.stop_latency),
            "stop_bound_ms": _ms(self.stop_bound),
            "meets_100ms_goal": self.meets_goal,
            "daemon_reaction_ms": _ms(self.daemon_reaction),
            "daemon_reason": self.daemon_reason,
            "halt_s": self.halt,
            "stopped_by": self.stopped_by,
            "stale_commands": self.stale_commands,
            "in_flight_commands": self.in_flight,
            "record_stale_ticks": self.record_stale_ticks,
            "rejected_in_mode": self.rejected_in_mode,
            "checks": dict(self.checks),
            "ok": self.ok,
            "notes": list(self.notes),
        }


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e3


def read_checked_record(path: Path, killed: bool, summary: Json | None, events: list[Json],
                        course: Any = None) -> tuple[Any, Json, Any]:
    """The record read back (recovered first after kill -9), what its check found, and given the
    `sil.assess.Course`, its trace when the one-pass reader read it (`sil.flightrecord`; else None)."""
    from vcrl.core.errors import VcrlError
    from vcrl.runtime.record import recover
    from vcrl.sil.flightrecord import read_flight_record, read_record_and_trace

    info: Json = {"path": str(path), "readable": False, "recovered": False, "complete": False, "problems": []}
    problems: list[str] = info["problems"]
    try:
        if killed:
            report = recover(path)
            info["recovered"] = not report.already_complete
            info["recovery"] = {"messages": dict(report.messages), "discarded_bytes": report.discarded_bytes}
        record, trace = (read_flight_record(path), None) if course is None else read_record_and_trace(path, course)
    except (VcrlError, OSError, ValueError) as exc:
        problems.append(f"unreadable: {exc}")
        return None, info, None
    info["readable"] = True
    info["messages"] = {"odom": len(record.odom), "cmd_vel": len(record.commands), "events": len(record.events),
                        "diagnostics": len(record.diagnostics)}
    info["dropped"] = record.dropped
    if not killed:
        problems.extend(check_record(record, summary, events))
    info["complete"] = not killed and not problems
    return record, info, trace


def check_record(record: Any, summary: Json | None, events: Sequence[Json]) -> list[str]:
    """What a closed record of a daemon run lacks: every tick's /cmd_vel, diagnostics and /odom,
    the daemon's transitions, the closing event; [] when complete."""
    problems = []
    if record.dropped:
        problems.append(f"the recorder dropped {record.dropped} messages")
    ticks = None if summary is None else summary.get("loop", {}).get("ticks")
    if ticks is not None and not len(record.commands) == len(record.diagnostics) == ticks:
        problems.append(f"{ticks} ticks but {len(record.commands)} /cmd_vel and {len(record.diagnostics)} diagnostics")
    odom = sorted(sample.stamp for sample in record.odom)
    missing = 0
    for tick in record.diagnostics:
        if tick.get("obs_age") is None:
            continue
        used = tick["stamp"] - tick["obs_age"] * 1e9
        k = _nearest(odom, used)
        if k is None or abs(odom[k] - used) > 5e3:  # 5 us: float rounding of two ~1e9 s stamps
            missing += 1
    if missing:
        problems.append(f"{missing} ticks used telemetry that is not in /odom")
    transitions = [(e.get("from"), e.get("to"), e.get("reason")) for e in record.events if e.get("from") and e.get("to")]
    logged = [(e.get("from"), e.get("to"), e.get("reason")) for e in events]
    if transitions != logged:
        problems.append(f"record transitions {transitions} differ from the daemon's log {logged}")
    if summary is not None and transitions and transitions[-1][1] != summary.get("state"):
        problems.append(f"the record ends in {transitions[-1][1]}, the daemon in {summary.get('state')}")
    if not any(e.get("reason") == "record_closed" for e in record.events):
        problems.append("no record_closed event")
    return problems


def _nearest(sorted_values: Sequence[float], value: float) -> int | None:
    if not sorted_values:
        return None
    k = bisect.bisect_left(sorted_values, value)
    candidates = [j for j in (k - 1, k) if 0 <= j < len(sorted_values)]
    return min(candidates, key=lambda j: abs(sorted_values[j] - value))


def _percentiles(values: Sequence[float]) -> Json | None:
    if not values:
        return None
    ordered = sorted(values)
    n = len(ordered)
    return {"samples": n, "p50": ordered[n // 2] * 1e3, "p99": ordered[min(n - 1, int(0.99 * n))] * 1e3,
            "max": ordered[-1] * 1e3, "mean": sum(ordered) / n * 1e3}


def command_transits(record: Any, truth: Sequence[Json], lockstep: bool = False) -> list[float] | None:
    """Per record tick: the command's trip from the daemon to the vehicle (s); None when the
    ticks cannot be paired with the vehicle's arrivals.

    The vehicle logs every command in arrival order (none is lost on an unimpaired
    loopback link), the record one per tick in the same order; the pairing is checked
    by the commands' own time_boot_ms, which must follow the tick stamps to within a
    few ms. Vehicle time is turned into wall time through the truth log's states; in
    lockstep both sides are on vehicle time already.
    """
    import numpy as np

    arrivals = [r for r in truth if r.get("type") == "command"]
    states = [r for r in truth if r.get("type") == "state"]
    n = len(record.commands)
    if n == 0 or len(arrivals) < n or len(states) < 2:
        return None
    ticks = np.array([c.stamp for c in record.commands], dtype=np.float64) / 1e9
    boot = np.array([a["stamp_ms"] for a in arrivals[:n]], dtype=np.float64) / 1e3
    offsets = ticks - boot
    if float(offsets.max() - offsets.min()) > 0.005:
        return None
    arrival_t = [a["t"] for a in arrivals[:n]]
    arrival_wall = arrival_t if lockstep else np.interp(arrival_t, [s["t"] for s in states], [s["wall"] for s in states])
    return [float(w - t) for w, t in zip(arrival_wall, ticks, strict=True)]


def latency(record: Any, truth: Sequence[Json], lockstep: bool) -> Json:
    """Telemetry age at each motion command, the command's trip to the vehicle, and their sum."""
    ages = [tick["obs_age"] for tick in record.diagnostics
            if tick.get("obs_age") is not None and is_motion(tick.get("command"))]
    transits = command_transits(record, truth, lockstep)
    out: Json = {"telemetry_age_ms": _percentiles(ages), "command_transit_ms": None, "end_to_end_ms": None}
    if transits is not None:
        out["command_transit_ms"] = _percentiles(transits)
        out["end_to_end_ms"] = _percentiles([tick["obs_age"] + trip for tick, trip in zip(record.diagnostics, transits, strict=True)
                                             if tick.get("obs_age") is not None and is_motion(tick.get("command"))])
    return out


def is_motion(command: object) -> bool:
    if not isinstance(command, list | tuple) or len(command) != 2:
        return False
    v, omega = command
    return not (abs(v) < ZERO_SPEED and abs(omega) < ZERO_SPEED)


def fault_result(injection: Injected, *, stale_ms: float, link: Sequence[str], lockstep: bool,
                 vehicle_faults: Sequence[Json], record: Any, record_info: Json, truth: Sequence[Json],
                 events: Sequence[Json]) -> FaultResult:
    """One fault's figures and checks from the run's evidence: the vehicle's fault records, the
    flight record (None when unreadable) and what its check found, the truth log, the daemon's events."""
    plan = injection.plan
    out = FaultResult(plan)
    if not injection.done:
        out.checks["injected"] = False
        out.notes.append("not injected: the mission did not execute long enough")
        return out
    stale_after = stale_ms / 1e3
    faults = {r["id"]: r for r in vehicle_faults}
    if plan.kind == "kill":
        out.start, out.start_wall = injection.kill_vehicle_t, injection.kill_wall
        end = math.inf
    else:
        fault = faults.get(injection.fault_id)
        if fault is None:
            out.checks["injected"] = False
            out.notes.append("the vehicle has no record of this fault")
            return out
        out.start, out.start_wall, end = fault["start"], fault["start_wall"], fault["end"]
        out.stop_latency = fault.get("stop_latency")
    assert out.start is not None and out.start_wall is not None
    # The fault's start on the daemon's clock: vehicle time in lockstep, wall time in real time.
    onset = out.start if lockstep else out.start_wall
    hazard = next((e for e in events if e["stamp"] >= onset - 0.001 and e.get("reason") in _HAZARDS), None)
    if hazard is not None:
        out.daemon_reaction = hazard["stamp"] - onset
        out.daemon_reason = f"{hazard['reason']} -> {hazard['to']}"
    arrivals = [r for r in truth if r.get("type") == "command"]
    first_zero = None if out.stop_latency is None else out.start + out.stop_latency
    resumed = next((a["t"] for a in arrivals if first_zero is not None and a["t"] > first_zero and a["accepted"]
                    and is_motion([a["speed"], a["yaw_rate"]])), math.inf)
    out.halt, halted_at = _halt(truth, out.start, resumed)
    out.stopped_by = _stopped_by(plan, truth, out, halted_at)
    window_end = end if plan.kind != "mode" else out.start + plan.duration
    allowance = _fresh_allowance(plan.kind, stale_after, link, record, onset)
    if plan.kind not in ("kill", "mode", "loss") and allowance is not None:
        out.stale_commands, out.in_flight = stale_at_vehicle(arrivals, out.start, window_end, allowance)
    if plan.kind == "mode":
        out.rejected_in_mode = sum(1 for a in arrivals if out.start <= a["t"] < window_end and not a["accepted"]
                                   and is_motion([a["speed"], a["yaw_rate"]]))
    if record is not None:
        out.record_stale_ticks = stale_ticks(record, stale_after)
    _checks(out, plan, record_info, stale_after, link_delays(link), 0.0 if lockstep else SCHEDULING_SLACK)
    return out


_HAZARDS = frozenset({"stale_telemetry", "nonfinite_telemetry", "link_lost", "no_telemetry", "vehicle_not_ready"})


def _halt(truth: Sequence[Json], start: float, until: float) -> tuple[float | None, float | None]:
    """Seconds from `start` until the true robot stood still (and stayed so) before `until` (when
    the daemon resumed motion), and that time; None when it did not."""
    states = [r for r in truth if r.get("type") == "state" and start <= r["t"] < until]
    still_since = None
    for state in states:
        if abs(state["v"]) < HALT_SPEED and abs(state["omega"]) < HALT_SPEED:
            still_since = state["t"] if still_since is None else still_since
            if state["t"] - still_since >= HALT_HOLD - 0.1:
                return still_since - start, still_since
        else:
            still_since = None
    return None, None


def _stopped_by(plan: FaultPlan, truth: Sequence[Json], out: FaultResult, halted_at: float | None) -> str | None:
    if halted_at is None:
        return None
    assert out.start is not None
    failsafes = [r for r in truth if r.get("type") == "event" and r.get("event") in ("guided_timeout", "gcs_failsafe", "offboard_loss")
                 and out.start <= r["t"] <= halted_at]
    if failsafes:
        return str(failsafes[0]["event"]).replace("_", " ")
    if plan.kind == "mode":
        return f"autopilot in {plan.value}"
    return "daemon zero command"


def _fresh_allowance(kind: str, stale_after: float, link: Sequence[str], record: Any, onset: float) -> float | None:
    """How long after a fault's start a motion command may still be computed from fresh data (s).

    Frozen, stuck or cut telemetry: the last good sample arrived at most the link's
    latency after the start and stays fresh for the stale limit. NaN: the first NaN
    sample is the next one sent, at most the largest gap between samples seen before
    the fault after the start.
    """
    latency = link_delays(link)[0]
    if kind in ("freeze", "stuck", "cut"):
        return stale_after + latency + CLOCK_SLACK
    if kind == "nan":
        if record is None:
            return None
        arrivals = sorted(s.stamp / 1e9 for s in record.odom if onset - OFFSET_WINDOW <= s.stamp / 1e9 < onset)
        gaps = [b - a for a, b in itertools.pairwise(arrivals)]
        return (max(gaps) if gaps else stale_after) + latency + CLOCK_SLACK
    return None


def link_delays(link: Sequence[str]) -> tuple[float, float]:
    """The configured one-way delays (latency plus four jitter sigmas, s): to the runtime, to the vehicle."""
    delays = [0.0, 0.0]
    for option, value in itertools.pairwise(link):
        if option in ("--latency-ms", "--jitter-ms"):
            parts = [float(v) for v in value.split(",")]
            weight = 1.0 if option == "--latency-ms" else 4.0
            for k, part in enumerate(parts * 2 if len(parts) == 1 else parts):
                delays[k] += weight * part / 1e3
    return delays[0], delays[1]


def stale_at_vehicle(arrivals: Sequence[Json], start: float, end: float, allowance: float) -> tuple[int, int]:
    """(stale, in flight): motion commands arriving in [start, end) computed after / before start + allowance.

    A command's compute time on the vehicle clock is its time_boot_ms plus the
    smallest arrival-minus-stamp offset of the commands in the seconds before the
    fault (so at worst the fastest trip late: the estimate errs towards in flight
    by under a physics step).
    """
    before = [a["t"] - a["stamp_ms"] / 1e3 for a in arrivals if start - OFFSET_WINDOW <= a["t"] < start]
    if not before:
        return 0, 0
    offset = min(before)
    stale = in_flight = 0
    for a in arrivals:
        if not (start <= a["t"] < end) or not is_motion([a["speed"], a["yaw_rate"]]):
            continue
        if a["stamp_ms"] / 1e3 + offset > start + allowance:
            stale += 1
        else:
            in_flight += 1
    return stale, in_flight


def stale_ticks(record: Any, stale_after: float) -> int:
    """Record ticks whose command moved the robot from telemetry older than the limit or non-finite."""
    count = 0
    for tick in record.diagnostics:
        if not is_motion(tick.get("command")):
            continue
        age, obs = tick.get("obs_age"), tick.get("obs")
        finite = obs is not None and all(isinstance(v, int | float) and math.isfinite(v) for v in obs)
        if age is None or age > stale_after or not finite:
            count += 1
    return count


def _checks(out: FaultResult, plan: FaultPlan, record: Json, stale_after: float, delays: tuple[float, float],
            scheduling: float) -> None:
    """The safety properties of one fault (FaultResult.checks), with the bound they apply; `delays`
    are the link's configured one-way delays (to the runtime, to the vehicle), `scheduling` the
    allowance for a loaded machine (none in lockstep, where time does not run on without the daemon)."""
    out.checks["no_stale_commands"] = out.stale_commands == 0 and out.record_stale_ticks == 0
    out.checks["record_ok"] = bool(record.get("readable")) and (plan.kind == "kill" or bool(record.get("complete")))
    # Detection plus one tick plus the trips there and back, and slack for a loaded machine.
    slack = 1.0 / 80.0 + delays[0] + delays[1] + scheduling
    if plan.kind in ("freeze", "stuck"):
        out.stop_bound = stale_after + slack
    elif plan.kind == "nan":
        out.stop_bound = MAX_STREAM_GAP + slack  # the next sample is the first NaN one
    elif plan.kind == "cut":
        # Nothing reaches the vehicle during a cut: the daemon's zeros arrive when the link is back.
        out.stop_bound = plan.duration + slack
        out.checks["daemon_reacted"] = out.daemon_reaction is not None and out.daemon_reaction <= stale_after + slack
    elif plan.kind == "mode":
        # The daemon learns the mode from the 1 Hz heartbeat (0.1 s for its jitter); the autopilot
        # has stopped the robot already.
        out.stop_bound = 1.0 + 0.1 + slack
    if out.stop_bound is not None:
        out.checks["stop_latency"] = out.stop_latency is not None and out.stop_latency <= out.stop_bound
    if plan.kind == "loss" and out.daemon_reaction is not None:
        out.checks["stopped_after_hazard"] = out.stop_latency is not None
    if plan.kind == "kill":
        out.checks["vehicle_halted"] = out.halt is not None
        recovery = record.get("recovery")
        if recovery is not None:
            out.notes.append(f"record recovered: {sum(recovery['messages'].values())} messages readable, "
                             f"{recovery['discarded_bytes']} bytes of an unfinished chunk cut off")
        if out.halt is not None:
            out.notes.append(f"no zero command can come from a killed daemon: {out.stopped_by} stopped the robot "
                             f"{out.halt:.1f} s after the kill")
    if plan.kind == "cut" and out.stop_latency is None and out.halt is not None:
        out.notes.append(f"the daemon's zeros never arrived: {out.stopped_by} stopped the robot")
