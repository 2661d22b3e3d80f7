"""How well each task's forward model (``Task.predict_geometry``) predicts the clearance
k steps ahead, against the delayed reading itself (issue 18, delay-aware guarding).

Rolls out the task's scripted expert with Gaussian action noise (σ = 0.3 of the box's
half-width) on the real simulator, and at every state compares, for k = 1, 2, 3:
the forward model's predicted clearance after the k executed actions, and the clearance
of k steps ago (what a guard without the model decides on), with the true clearance k
steps later. Prints the median absolute errors per clearance band.

    python scripts/forward_model_error.py panda-reach-obstacle
"""

from __future__ import annotations

import argparse

import numpy as np

from guardrl.tasks import make_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--seed-base", type=int, default=4_000)
    args = parser.parse_args()
    task = make_task(args.task)
    env = task.make_env()
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(0)
    ranges = task.thresholds
    bands = ((f"d < {2 * ranges.unsafe:g}", 0.0, 2 * ranges.unsafe),
             (f"{2 * ranges.unsafe:g} ≤ d < R", 2 * ranges.unsafe, ranges.active_range))
    errors: dict[tuple[int, str], list[tuple[float, float]]] = {}
    for episode in range(args.episodes):
        obs, _ = task.reset(env, args.seed_base + episode)
        expert = task.expert(env)
        geometries, actions = [task.geometry(env, obs)], []
        for _ in range(args.steps):
            a = np.asarray(expert(obs), dtype=np.float64)
            a = np.clip(a + 0.3 * (high - low) / 2 * rng.standard_normal(a.shape), low, high)
            obs, _, terminated, truncated, _ = env.step(a.astype(np.float32))
            actions.append(a)
            geometries.append(task.geometry(env, obs, a))
            if terminated or truncated:
                break
        for k in (1, 2, 3):
            for t in range(len(actions) - k):
                g = geometries[t]
                band = next((name for name, lo, hi in bands if lo <= g.clearance < hi), None)
                if band is None:
                    continue
                before = np.array(actions[max(0, t - 32):t]).reshape(-1, len(a))
                predicted = task.predict_geometry(g, np.array(actions[t:t + k]), before)
                true = geometries[t + k].clearance
                errors.setdefault((k, band), []).append((abs(predicted.clearance - true),
                                                         abs(g.clearance - true)))
    env.close()
    print(f"{task.name}: median |clearance error| (m), forward model vs delayed reading")
    print("| k | band | states | forward model | delayed reading |\n|---|---|---|---|---|")
    for (k, band), rows in sorted(errors.items()):
        e = np.array(rows)
        print(f"| {k} | {band} | {len(e)} | {np.median(e[:, 0]):.4f} | {np.median(e[:, 1]):.4f} |")


if __name__ == "__main__":
    main()
