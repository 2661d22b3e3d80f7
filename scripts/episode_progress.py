"""How far one episode gets: position, distance to the goal and tiers, every few steps.

Rolls out rows of ``guardrl evaluate`` (``nominal``, ``guardrail``, any guard row name) on
the given episode seeds and prints one JSON line per row and episode: the distance to the
goal and the position every ``--every`` steps, the collisions, the tier counts and where
the episode ended; then, per further row, a ``summary`` line against the first row on the
episodes both succeed on (total steps, path length and mean speed, as ratios). Used to
see why a guarded Large episode fails that the nominal succeeds on (the held-out seeds
are ``guardrl.seeds.EVAL_SEED_BASE`` + i)::

    python scripts/episode_progress.py pointmaze-large RUN 900000003 900000022 900000023 \\
        --methods nominal guardrail
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np

from guardrl.evaluation.rollout import run_episode
from guardrl.experiments.artifacts import method_policy
from guardrl.nominal.load import nominal_factory, run_nominal_factory
from guardrl.runtime.records import Tier
from guardrl.tasks import make_task

TIERS = {int(t): t.label for t in Tier}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("seeds", type=int, nargs="+")
    parser.add_argument("--training-seed", type=int, default=0)
    parser.add_argument("--methods", nargs="+", default=["nominal", "guardrail"])
    parser.add_argument("--every", type=int, default=50, help="steps between samples")
    parser.add_argument("--nominal", type=Path, default=None,
                        help="the nominal of every row instead of RUN/nominal/actor.pt "
                             "(as guardrl evaluate --nominal)")
    args = parser.parse_args()
    task = make_task(args.task)
    env = task.make_env()
    make_nominal = (run_nominal_factory(task, args.run_dir) if args.nominal is None
                    else nominal_factory(task, args.nominal))
    runs: dict[str, dict[int, tuple[bool, int, float]]] = {}
    for method in args.methods:
        policy = method_policy(task, env, method, args.run_dir, args.training_seed, make_nominal)
        for seed in args.seeds:
            trace: list[dict[str, object]] = []
            m = run_episode(task, env, policy, seed, trace=trace)
            goal = np.asarray(env.unwrapped.goal, dtype=np.float64)
            path = [np.asarray(s["position"], dtype=np.float64) for s in trace]
            samples = [{"step": t, "position": np.round(path[t], 2).tolist(),
                        "to_goal": round(float(np.linalg.norm(path[t] - goal)), 2)}
                       for t in range(0, len(path), args.every)]
            tiers = collections.Counter(TIERS.get(int(s.get("tier", 0)), "?") for s in trace)
            length = float(sum(np.linalg.norm(b - a) for a, b in zip(path, path[1:], strict=False)))
            runs.setdefault(method, {})[seed] = (bool(m.task_success), m.steps, length)
            print(json.dumps({  # noqa: T201
                "method": method, "seed": seed, "success": bool(m.task_success),
                "steps": m.steps, "collisions": m.collisions,
                "end_to_goal": round(float(np.linalg.norm(path[-1] - goal)), 2),
                "path_length": round(length, 2),
                "tiers": dict(tiers), "samples": samples}), flush=True)
    base = args.methods[0]
    for method in args.methods[1:]:  # against the first row, on episodes both succeed on
        both = [k for k in args.seeds if runs[base][k][0] and runs[method][k][0]]
        if not both:
            continue
        steps = sum(runs[method][k][1] for k in both) / sum(runs[base][k][1] for k in both)
        path = sum(runs[method][k][2] for k in both) / sum(runs[base][k][2] for k in both)
        print(json.dumps({"summary": method, "against": base, "episodes": len(both),  # noqa: T201
                          "steps_ratio": round(steps, 4), "path_ratio": round(path, 4),
                          "speed_ratio": round(path / steps, 4)}), flush=True)
    env.close()


if __name__ == "__main__":
    main()
