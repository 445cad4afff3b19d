"""The vehicle's ground-truth log: JSON lines of what really happened in the simulator.

One object per line, each with a `type`:
- `header`: the run's configuration (mission, personality, spawn, noise, link, physics);
- `state`: the true pose and speeds at `t` (vehicle seconds) and `wall` (Unix s), the
  mode, arming, the drive targets and the obstacles touched (at --truth-hz);
- `command`: a motion setpoint as it arrived (site-frame speed and yaw rate) and
  whether the autopilot took it;
- `event`: mode changes, arming, status texts, guided timeout / offboard loss,
  collisions and leaving the site, faults and the first zero command after each;
- `summary`: the last line, with the timing and link statistics.
Non-finite numbers are written as null, so every line is strict JSON.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO, Any

from vcrl.core.jsonio import json_safe
from vcrl.sil.errors import SilError

FLUSH_EVERY = 50
"""Lines between flushes: a SIGKILLed vehicle loses at most this many."""
_ENCODER = json.JSONEncoder(allow_nan=False)
"""`json.dumps(record, allow_nan=False)` builds an encoder per call (a sixth of a line's cost); one made once
writes the same bytes."""


class TruthLog:
    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] = path.open("w", encoding="utf-8")
        self._pending = 0

    def write(self, record_type: str, /, **fields: Any) -> None:
        record = {"type": record_type, **fields}
        try:  # nearly every record is finite: encoded as it is, the same bytes without a copy of the tree
            line = _ENCODER.encode(record)
        except ValueError:
            line = _ENCODER.encode(json_safe(record))
        self._file.write(line + "\n")
        self._pending += 1
        # Events are rare and what a harness polls for: out at once; states and commands in batches.
        if record_type == "event" or self._pending >= FLUSH_EVERY:
            self._file.flush()
            self._pending = 0

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


def read_truth_log(path: str | Path) -> list[dict[str, Any]]:
    """All records of a truth log, in order (a last line cut short by a kill is skipped)."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    records = []
    for number, line in enumerate(lines, 1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if number == len(lines):
                break
            msg = f"{path}: line {number}: expected a JSON object, got {line[:60]!r} ({exc.msg})"
            raise SilError(msg) from exc
    return records
