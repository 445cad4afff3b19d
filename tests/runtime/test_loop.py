"""The fixed-rate loop: deadlines on a grid, skipped deadlines after stalls, timing statistics."""

from __future__ import annotations

import time

import numpy as np
import pytest

from vcrl.runtime.loop import FixedRateLoop, LockstepLoop, TimingStats
from vcrl.runtime.telemetry import MonotonicClock, VehicleClock


class SteppedClock:
    """Simulated time: every read advances 1 us, `idle` jumps ahead; deterministic loop tests."""

    def __init__(self) -> None:
        self.t = 1000.0
        self.idles: list[float] = []

    def now(self) -> float:
        self.t += 1e-6
        return self.t

    def idle(self, timeout: float) -> None:
        self.idles.append(timeout)
        self.t += timeout


def test_timing_stats_percentiles_max_and_mean() -> None:
    rng = np.random.default_rng(3)
    values = rng.exponential(1e-4, 5000)
    stats = TimingStats(capacity=1 << 13)
    for v in values:
        stats.add(float(v))
    s = stats.summary()
    assert s.samples == 5000
    assert s.p50 == pytest.approx(float(np.percentile(values, 50)))
    assert s.p99 == pytest.approx(float(np.percentile(values, 99)))
    assert s.max == values.max() and s.mean == pytest.approx(values.mean())


def test_timing_stats_percentiles_cover_the_newest_window_max_covers_all() -> None:
    stats = TimingStats(capacity=100)
    stats.add(5.0)
    for _ in range(100):
        stats.add(1.0)
    s = stats.summary()
    assert (s.p99, s.max, s.samples) == (1.0, 5.0, 101)
    assert np.isnan(TimingStats().summary().p50)


def test_deadlines_stay_on_the_grid_and_idle_stops_short_of_the_spin() -> None:
    clock = SteppedClock()
    loop = FixedRateLoop(80.0, clock, spin=0.001, idle=clock.idle)
    loop.start()
    t0 = clock.t
    ticks = [loop.wait() for _ in range(200)]
    assert [t.number for t in ticks] == list(range(200))
    for t in ticks:
        assert t.deadline == pytest.approx(t0 + t.number / 80.0, abs=2e-6)
        assert 0.0 <= t.woke - t.deadline < 1e-5
    assert max(clock.idles) <= 1 / 80 - 0.001 + 1e-5
    assert (loop.missed, loop.late, loop.overruns) == (0, 0, 0)


def test_a_stall_skips_missed_deadlines_and_returns_to_the_grid() -> None:
    clock = SteppedClock()
    period = 1 / 80
    loop = FixedRateLoop(80.0, clock, idle=clock.idle)
    loop.start()
    t0 = clock.t
    loop.wait()
    loop.wait()
    clock.t += 3.5 * period  # the tick's work stalls (a VM hiccup)
    late = loop.wait()
    assert loop.overruns == 1
    assert late.missed == 2 and late.number == 4  # deadlines 2 and 3 were skipped, not burst through
    assert late.woke - late.deadline == pytest.approx(0.5 * period, abs=1e-4)
    assert loop.late == 1
    after = loop.wait()
    assert after.number == 5 and after.deadline == pytest.approx(t0 + 5 * period, abs=1e-5)
    assert after.woke - after.deadline < 1e-5
    assert (loop.ticks, loop.missed) == (4, 2)


def test_real_clock_ticks_never_drift_or_burst() -> None:
    """What holds on any load: deadlines counted, not slipped; stalls skip deadlines, never burst.
    The wake error is a figure, not a pass/fail: benchmarks/bench_loop.py measures it idle and loaded."""
    loop = FixedRateLoop(200.0, MonotonicClock())
    loop.start()
    start = time.monotonic()
    numbers = [loop.wait().number for _ in range(100)]
    elapsed = time.monotonic() - start
    # No drift: 100 ticks span 99 periods plus whatever was skipped, never more.
    assert numbers[-1] == 99 + loop.missed
    assert numbers == sorted(set(numbers))
    assert elapsed >= numbers[-1] / 200.0 - 1e-4  # never early
    s = loop.wake_error.summary()
    assert s.samples == 100 and s.p50 >= 0.0
    stats = loop.stats()
    assert stats["ticks"] == 100 and stats["rate_hz"] == 200.0


