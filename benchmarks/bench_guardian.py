"""kill -9 of the daemon mid-drive, then wall time until the autopilot has the stop: the guardian's path and the firmware's.

The scripted autopilot of the tests (tests/runtime/mavlink_peer.py, real UDP, real time,
ArduPilot Rover's failsafe parameters) flies the test bundle with `vcrl run --fix-params`.
Mid-drive the daemon is killed with SIGKILL; the figure is the wall time from the kill to
the first HOLD request the autopilot receives (the guardian's), over several kills. Then the
same with the guardian killed first (a dead companion): the time to the autopilot's own GCS
failsafe (its model: 10 Hz checks, 2 s loss, FS_TIMEOUT 1 s), against the audit's window.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

NAME = "guardian"
ROOT = Path(__file__).resolve().parent.parent
KILLS = 5


def _kill_once(bundle: Path, with_guardian: bool) -> dict[str, Any]:
    from tests.runtime.mavlink_peer import ARDUPILOT_DEFAULTS, HOLD, AutopilotPeer
    from vcrl.core.frames import yaw_ned_from_enu

    with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0), params=ARDUPILOT_DEFAULTS).start() as peer:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vcrl.runtime", str(bundle), "--connect", peer.url, "--rt-priority", "0",
             "--json-log", "--fix-params", "--max-wait", "20"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not any(c.vx > 0.5 for c in peer.commands_since(0.0)):
            time.sleep(0.01)
        time.sleep(0.5)
        (guardian,) = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        if with_guardian:
            os.kill(int(guardian), signal.SIGKILL)
        killed = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=20)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and peer.mode != HOLD:
            time.sleep(0.001)
        with peer.lock:
            holds = [t for (command, params), t in zip(peer.requests, peer.request_times, strict=True)
                     if command == 176 and params[1] == HOLD and t >= killed]
            failsafe = peer.failsafe_at
    said = [json.loads(line) for line in out.splitlines() if '"guardian"' in line]
    return {
        "hold_after_kill_s": (holds[0] - killed) if holds else None,
        "failsafe_after_kill_s": None if failsafe is None else failsafe - killed,
        "guardian_first_stop_ms": said[0]["first_stop_ms"] if said else None,
    }


def run(quick: bool) -> dict[str, Any]:
    sys.path.insert(0, str(ROOT))
    from tests.fixtures.bundles import make_test_bundle

    kills = 2 if quick else KILLS
    with tempfile.TemporaryDirectory() as tmp:
        bundle = make_test_bundle(Path(tmp) / "bundle", subtask_ids=["c0"])
        guarded = [_kill_once(bundle, with_guardian=False) for _ in range(kills)]
        unguarded = [_kill_once(bundle, with_guardian=True) for _ in range(max(1, kills // 2))]
    holds = [g["hold_after_kill_s"] for g in guarded if g["hold_after_kill_s"] is not None]
    failsafes = [u["failsafe_after_kill_s"] for u in unguarded if u["failsafe_after_kill_s"] is not None]
    return {
        "kills": kills,
        "guardian_hold_after_kill_ms": {
            "median": statistics.median(holds) * 1e3 if holds else None,
            "max": max(holds) * 1e3 if holds else None,
            "all": [h * 1e3 for h in holds],
        },
        "guardian_first_stop_after_eof_ms": [g["guardian_first_stop_ms"] for g in guarded],
        "firmware_failsafe_after_kill_s": failsafes,
        "goals": {
            "guardian_le_1_5_s": bool(holds) and len(holds) == kills and max(holds) <= 1.5,
            "firmware_within_audit_window_2_0_to_3_22_s": bool(failsafes) and all(2.0 - 0.05 <= f <= 3.22 + 0.05
                                                                                 for f in failsafes),
        },
    }
