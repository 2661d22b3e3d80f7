"""Python-heap memory the guard allocates per decision (tracemalloc), from the demo artifacts.

Prints the net growth over 200 soft corrections (a leak check) and the transient peak of a
single soft-correction and a single gated decision. Then the cost of the audit log
(:class:`guardrl.runtime.audit.DecisionLog`): the same states decided with and without
``DecisionLog.append`` after each decision (extra µs per decision, chunk flushes included),
the append timed around each call, and the write of one chunk. Run: `make bench-alloc`.
"""

from __future__ import annotations

import tempfile
import time
import tracemalloc
from collections import Counter
from pathlib import Path

import numpy as np

import guardrl
from guardrl.experiments import artifacts
from guardrl.runtime.audit import DecisionLog
from guardrl.runtime.bundle import DEMO_BUNDLE


def main() -> None:
    root = artifacts.ARTIFACTS / "pointmaze-medium"
    guard = artifacts.load_guard("pointmaze-medium", root / "online" / "seed0",
                                root / "critic" / "critic.pt", "soft_only",
                                np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    # a state close to a wall and approaching it, whose nominal action triggers correction
    phi = np.array([1.0, 0.0, -1.0, 0.2, 1.0, 2.0, 0.3], dtype=np.float32)
    action = np.array([-0.9, 0.3], dtype=np.float32)
    for _ in range(50):  # warm up buffers and caches
        guard.decide(phi, action, 0.2, 1.0)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(200):
        _, decision = guard.decide(phi, action, 0.2, 1.0)
    after = tracemalloc.take_snapshot()
    growth = sum(s.size_diff for s in after.compare_to(before, "lineno"))
    print(f"tier {decision.tier.label}: net heap growth over 200 decisions {growth} B")
    for label, approach in (("soft", 1.0), ("gated", -1.0)):
        tracemalloc.reset_peak()
        start, _ = tracemalloc.get_traced_memory()
        _, decision = guard.decide(phi, action, 0.2, approach)
        _, peak = tracemalloc.get_traced_memory()
        print(f"{label} ({decision.tier.label}) decision: transient peak {peak - start} B")
    tracemalloc.stop()
    logging_overhead()


def logging_overhead(pairs: int = 15, chunk_rows: int = 1024) -> None:
    """What the audit log costs the deployed demo guard per decision.

    The 1,437 PointMaze Medium states recorded from the demo guard's guarded evaluation
    (tests/golden/states.npz) are decided in order (lock released at each episode start,
    generator reseeded, so every pass takes the same decisions), in ``pairs`` interleaved
    pairs of passes: one with ``DecisionLog.append`` after each decision, one without. Prints
    the median over the pairs of the extra time per decision (chunk flushes included), the
    append itself timed around each call in the logged passes (mean with the flushes,
    median, max), and the write of one chunk.
    """
    guard = guardrl.load(DEMO_BUNDLE)
    recorded = np.load(Path(__file__).resolve().parents[1] / "tests" / "golden" / "states.npz")
    episode = recorded["episode"]
    starts = np.r_[True, episode[1:] != episode[:-1]].tolist()
    states = list(zip(recorded["features"].astype(np.float32), recorded["nominal"],
                      recorded["clearance"].tolist(), recorded["approach"].tolist(),
                      strict=True))
    n = len(states)
    append_seconds: list[float] = []
    clock = time.perf_counter

    def run(log: DecisionLog | None) -> float:
        guard.reseed(0)
        t0 = clock()
        if log is None:
            for start, (p, a, c, v) in zip(starts, states, strict=True):
                if start:
                    guard.reset()
                guard.decide(p, a, c, v)
        else:
            for step, (start, (p, a, c, v)) in enumerate(zip(starts, states, strict=True)):
                if start:
                    guard.reset()
                action, decision = guard.decide(p, a, c, v)
                log.append(decision, episode=0, step=step, nominal=a, executed=action,
                           clearance=c, approach=v)
        return clock() - t0

    def run_timing_appends(log: DecisionLog) -> None:
        guard.reseed(0)
        for step, (start, (p, a, c, v)) in enumerate(zip(starts, states, strict=True)):
            if start:
                guard.reset()
            action, decision = guard.decide(p, a, c, v)
            t0 = clock()
            log.append(decision, episode=0, step=step, nominal=a, executed=action,
                       clearance=c, approach=v)
            append_seconds.append(clock() - t0)

    with tempfile.TemporaryDirectory() as tmp:
        extra, plain = [], []
        for r in range(pairs + 1):  # the first pair warms up
            with DecisionLog(Path(tmp) / f"pass{r}", chunk_rows=chunk_rows) as log:
                without = run(None)
                with_log = run(log)
            if r:
                extra.append((with_log - without) / n)
                plain.append(without / n)
        with DecisionLog(Path(tmp) / "timed", chunk_rows=chunk_rows) as log:
            for _ in range(3):
                run_timing_appends(log)
        guard.reseed(0)
        tiers = Counter()
        for start, (p, a, c, v) in zip(starts, states, strict=True):
            if start:
                guard.reset()
            tiers[guard.decide(p, a, c, v)[1].tier.label] += 1
        print(f"audit log: decide {np.median(plain) * 1e6:.1f} µs per decision (mean over "
              f"{n} recorded states: {dict(tiers)}); with DecisionLog.append after each: "
              f"{np.median(extra) * 1e6:+.2f} µs per decision (median of {pairs} paired "
              f"passes; quartiles {np.percentile(extra, 25) * 1e6:+.2f} / "
              f"{np.percentile(extra, 75) * 1e6:+.2f}; chunk_rows {chunk_rows}, flushes "
              "included)")
        us = np.asarray(append_seconds) * 1e6
        print(f"audit log: DecisionLog.append timed around each call: mean {us.mean():.2f} µs "
              f"per decision with the flushes, median {np.median(us):.2f} µs, max "
              f"{us.max() / 1e3:.2f} ms (a chunk flush)")
        flushes = []
        with DecisionLog(Path(tmp) / "flush", chunk_rows=chunk_rows) as log:
            guard.reseed(0)
            decisions = [guard.decide(p, a, c, v) for p, a, c, v in states[: chunk_rows - 1]]
            for _ in range(7):
                for step, ((action, decision), (_, a, c, v)) in enumerate(
                        zip(decisions, states, strict=False)):
                    log.append(decision, episode=0, step=step, nominal=a, executed=action,
                               clearance=c, approach=v)
                t0 = clock()
                log.flush()
                flushes.append(clock() - t0)
        flush_ms = float(np.median(flushes)) * 1e3
        print(f"audit log: one {chunk_rows - 1}-row chunk written in {flush_ms:.2f} ms "
              f"({flush_ms * 1e3 / (chunk_rows - 1):.2f} µs per row)")


if __name__ == "__main__":
    main()