def test_rate_must_be_positive() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        FixedRateLoop(0.0, MonotonicClock())


class BeaconPeer:
    """A vehicle's end of the lockstep link, scripted: `idle` delivers the next queued beacon."""

    def __init__(self, clock: VehicleClock, beacons: list[float]) -> None:
        self.clock = clock
        self.queue = list(beacons)
        self.newest: float | None = None
        self.answered: list[float] = []
        self.idles = 0

    def beacon(self) -> float | None:
        return self.newest

    def tick_done(self) -> None:
        if self.newest is not None and (not self.answered or self.answered[-1] != self.newest):
            self.answered.append(self.newest)

    def idle(self, timeout: float) -> None:
        del timeout
        self.idles += 1
        if self.queue:
            self.newest = self.queue.pop(0)
            self.clock.observe(self.newest)


def test_vehicle_clock_stands_still_between_beacons_and_never_runs_back() -> None:
    wall = [100.0]
    clock = VehicleClock(wall=lambda: wall[0])
    assert clock.now() == 0.0
    clock.observe(1.25)
    wall[0] += 50.0  # a starved process: the simulated time does not move
    assert clock.now() == 1.25
    clock.run_free()
    wall[0] += 2.0
    assert clock.now() == pytest.approx(3.25) and clock.free_running
    clock.observe(2.0)  # older than the free-running time: waited out, not stepped back
    assert clock.now() == pytest.approx(3.25) and not clock.free_running
    clock.observe(4.0)
    assert clock.now() == 4.0 and clock.beacons == 3


def test_lockstep_ticks_once_per_beacon_and_answers_each_after_its_tick() -> None:
    clock = VehicleClock()
    period_ns = 12_500_000
    peer = BeaconPeer(clock, [k * period_ns * 1e-9 for k in range(6)])
    loop = LockstepLoop(80.0, clock, peer, idle=peer.idle)
    loop.start()
    ticks = []
    for _ in range(6):
        tick = loop.wait()
        ticks.append((tick.number, clock.now()))
        assert peer.answered == [k * period_ns * 1e-9 for k in range(len(ticks) - 1)], "answered after the tick"
    # Tick 0 at time 0 needs no beacon; then each beacon allows exactly the tick of its period.
    assert [n for n, _ in ticks] == list(range(6))
    assert [t for _, t in ticks][1:] == [k * period_ns * 1e-9 for k in range(1, 6)]
    assert loop.missed == loop.late == loop.free_runs == 0
    # One wake per beacon: the one at time 0 (tick 0's, which ran without waiting) and one per later tick.
    assert loop.wakes == peer.idles == 6
    assert loop.stats()["wakes_per_tick"] == 1.0


def test_lockstep_answers_at_once_a_beacon_that_brings_no_deadline() -> None:
    clock = VehicleClock()
    # A vehicle at 160 Hz and a loop at 80 Hz: every other beacon falls between deadlines.
    peer = BeaconPeer(clock, [k * 0.00625 for k in range(1, 5)])
    loop = LockstepLoop(80.0, clock, peer, idle=peer.idle)
    loop.start()
    loop.wait()
    assert loop.wait().number == 1 and peer.answered == [0.00625]
    assert loop.wait().number == 2 and peer.answered == pytest.approx([0.00625, 0.0125, 0.01875])
    assert loop.wakes == 4, "a beacon between deadlines costs a wake of its own"


def test_lockstep_runs_free_when_the_vehicle_falls_silent() -> None:
    wall = [0.0]
    clock = VehicleClock(wall=lambda: wall[0])

    class Silent:
        def beacon(self) -> float | None:
            return None

        def tick_done(self) -> None:
            pass

    def idle(timeout: float) -> None:
        wall[0] += 1.0

    loop = LockstepLoop(80.0, clock, Silent(), idle=idle, silence=5.0, wall=lambda: wall[0])
    loop.start()
    loop.wait()
    tick = loop.wait()  # no beacon ever: after 5 wall seconds the clock runs on the wall clock
    assert loop.free_runs == 1 and clock.free_running
    assert tick.number >= 1 and loop.missed == tick.number - 1, "the free clock's skipped deadlines are counted"
