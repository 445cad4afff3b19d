"""The full control tick, the daemon's start-up and its memory.

1. Full tick in one process, over real UDP on 127.0.0.1: a pymavlink peer sends
   LOCAL_POSITION_NED + ATTITUDE; the timed part is the link parsing them, the safety
   check, the state machine (observation + ONNX inference) and the command encoded
   and sent. Reported as p50 / p99 / p99.9 with its parts (parse, inference, send),
   under the normal scheduler and under SCHED_FIFO (as the daemon runs when permitted).
   Goal p99 <= 120 us. Measured twice in the same process, interleaved in blocks so
   machine load hits both alike (the load average is in the figures):
   `before` is the tick as the issue measured it: the link decoding with pymavlink's
   parser (as it did until it owned its decoder) and each inference through
   `InferenceSession.run_with_iobinding` (as `runtime.policy` did until it called the
   native binding); `after` is the code as it is. The smaller Python-level savings of
   the same work (safety's finite test, the wire's NamedTuple builds, observe's dispatch)
   are in both, so the difference understates the change.
2. `python -m vcrl.runtime` as its own process against the scripted autopilot: time from
   spawning it to its first command at the vehicle (goal <= 1 s) and to its first
   motion command (this one also waits for the vehicle's 1 Hz heartbeat and for
   the telemetry streams it asks for), its resident memory (goal <= 80 MB) and
   whether any heavy stack (torch & co.) is mapped into it; also `vcrl run --help`'s
   wall time, the import of the daemon alone, and the resident memory as each of the
   daemon's libraries is imported (what its memory is made of).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.core.frames import yaw_ned_from_enu
from vcrl.runtime.bundle import Bundle, load_bundle
from vcrl.runtime.daemon import build_mission
from vcrl.runtime.link import _HANDLERS, LinkConfig, MavlinkLink, mavlink
from vcrl.runtime.loop import ControlTick, TickTimings, realtime
from vcrl.runtime.mission import MissionConfig, MissionState
from vcrl.runtime.policy import Policy
from vcrl.runtime.safety import SafetyConfig, SafetyMonitor
from vcrl.runtime.telemetry import MonotonicClock

NAME = "tick"
ROOT = Path(__file__).resolve().parent.parent
FIFO_PRIORITY = 10
HEAVY = ("torch", "stable_baselines3", "gymnasium", "pybullet", "cvxpy", "matplotlib")


def _summary(values: list[float]) -> dict[str, float]:
    us = np.asarray(values) * 1e6
    p50, p99, p999 = np.percentile(us, [50.0, 99.0, 99.9])
    return {"p50_us": float(p50), "p99_us": float(p99), "p99_9_us": float(p999), "max_us": float(us.max()),
            "mean_us": float(us.mean())}


class PymavlinkDecodeLink(MavlinkLink):
    """The link with pymavlink's parser in place of its own (the `before` figure): each read fed to
    `MAVLink.parse_buffer`, each message to the same handlers (pymavlink's messages carry the same
    field names)."""

    def open(self) -> None:
        super().open()
        self._mav: Any = mavlink.MAVLink(None)
        self._mav.robust_parsing = True

    def poll(self) -> int:
        assert self.transport is not None
        count = 0
        for data, _ in self.transport.receive():
            now = self.clock.now()
            for msg in self._mav.parse_buffer(data) or ():
                if msg.get_type() == "BAD_DATA" or msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
                    continue
                count += 1
                self.counters.received += 1
                handler = self._handlers.get(msg.get_msgId())
                if handler is not None:
                    handler(self, msg, now)
        if self._dirty:
            self._combine()
        return count


assert _HANDLERS  # the same handlers serve both links


def _public_inference(bundle: Bundle) -> Bundle:
    """The bundle's policies running each inference through the public `run_with_iobinding` wrapper
    (the `before` path: its per-call WebGPU capture checks included)."""
    for policy in bundle.policies.values():
        assert isinstance(policy, Policy)
        policy._run_bound = functools.partial(policy.session.run_with_iobinding, policy._binding)
    return bundle


VARIANTS: dict[str, tuple[type[MavlinkLink], Callable[[Bundle], Bundle]]] = {
    "before": (PymavlinkDecodeLink, _public_inference),
    "after": (MavlinkLink, lambda bundle: bundle),
}


def _full_tick(bundle: Bundle, ticks: int, link_class: type[MavlinkLink] = MavlinkLink) -> dict[str, Any]:
    from pymavlink import mavutil

    clock = MonotonicClock()
    timings = TickTimings()
    mission = build_mission(bundle, timings, MissionConfig())
    peer: Any = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
    link = link_class(LinkConfig(url=f"udpout:127.0.0.1:{peer.port.getsockname()[1]}"), clock)
    link.open()
    assert peer.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0) is not None
    mav = peer.mav
    mav.heartbeat_send(10, 3, 1 | 128, 15, 4)  # ground rover, ArduPilot, custom mode + armed, GUIDED
    x, y, psi = bundle.manifest.mission.task.initial
    yaw = yaw_ned_from_enu(psi)
    control = ControlTick(mission, SafetyMonitor(SafetyConfig("GUIDED")), link, link, timings)
    parse: list[float] = []
    total: list[float] = []
    started = time.monotonic()
    for i in range(ticks):
        if i % 80 == 0:
            mav.heartbeat_send(10, 3, 1 | 128, 15, 4)
            while peer.recv_msg() is not None:  # keep the peer's socket drained
                pass
        # The robot creeps forward inside c0's entry set; the samples are new each tick.
        north, east = y, x + 1.0 * (i % 1000) / 1000.0
        mav.local_position_ned_send(10 * i + 10, north, east, 0.0, 0.5 * math.cos(yaw), 0.5 * math.sin(yaw), 0.0)
        mav.attitude_send(10 * i + 10, 0.0, 0.0, yaw, 0.0, 0.0, 0.01)
        t0 = time.perf_counter()
        link.poll()
        t1 = time.perf_counter()
        out = control(clock.now())
        t2 = time.perf_counter()
        if i > 0:  # the first tick starts the mission
            assert out.state is MissionState.EXECUTING and out.command is not None, out
            parse.append(t1 - t0)
            total.append(t2 - t0)
    elapsed = time.monotonic() - started
    link.close()
    peer.close()
    return {
        "full_tick": total,
        "parse_two_messages": parse,
        "inference": list(timings.inference.window()),
        "send": list(timings.send.window()),
        "mission_tick_without_parse": list(timings.work.window()),
        "wall_s": elapsed,
    }


def _rss_mb(pid: int) -> dict[str, float]:
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, value = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            fields[name] = int(value.split()[0]) / 1024.0
    return fields


def _heavy_mapped(pid: int) -> list[str]:
    maps = Path(f"/proc/{pid}/maps").read_text()
    return sorted({name for name in HEAVY if f"/{name}/" in maps})


def _daemon_process(bundle_dir: Path) -> dict[str, Any]:
    sys.path.insert(0, str(ROOT))
    from tests.runtime.mavlink_peer import AutopilotPeer

    x, y, psi = load_bundle(bundle_dir).manifest.mission.task.initial
    with AutopilotPeer(north=y, east=x, yaw_ned=yaw_ned_from_enu(psi)).start() as peer:
        spawned = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, "-m", "vcrl.runtime", str(bundle_dir), "--connect", peer.url, "--rt-priority", "0"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        first = first_motion = None
        deadline = spawned + 15.0
        while time.monotonic() < deadline and first_motion is None:
            commands = peer.commands_since(spawned)
            if commands and first is None:
                first = commands[0].time - spawned
            moving = [c for c in commands if c.vx > 0.0]
            if moving:
                first_motion = moving[0].time - spawned
            time.sleep(0.005)
        time.sleep(1.0)  # a second of flight, then its memory
        rss = _rss_mb(proc.pid)
        heavy = _heavy_mapped(proc.pid)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    return {
        "start_to_first_command_s": first,
        "start_to_first_motion_command_s": first_motion,
        "rss_mb": rss.get("VmRSS"),
        "peak_rss_mb": rss.get("VmHWM"),
        "heavy_stacks_mapped": heavy,
        "exit_code_after_sigterm": proc.returncode,
        "stderr": err.strip()[-300:],
    }


def _decode_only(repeats: int = 2000) -> dict[str, float]:
    """Decoding LOCAL_POSITION_NED + ATTITUDE alone, pymavlink's parser against the link's, in microseconds
    (median of interleaved runs: the part of the tick the owned decoder replaces, least disturbed by load)."""
    from vcrl.runtime import wire

    mav: Any = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [bytes(mav.local_position_ned_encode(1000, 1.0, 2.0, 0.0, 0.5, 0.1, 0.0).pack(mav)),
              bytes(mav.attitude_encode(1000, 0.0, 0.0, 0.3, 0.0, 0.0, 0.01).pack(mav))]
    parser: Any = mavlink.MAVLink(None)
    parser.robust_parsing = True
    before, after = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for data in frames:
            parser.parse_buffer(data)
        t1 = time.perf_counter()
        for data in frames:
            for frame in wire.parse(data).frames:
                wire.decode(frame)
        t2 = time.perf_counter()
        before.append(t1 - t0)
        after.append(t2 - t1)
    return {"pymavlink_us": float(np.median(before)) * 1e6, "owned_us": float(np.median(after)) * 1e6}


def _before_after(bundle_dir: Path, ticks: int, blocks: int = 8) -> dict[str, Any]:
    """`before` and `after` (see the module's docstring), alternating in blocks of ticks // blocks;
    each figure pools the samples of all its blocks, and every block's p99 shows the spread."""
    bundles = {name: prepare(load_bundle(bundle_dir)) for name, (_, prepare) in VARIANTS.items()}
    samples: dict[str, dict[str, list[float]]] = {name: {} for name in VARIANTS}
    by_block: dict[str, list[float]] = {name: [] for name in VARIANTS}
    load_before = os.getloadavg()
    for _ in range(blocks):
        for name, (link_class, _) in VARIANTS.items():
            figures = _full_tick(bundles[name], ticks // blocks, link_class)
            by_block[name].append(round(_summary(figures["full_tick"])["p99_us"], 1))
            for key, values in figures.items():
                if key != "wall_s":
                    samples[name].setdefault(key, []).extend(values)
    out: dict[str, Any] = {name: {"ticks": len(parts["full_tick"])} | {key: _summary(values) for key, values in parts.items()}
                           for name, parts in samples.items()}
    out["p99_by_block_us"] = by_block
    out["load_average_1min"] = {"start": load_before[0], "end": os.getloadavg()[0]}
    out["side_by_side_us"] = {
        stat: {name: round(out[name]["full_tick"][f"{stat}_us"], 1) for name in VARIANTS}
        for stat in ("p50", "p99", "p99_9")
    }
    return out


def _wall(command: list[str], repeats: int = 3) -> float:
    """Median wall time (s) of running `command` to its end."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


_RSS_STAGES = """
import sys
def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
out = {"python": rss()}
from vcrl.runtime.run_cli import lean_pymavlink
lean_pymavlink()  # as the daemon's process does
for name in sys.argv[1:]:
    __import__(name)
    out[name] = rss()
print(out)
"""
RSS_STAGES = ("numpy", "onnxruntime", "pymavlink.dialects.v20.common", "vcrl.runtime.bundle", "vcrl.runtime.daemon")
"""The daemon's libraries in import order: the resident memory after each says what its memory is made of."""


def _startup() -> dict[str, Any]:
    import ast

    out = subprocess.run([sys.executable, "-c", _RSS_STAGES, *RSS_STAGES], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    stages = ast.literal_eval(out.stdout.strip())
    names = list(stages)
    sources = [*ROOT.glob("core/*.py"), *ROOT.glob("runtime/*.py")]
    cached = [path for path in sources if any((path.parent / "__pycache__").glob(f"{path.stem}.*.pyc"))]
    return {
        # Without its bytecode cache (PYTHONDONTWRITEBYTECODE and a fresh tree) every start compiles
        # the sources again: core.manifest and core.mission alone take about 85 ms then.
        "bytecode_cached_modules": f"{len(cached)} of {len(sources)} (core, runtime)",
        "cli_run_help_s": _wall([sys.executable, "-m", "vcrl.core.cli", "run", "--help"]),
        "import_daemon_s": _wall([sys.executable, "-c", "from vcrl.runtime.run_cli import lean_pymavlink; "
                                  "lean_pymavlink(); import vcrl.runtime.daemon"]),
        "rss_mb_after_import": stages,
        "rss_mb_added_by": {name: round(stages[name] - stages[prev], 1) for prev, name in itertools.pairwise(names)},
    }


def _lockstep_wakes(tmp: Path) -> dict[str, Any] | None:
    """A lockstep SIL flight (`vcrl sil`, the short two-subtask mission): how often the daemon woke per tick
    (once is the goal: the vehicle sends each period's messages with its beacon). None without the sil extra."""
    import importlib.util

    if importlib.util.find_spec("pybullet") is None:
        return None
    from tests.fixtures.bundles import make_test_bundle
    from tests.sil.conftest import SHORT_MISSION_YAML

    mission = tmp / "sil-short.yaml"
    mission.write_text(SHORT_MISSION_YAML, encoding="utf-8")
    bundle = make_test_bundle(tmp / "two", mission, ["s0", "s1"])
    started = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "vcrl.core.cli", "sil", str(bundle), "--mission", str(mission), "--seed",
                          "5", "--out", str(tmp / "sil"), "--json"], cwd=ROOT, capture_output=True, text=True, check=True)
    (flight,) = json.loads(out.stdout)["runs"]
    loop = flight["ticks"]["loop"]
    return {"outcome": flight["outcome"], "ticks": loop["ticks"], "wakes": loop.get("wakes"),
            "wakes_per_tick": loop.get("wakes_per_tick"), "wall_s": time.perf_counter() - started}


def run(quick: bool) -> dict[str, Any]:
    sys.path.insert(0, str(ROOT))
    from tests.fixtures.bundles import make_test_bundle

    ticks = 2000 if quick else 20000
    with tempfile.TemporaryDirectory() as tmp:
        bundle_dir = make_test_bundle(Path(tmp) / "bundle", subtask_ids=["c0"])
        figures: dict[str, Any] = {
            "decode_two_messages_median": _decode_only(),
            "in_process_normal_scheduling": _before_after(bundle_dir, ticks),
        }
        # The daemon's loop runs SCHED_FIFO when the OS permits (--rt-priority, default 10).
        with realtime(FIFO_PRIORITY) as scheduling:
            if scheduling.startswith("SCHED_FIFO"):
                figures["in_process_fifo"] = _before_after(bundle_dir, ticks)
        figures["daemon_process"] = _daemon_process(bundle_dir)
        figures["startup"] = _startup()
        figures["lockstep_sil"] = _lockstep_wakes(Path(tmp))
    pair = figures.get("in_process_fifo", figures["in_process_normal_scheduling"])
    tick = pair["after"]["full_tick"]
    daemon = figures["daemon_process"]
    figures["goals"] = {
        "full_tick_p99_le_120us": tick["p99_us"] <= 120.0,
        "full_tick_p99_measured_under": "SCHED_FIFO" if "in_process_fifo" in figures else "normal scheduling",
        "full_tick_p99_before_us": pair["before"]["full_tick"]["p99_us"],
        "full_tick_p99_after_us": tick["p99_us"],
        "start_to_first_command_le_1s": daemon["start_to_first_command_s"] is not None
        and daemon["start_to_first_command_s"] <= 1.0,
        "rss_le_80mb": daemon["rss_mb"] is not None and daemon["rss_mb"] <= 80.0,
        "no_heavy_stack": daemon["heavy_stacks_mapped"] == [],
    }
    return figures
