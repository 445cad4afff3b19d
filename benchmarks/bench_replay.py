"""Bag replay throughput through the full runtime path, beside rosbags' raw read speed on the same bag.

The bag: the warthog south route (c0 c6 c7 c8 c9 c5, 38 s) driven by a smooth
route at 1.5 m/s, as ROS 2 MCAP with nav_msgs/Odometry at 80 Hz (one message per
control tick) and at 200 Hz (wheel odometry faster than the loop). Side by side,
in one process, each repeated and the best taken:

- raw: `rosbags.highlevel.AnyReader` reading and deserializing every message;
- read: `sil.bags` reading the odometry into a track (raw + conversion);
- replay: `prepare_replay` + `replay` (read, convert, then per tick the runtime's
  ControlTick: safety monitor, state machine, observation, ONNX policy), as fast as
  possible; also with the output flight record written (`--out`).

Figures are odometry messages per second; `ratio_*` is replay throughput over raw
read throughput. Goal (issue 9): >= 20,000 odometry messages/s through the full path; issue 18:
the same with the output record written, beside the run without it (the two alternate, 3 pairs
per repeat, best of each). The `cpu_*` figures are the same runs timed in this process's CPU time
(a shared machine's wall clock counts other processes); the 1-minute load average before and
after the run goes beside them.

`memory`: peak RSS of `vcrl replay` in its own process on 600-message bags with a stray zero stamp,
a 30-day gap and a 10-year jump, and on a bag of about 10 MB (goal: under 200 MB whatever the stamps).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

NAME = "replay"
SOUTH = ["start", "west", "south-west", "south", "south-east", "east", "goal"]


def _best(repeats: int, work: Any, clock: Any = time.perf_counter) -> tuple[float, Any]:
    best, value = float("inf"), None
    for _ in range(repeats):
        start = clock()
        value = work()
        best = min(best, clock() - start)
    return best, value


_PAIRS = 3
"""Alternated runs without and with the record, per repeat."""


def _raw_read(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    count = 0
    with AnyReader([path]) as reader:
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            count += 1
    return count


def _case(directory: Path, bundle: Any, rate_hz: float, repeats: int) -> dict[str, object]:
    from tests.sil.bagfactory import odometry_stream, route, write_bag
    from vcrl.core.mission import load_mission
    from vcrl.sil.bags import open_bag
    from vcrl.sil.replay import open_replay_record, prepare_replay, replay

    mission = load_mission(Path(__file__).resolve().parents[1] / "missions" / "warthog.yaml")
    trajectory = route([mission.waypoints[n] for n in SOUTH], rate_hz=rate_hz)
    bag = write_bag(directory / f"south-{rate_hz:g}hz", "ros2-mcap", [odometry_stream("ros2-mcap", trajectory)])
    initial = bundle.manifest.mission.task.initial

    raw_s, messages = _best(repeats, lambda: _raw_read(bag))

    def read() -> int:
        with open_bag(bag) as opened:
            return len(opened.odometry("/odom"))

    read_s, _ = _best(repeats, read)
    outputs = iter(range(_PAIRS * repeats))

    def with_record() -> Any:
        inp = prepare_replay(bag, initial)
        recorder = open_replay_record(directory / f"out-{rate_hz:g}-{next(outputs)}", inp, bundle)
        try:
            return replay(inp, bundle, recorder=recorder)
        finally:
            recorder.close()

    # The runs without and with the record alternate, each timed on the wall clock and in this
    # process's CPU time (on a shared machine the wall clock also counts the time other processes
    # held the cores), and the best of each is taken: this VM's speed drifts by a third within
    # seconds, and alternating puts both through the same drift.
    timed: dict[str, list[tuple[float, float]]] = {"replay": [], "record": []}
    result = None
    for _ in range(_PAIRS * repeats):
        for name, work in (("replay", lambda: replay(prepare_replay(bag, initial), bundle)), ("record", with_record)):
            wall, cpu = time.perf_counter(), time.process_time()
            outcome = work()
            timed[name].append((time.perf_counter() - wall, time.process_time() - cpu))
            result = outcome if name == "replay" else result
    assert result is not None and result.final_state.value == "succeeded", result
    replay_s, replay_cpu_s = (min(run[k] for run in timed["replay"]) for k in (0, 1))
    record_s, record_cpu_s = (min(run[k] for run in timed["record"]) for k in (0, 1))
    ticks = len(result.t)
    timings = result.timings
    return {
        "odometry_messages": messages,
        "ticks": ticks,
        "raw_read_msgs_per_s": messages / raw_s,
        "read_msgs_per_s": messages / read_s,
        "replay_msgs_per_s": messages / replay_s,
        "replay_ticks_per_s": ticks / replay_s,
        "replay_with_record_msgs_per_s": messages / record_s,
        "ratio_read_to_raw": raw_s / read_s,
        "ratio_replay_to_raw": raw_s / replay_s,
        "ratio_replay_with_record_to_raw": raw_s / record_s,
        # The runtime's own per-tick work (ControlTick); the mean shows what a loaded VM adds to the median.
        "runtime_tick_us_p50": timings["tick_us"]["p50"],  # type: ignore[index]
        "runtime_tick_us_mean": timings["tick_us"]["mean"],  # type: ignore[index]
        "runtime_inference_us_p50": timings["inference_us"]["p50"],  # type: ignore[index]
        "meets_20k_goal": messages / replay_s >= 20_000,
        "cpu_replay_msgs_per_s": messages / replay_cpu_s,
        "cpu_replay_with_record_msgs_per_s": messages / record_cpu_s,
        "cpu_record_over_replay": replay_cpu_s / record_cpu_s,
        "with_record_meets_20k_goal": messages / record_s >= 20_000,
        "cpu_with_record_meets_20k_goal": messages / record_cpu_s >= 20_000,
    }


MEMORY_PROBE = """
import sys
from vcrl.core.cli import main
code = main(sys.argv[1:])
# VmHWM: this process's own peak (ru_maxrss would also count the parent's pages at the fork).
peak = next(line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(code, peak)
"""


def _memory(directory: Path, bundle_dir: Path) -> dict[str, object]:
    """Peak RSS of `vcrl replay` (its own process) on bags with hostile stamps and on a ~10 MB bag."""
    import subprocess
    import sys

    from tests.sil.bagfactory import (
        EPOCH_NS,
        Stream,
        odometry_message,
        odometry_stream,
        route,
        typestore_of,
        write_bag,
    )
    from vcrl.core.mission import load_mission

    mission = load_mission(Path(__file__).resolve().parents[1] / "missions" / "warthog.yaml")
    trajectory = route([mission.waypoints[n] for n in SOUTH], rate_hz=80.0)
    day = 86_400 * 10**9
    store = typestore_of("ros2-mcap")

    def stamped(name: str, shift: Any) -> Path:
        messages = []
        for i in range(600):
            msg = odometry_message(store, "ros2-mcap", shift(i, EPOCH_NS + i * 12_500_000), float(trajectory.x[i]),
                                   float(trajectory.y[i]), float(trajectory.psi[i]), 1.5, 0.0, seq=i)
            messages.append((EPOCH_NS + i * 12_500_000, msg))
        return write_bag(directory / name, "ros2-mcap", [Stream("/odom", "nav_msgs/msg/Odometry", messages)])

    bags = {
        "stray_zero": stamped("zero", lambda i, ns: 0 if i == 17 else ns),
        "gap_30_days": stamped("gap30", lambda i, ns: ns + 30 * day if i >= 300 else ns),
        "jump_10_years": stamped("jump10", lambda i, ns: ns + 3650 * day if i >= 300 else ns),
    }
    long = route([mission.waypoints[n] for n in SOUTH], rate_hz=280.0)  # about 10 MB
    bags["regular_10mb"] = write_bag(directory / "big", "ros2-mcap", [odometry_stream("ros2-mcap", long)])
    figures: dict[str, object] = {}
    for name, bag in bags.items():
        size = sum(p.stat().st_size for p in (bag.iterdir() if bag.is_dir() else [bag]))
        out = subprocess.run(
            [sys.executable, "-c", MEMORY_PROBE, "replay", str(bag), "--bundle", str(bundle_dir)],
            capture_output=True, text=True, timeout=600,
        )
        code, rss_kb = out.stdout.strip().splitlines()[-1].split()
        figures[name] = {"bag_mb": size / 1e6, "exit_code": int(code), "peak_rss_mb": int(rss_kb) / 1024,
                         "under_200mb": int(rss_kb) / 1024 < 200}
    return figures


def run(quick: bool) -> dict[str, object]:
    from tests.fixtures.bundles import make_test_bundle
    from vcrl.runtime.bundle import load_bundle

    repeats = 1 if quick else 3
    # The wall-clock figures depend on what else the machine runs: its load goes beside them.
    figures: dict[str, object] = {"load_average_1min_before": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        directory = Path(tmp)
        bundle_dir = make_test_bundle(directory / "bundle")
        bundle = load_bundle(bundle_dir)
        figures["odom_80hz"] = _case(directory, bundle, 80.0, repeats)
        figures["memory"] = _memory(directory, bundle_dir)
        if not quick:
            figures["odom_200hz"] = _case(directory, bundle, 200.0, repeats)
    figures["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    return figures
