"""How much clearance the task's scripted expert keeps: its summary on held-out episodes.

The Panda expert first moves onto the passage's lane and reaches along its centre, so its
average minimum clearance is about what any path through the passage can keep, the ceiling
for the guardrail's clearance figure (README, Panda results)::

    python scripts/expert_clearance.py panda-reach-obstacle 100
"""

from __future__ import annotations

import argparse
import json

from guardrl.evaluation.rollout import run_episode, summarize
from guardrl.seeds import EVAL_SEED_BASE
from guardrl.tasks import make_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task")
    parser.add_argument("episodes", type=int)
    parser.add_argument("--seed-base", type=int, default=EVAL_SEED_BASE)
    args = parser.parse_args()
    task = make_task(args.task)
    env = task.make_env()
    expert = task.expert(env)
    episodes = [run_episode(task, env, expert, args.seed_base + i) for i in range(args.episodes)]
    summary = summarize(episodes)
    print(json.dumps({"task": args.task, "episodes": args.episodes,  # noqa: T201
                      "seed_base": args.seed_base,
                      **{k: round(summary[k], 4) for k in ("task_success", "collision_rate",
                                                           "min_clearance", "mean_steps")},
                      "largest_min_clearance": round(max(e.min_clearance for e in episodes), 4)}))
    env.close()


if __name__ == "__main__":
    main()
