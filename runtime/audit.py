"""The pre-flight audit: how soon is the robot stopped when the daemon, or the whole companion, dies?

Two deaths, two stop paths, two figures:

- **The daemon's death** (kill -9, a crash, the OOM killer, the watchdog's SIGABRT). The
  guardian (runtime.guardian), a small process of its own, sees the daemon's end of
  their pipe close and sends the stop (zero velocity and HOLD) at once: the figure is
  `GUARDIAN_REACTION`. Without the guardian (`--no-guardian`) only the firmware path
  below is left, and its figure is this one too.
- **The companion computer's death** (a power cut, a kernel panic: the guardian dies
  too). Only the autopilot's own failsafes stop the robot, on the firmware's clock:

  - ArduPilot Rover (Rover.cpp `gcs_failsafe_check`, 10 Hz; failsafe.cpp
    `failsafe_trigger`): the GCS counts as lost once the last HEARTBEAT from
    SYSID_MYGCS is older than 2 s (`> 2000` ms, hard-coded, Rover 4.0-4.4) or than
    FS_GCS_TIMEOUT (`>=`, newer Rover: documented 2..120 s, default 5). The first
    check that sees the loss records its start; a later check acts once the loss has
    lasted more than FS_TIMEOUT (documented 1..100 s, default 1.5), unless the rover is
    in HOLD or RTL already: FS_ACTION 0 nothing, 1 RTL, 2 Hold, 3/4 SmartRTL, 5
    Terminate, 6 Loiter or Hold. The latest it acts after the last heartbeat is
    loss + FS_TIMEOUT + two check periods + one main-loop pass; after the death it is
    between that less one heartbeat period (we died just before the next one) and that
    (just after one). GUIDED's own target timeout (3 s, hard-coded, "target not received
    last 3secs, stopping") zeroes the speed too, but leaves the rover armed in GUIDED,
    where any new target drives it again: it is stated, not counted as the stop.
  - PX4: OFFBOARD loss runs COM_OBL_RC_ACT (without RC the modes that need sticks fall
    back to Hold) once no setpoint has come for COM_OF_LOSS_T (documented 0..60 s,
    default 1); NAV_DLL_ACT / COM_DL_LOSS_T are read and shown.

The refusal rule (`AuditResult.ok`): the daemon's death must stop the robot within
`limit` (default 1.5 s: the guardian, or with `--no-guardian` the firmware, which on
ArduPilot cannot do it), and the companion's death must make the autopilot itself
switch to a stop mode within `firmware_limit` (default 3.5 s: ArduPilot Rover's
smallest documented timeouts give 3.22 s on either firmware generation). `fix` lists
the values that make it pass, which the daemon sets with PARAM_SET (`--fix-params`) and
records: the GCS failsafe on and watching our system id, FS_ACTION Hold if it was
nothing, and the timeouts at their smallest documented values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

from vcrl.runtime.link import Profile

DEFAULT_LIMIT = 1.5
"""Longest the daemon's death may leave the robot driving (s)."""
DEFAULT_FIRMWARE_LIMIT = 3.5
"""Longest the companion's death may leave the robot out of a failsafe stop mode (s)."""
GUARDIAN_REACTION = 0.1
"""The guardian's budget from the daemon's death to its first stop on the wire, the autopilot's pass
included (s); measured in milliseconds (benchmarks/bench_guardian.py)."""
HEARTBEAT_PERIOD = 1.0
"""The daemon's MAVLink heartbeat period (s, LinkConfig.heartbeat_period)."""

ARDUPILOT_GUIDED_TIMEOUT = 3.0
"""ArduPilot Rover stops following a GUIDED velocity / heading / turn-rate target this long after the last one."""
ARDUPILOT_GCS_LOSS = 2.0
"""Rover 4.0-4.4: the GCS is lost when its last heartbeat is older than this (s, hard-coded, `>`)."""
ARDUPILOT_CHECK_PERIOD = 0.1
"""gcs_failsafe_check and failsafe_trigger run at 10 Hz in Rover's scheduler."""
ARDUPILOT_LOOP = 0.02
"""One pass of Rover's main loop (SCHED_LOOP_RATE 50), in which the mode change takes effect."""
ARDUPILOT_MIN_FS_TIMEOUT = 1.0
"""FS_TIMEOUT's smallest documented value (@Range 1 100)."""
ARDUPILOT_MIN_GCS_TIMEOUT = 2.0
"""FS_GCS_TIMEOUT's smallest documented value (@Range 2 120)."""
ARDUPILOT_PARAMS = ("FS_GCS_ENABLE", "FS_ACTION", "FS_TIMEOUT", "FS_GCS_TIMEOUT", "SYSID_MYGCS")
ARDUPILOT_OPTIONAL = frozenset({"FS_GCS_TIMEOUT"})
"""Newer Rover firmware only; without it the loss is the hard-coded 2 s."""

