"""Python-heap memory the guard allocates per decision (tracemalloc), from the demo artifacts.

Prints the net growth over 200 soft corrections (a leak check) and the transient peak of a
single soft-correction and a single gated decision. Run: `make bench-alloc`.
"""

from __future__ import annotations

import tracemalloc

import numpy as np

from guardrl.experiments import artifacts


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


if __name__ == "__main__":
    main()
