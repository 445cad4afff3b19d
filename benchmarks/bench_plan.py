"""`vcrl plan` end to end on generated 5,000-subtask missions: a chain and a layered graph.

Each mission is a real mission YAML (tests/hlm/missiongen.py: waypoints on a 10 m grid),
planned by the CLI in its own process with `--time-limit 30`: reading, the file's checks,
the composability check and the HLM's state classes (both on the spatial index over entry
regions), the exact search, its independent verification and the guarantee. Figures: wall
and CPU seconds of the whole command (CPU is what the machine's load does not inflate),
whether the answer is certified optimal, and the answer's path length. Goal (issue 18):
an answer or a gap within the limit; 5,000 subtasks certified in under 10 s (wall, with the
machine's 1-minute load average beside it: on a shared machine the wall clock counts the other
processes too, which the CPU figure does not).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

NAME = "plan"
TIME_LIMIT = 30.0


def _plan(path: Path) -> dict[str, object]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "vcrl.core.cli", "plan", str(path), "--json", "--time-limit", str(TIME_LIMIT)],
        capture_output=True, text=True, timeout=10 * TIME_LIMIT,
    )
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    answer = json.loads(out.stdout) if out.returncode in (0, 1) else {}
    return {
        "exit_code": out.returncode,
        "wall_s": wall,
        "cpu_s": cpu,
        "certified": "optimality not proven" not in out.stderr and out.returncode in (0, 1),
        "feasible": answer.get("feasible"),
        "path_length": len(answer.get("path", [])),
        "within_time_limit": wall <= TIME_LIMIT,
        "certified_under_10s_wall": wall < 10.0 and "optimality not proven" not in out.stderr,
        "certified_under_10s_cpu": cpu < 10.0 and "optimality not proven" not in out.stderr,
    }


def run(quick: bool) -> dict[str, object]:
    from tests.hlm.missiongen import chain_mission, layered_mission

    sizes = (1000,) if quick else (1000, 5000)
    figures: dict[str, object] = {"load_average_1min_before": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(prefix="bench-plan-") as tmp:
        for n in sizes:
            figures[f"chain_{n}"] = _plan(chain_mission(Path(tmp) / f"chain-{n}.yaml", n))
            figures[f"layered_{n}"] = _plan(layered_mission(Path(tmp) / f"layered-{n}.yaml", n))
    figures["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    return figures