PX4_LOOP = 0.02
"""Commander's reaction after COM_OF_LOSS_T has passed (s)."""
PX4_FIX_OF_LOSS_T = 1.0
"""What --fix-params sets COM_OF_LOSS_T to: PX4's default (0, its documented minimum, trips on one late setpoint)."""
PX4_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_DL_LOSS_T")
PX4_OPTIONAL = frozenset({"COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_DL_LOSS_T"})


def wanted(profile: Profile) -> tuple[tuple[str, ...], frozenset[str]]:
    """The parameters to read, and which of them a firmware may lack."""
    if profile is Profile.ARDUPILOT:
        return ARDUPILOT_PARAMS, ARDUPILOT_OPTIONAL
    return PX4_PARAMS, PX4_OPTIONAL


class FirmwareStop(NamedTuple):
    """When the autopilot's own failsafe switches to a stop mode after the companion's last word."""

    latest: float
    """Seconds after the companion's death, at the latest (inf: never)."""
    earliest: float
    """Seconds after the companion's death, at the earliest (its last heartbeat just before it)."""
    how: str


class AuditResult(NamedTuple):
    params: Mapping[str, float]
    daemon_death: float
    """Seconds the daemon's death leaves the robot driving (the guardian's, or the firmware's)."""
    daemon_how: str
    companion_death: float
    """Seconds the companion's death leaves the robot before the autopilot's own stop mode (inf: never)."""
    companion_how: str
    fix: Mapping[str, float]
    """Parameter values that bring both within their limits (empty when they are, or when none can)."""
    limit: float
    firmware_limit: float

    @property
    def ok(self) -> bool:
        return self.daemon_death <= self.limit and self.companion_death <= self.firmware_limit

    def describe(self) -> str:
        values = ", ".join(f"{name}={value:g}" for name, value in self.params.items())
        head = (f"the daemon's death: {_stops(self.daemon_death)} (limit {self.limit:g} s): {self.daemon_how}; "
                f"the companion's death: {_stops(self.companion_death)} (limit {self.firmware_limit:g} s): "
                f"{self.companion_how} [{values}]")
        if self.ok:
            return head
        if not self.fix:
            return f"{head}; no parameter values bring it within the limits: raise the limit, or --no-audit"
        fixes = ", ".join(f"{name}={value:g}" for name, value in self.fix.items())
        return f"{head}; --fix-params sets {fixes}, or fix them on the autopilot, or --no-audit"


def _stops(value: float) -> str:
    return "nothing stops the robot" if math.isinf(value) else f"stopped within {value:.2f} s"


def audit(
    profile: Profile,
    params: Mapping[str, float],
    system_id: int,
    limit: float = DEFAULT_LIMIT,
    *,
    firmware_limit: float = DEFAULT_FIRMWARE_LIMIT,
    guardian: bool = True,
    heartbeat_period: float = HEARTBEAT_PERIOD,
) -> AuditResult:
    """What the parameters mean for a dead daemon and a dead companion (`params`: those the autopilot answered)."""
    judged = _judge(profile, params, system_id, limit, firmware_limit, guardian, heartbeat_period)
    if judged.ok:
        return judged
    fix = _fix(profile, params, system_id)
    fixed = _judge(profile, {**params, **fix}, system_id, limit, firmware_limit, guardian, heartbeat_period)
    return judged._replace(fix=fix if fixed.ok and fix else {})


def _judge(profile: Profile, params: Mapping[str, float], system_id: int, limit: float, firmware_limit: float,
           guardian: bool, heartbeat_period: float) -> AuditResult:
    if profile is Profile.ARDUPILOT:
        stop = ardupilot_stop(params, system_id, heartbeat_period)
        unguarded = min(stop.latest, ARDUPILOT_GUIDED_TIMEOUT + ARDUPILOT_LOOP)
        unguarded_how = (f"no guardian: {stop.how}" if stop.latest <= unguarded else
                         f"no guardian: GUIDED's {ARDUPILOT_GUIDED_TIMEOUT:g} s target timeout zeroes the speed first")
    else:
        stop = px4_stop(params)
        unguarded, unguarded_how = stop.latest, f"no guardian: {stop.how}"
    if guardian:
        daemon, daemon_how = GUARDIAN_REACTION, "its guardian sends zero velocity and HOLD at once"
    else:
        daemon, daemon_how = unguarded, unguarded_how
    return AuditResult(dict(params), daemon, daemon_how, stop.latest, stop.how, {}, limit, firmware_limit)


