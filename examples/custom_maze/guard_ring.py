"""Guard a policy on the ring maze with GuardedEnv, zero-shot, using the Medium demo guard.

The ring task computes the same seven features φ(s) as PointMaze Medium, so the committed
Medium bundle can guard it without retraining. The "policy" pushes at full thrust toward
the goal in a straight line, which runs it into the ring's inner block.

    python examples/custom_maze/guard_ring.py
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

import guardrl
from guardrl.runtime.bundle import DEMO_BUNDLE
from guardrl.runtime.wrappers import GuardedEnv
from guardrl.tasks import make_task
from guardrl.tasks.custom_maze import register_maze_map

RING = Path(__file__).resolve().parent / "ring.json"


def straight_at_goal(obs: dict[str, np.ndarray]) -> np.ndarray:
    """A naive nominal: full thrust along the straight line to the goal."""
    direction = obs["desired_goal"] - obs["achieved_goal"]
    return (direction / (np.linalg.norm(direction) + 1e-9)).astype(np.float32)


def run(guarded: bool, seed: int) -> tuple[int, bool, Counter[str]]:
    """Hard frames (clearance ≤ ε_coll) of one episode, its success, the guard's tiers."""
    task = make_task(register_maze_map(RING))
    env = task.make_env()
    if guarded:
        env = GuardedEnv(env, guardrl.load(DEMO_BUNDLE, task=task), task)
    obs, _ = env.reset(seed=seed)
    hard, success, tiers = 0, False, Counter[str]()
    for _ in range(task.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(straight_at_goal(obs))
        hard += task.hard(task.geometry(env, obs))
        success = success or task.is_success(info)
        if guarded:
            tiers[info["guardrail"]["tier"]] += 1
        if terminated or truncated:
            break
    env.close()
    return hard, success, tiers


if __name__ == "__main__":
    for seed in (0, 1, 2):
        hard, success, _ = run(False, seed)
        print(f"seed {seed} unguarded: {hard} hard frames, success {success}")  # noqa: T201
        hard, success, tiers = run(True, seed)
        print(f"seed {seed} guarded:   {hard} hard frames, success {success}, "  # noqa: T201
              f"tiers {dict(tiers)}")
