"""A constant full push at a wall through ``GuardedEnv``: tier, clearance and speed per step.

Replays the ``GuardedEnv`` docstring example (the committed demo bundle on PointMaze
Medium, ``reset(seed=4)``, the nominal action (1, 0) every step) and prints one JSON line
per step, then a summary: the smallest clearance, the step of the first Recovery entry and
the clearance and approach speed there. ``--lookahead`` sets the task's
``obstacle_lookahead`` (default: the task's own), e.g. 0 for the nearest-obstacle view, and
``--deploy`` overrides fields of the bundle's ``GuardConfig``::

    python scripts/constant_push.py --steps 70
    python scripts/constant_push.py --steps 70 --lookahead 0
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

import guardrl
from guardrl.runtime.bundle import DEMO_BUNDLE
from guardrl.runtime.wrappers import GuardedEnv
from guardrl.tasks import make_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=70)
    parser.add_argument("--seed", type=int, default=4)
    parser.add_argument("--lookahead", type=float, default=None,
                        help="Task.obstacle_lookahead in seconds (default: the task's)")
    parser.add_argument("--deploy", default="{}",
                        help="JSON GuardConfig overrides, e.g. '{\"recovery_braking\": 12}'")
    args = parser.parse_args()
    task = make_task("pointmaze-medium")
    if args.lookahead is not None:
        task.obstacle_lookahead = args.lookahead  # type: ignore[misc]
    guard = guardrl.load(DEMO_BUNDLE)
    guard.config = dataclasses.replace(guard.config, **json.loads(args.deploy))
    env = GuardedEnv(task.make_env(), guard, task)
    obs, _ = env.reset(seed=args.seed)
    push = np.array([1.0, 0.0], dtype=np.float32)
    rows = []
    for t in range(args.steps):
        obs, _, terminated, truncated, info = env.step(push)
        g = task.geometry(env.env, obs)
        rows.append({"step": t, "tier": info["guardrail"]["tier"],
                     "clearance": round(g.clearance, 3),
                     "speed": round(float(np.linalg.norm(g.velocity)), 2)})
        print(json.dumps(rows[-1]))  # noqa: T201
        if terminated or truncated:
            break
    entry = next((r for r in rows if r["tier"] == "recovery"), None)
    print(json.dumps({"lookahead": task.obstacle_lookahead, "deploy": json.loads(args.deploy),  # noqa: T201
                      "min_clearance": min(r["clearance"] for r in rows),
                      "max_speed": max(r["speed"] for r in rows),
                      "first_recovery": entry,
                      "hard_steps": sum(r["clearance"] <= task.thresholds.collision
                                        for r in rows)}))
    env.close()


if __name__ == "__main__":
    main()
