"""How far one episode gets: position, distance to the goal and tiers, every few steps.

Rolls out rows of ``guardrl evaluate`` (``nominal``, ``guardrail``, any guard row name) on
the given episode seeds and prints one JSON line per row and episode: the distance to the
goal and the position every ``--every`` steps, the collisions, the tier counts and where
the episode ended. Used to see why a guarded Large episode fails that the nominal
succeeds on (the held-out seeds are ``guardrl.seeds.EVAL_SEED_BASE`` + i)::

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
from guardrl.nominal.load import run_nominal_factory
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
    args = parser.parse_args()
    task = make_task(args.task)
    env = task.make_env()
    make_nominal = run_nominal_factory(task, args.run_dir)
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
            print(json.dumps({  # noqa: T201
                "method": method, "seed": seed, "success": bool(m.task_success),
                "steps": m.steps, "collisions": m.collisions,
                "end_to_goal": round(float(np.linalg.norm(path[-1] - goal)), 2),
                "path_length": round(float(sum(np.linalg.norm(b - a)
                                                for a, b in zip(path, path[1:], strict=False))), 2),
                "tiers": dict(tiers), "samples": samples}), flush=True)
    env.close()


if __name__ == "__main__":
    main()