def ardupilot_stop(params: Mapping[str, float], system_id: int,
                   heartbeat_period: float = HEARTBEAT_PERIOD) -> FirmwareStop:
    """ArduPilot Rover's GCS failsafe after the companion's death (module docstring: the firmware's code)."""
    enabled = params.get("FS_GCS_ENABLE", 0.0)
    action = params.get("FS_ACTION", 0.0)
    gcs = params.get("SYSID_MYGCS", 255.0)
    fs_timeout = params.get("FS_TIMEOUT", math.inf)
    if "FS_GCS_TIMEOUT" in params:
        loss, loss_how = params["FS_GCS_TIMEOUT"], f"FS_GCS_TIMEOUT {params['FS_GCS_TIMEOUT']:g} s"
    else:
        loss, loss_how = ARDUPILOT_GCS_LOSS, f"Rover 4.x's hard-coded {ARDUPILOT_GCS_LOSS:g} s"
    reasons = []
    if enabled == 0.0:
        reasons.append("FS_GCS_ENABLE=0: the GCS failsafe is off")
    if int(gcs) != system_id:
        reasons.append(f"SYSID_MYGCS={gcs:g}: it watches another system than ours ({system_id})")
    if action == 0.0:
        reasons.append("FS_ACTION=0: the failsafe does nothing")
    if reasons:
        return FirmwareStop(math.inf, math.inf, "no failsafe stop mode; only GUIDED's 3 s target timeout zeroes "
                            "the speed, armed in GUIDED (" + "; ".join(reasons) + ")")
    latest = loss + fs_timeout + 2 * ARDUPILOT_CHECK_PERIOD + ARDUPILOT_LOOP
    earliest = max(0.0, loss + fs_timeout - heartbeat_period)
    how = (f"the GCS failsafe (FS_ACTION {action:g}) {earliest:.2f}-{latest:.2f} s after: {loss_how} without our "
           f"heartbeat (every {heartbeat_period:g} s), then FS_TIMEOUT {fs_timeout:g} s, 10 Hz checks")
    return FirmwareStop(latest, earliest, how)


def px4_stop(params: Mapping[str, float]) -> FirmwareStop:
    """PX4's OFFBOARD loss failsafe after the companion's last setpoint."""
    timeout = params.get("COM_OF_LOSS_T", math.inf)
    action = params.get("COM_OBL_RC_ACT", math.nan)
    latest = timeout + PX4_LOOP
    how = (f"OFFBOARD loss (COM_OBL_RC_ACT {action:g}) {timeout:.2f}-{latest:.2f} s after: COM_OF_LOSS_T "
           f"{timeout:g} s without a setpoint")
    return FirmwareStop(latest, timeout, how)


def _fix(profile: Profile, params: Mapping[str, float], system_id: int) -> dict[str, float]:
    """The values --fix-params sets: only those that differ from what the autopilot has."""
    if profile is Profile.ARDUPILOT:
        want = {"FS_GCS_ENABLE": 1.0, "SYSID_MYGCS": float(system_id)}
        if params.get("FS_GCS_ENABLE", 0.0) != 0.0:
            del want["FS_GCS_ENABLE"]  # any enabled value acts in GUIDED
        if params.get("FS_ACTION", 0.0) == 0.0:
            want["FS_ACTION"] = 2.0  # Hold
        if params.get("FS_TIMEOUT", math.inf) > ARDUPILOT_MIN_FS_TIMEOUT:
            want["FS_TIMEOUT"] = ARDUPILOT_MIN_FS_TIMEOUT
        if "FS_GCS_TIMEOUT" in params and params["FS_GCS_TIMEOUT"] > ARDUPILOT_MIN_GCS_TIMEOUT:
            want["FS_GCS_TIMEOUT"] = ARDUPILOT_MIN_GCS_TIMEOUT
        return {name: value for name, value in want.items() if params.get(name) != value}
    if params.get("COM_OF_LOSS_T", math.inf) > PX4_FIX_OF_LOSS_T:
        return {"COM_OF_LOSS_T": PX4_FIX_OF_LOSS_T}
    return {}
