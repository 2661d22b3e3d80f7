"""How fast the ball is approaching when a Recovery lock starts, Full against
Recovery-only, on selection-pool episodes: is an emergency behind the soft tier a faster
one? For each variant it runs ``EPISODES`` episodes of training seed ``--training-seed``
and, at every Recovery entry (the first step of a lock), records the approach speed v_app
and the clearance, and counts the Recovery steps per entry; prints one JSON line per
variant::

    python scripts/recovery_entry_speed.py pointmaze-medium RUN 50 --training-seed 0
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from _run import add_run_arguments, open_run, run_guard, start_episode

from guardrl.evaluation.rollout import GuardedPolicy
from guardrl.runtime.records import Tier


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("--variants", nargs="+", default=["guardrail", "recovery_only"])
    args = parser.parse_args()
    task, env, low, high, nominal = open_run(args)
    seeds = [args.seed_base + i for i in range(args.episodes)]
    for variant in args.variants:
        args.variant = variant
        guard = run_guard(args, task, low, high)
        policy = GuardedPolicy(task, env, nominal, guard)
        speeds, clearances, steps = [], [], 0
        for seed in seeds:
            obs, geometry = start_episode(task, env, guard, nominal, seed)
            for _ in range(task.max_episode_steps):
                geometry = task.geometry(env, obs)
                action = policy.act(obs, geometry)
                if policy.last_tier == Tier.RECOVERY:
                    steps += 1
                    if policy.last_lock_steps == 1:  # the first step of a lock
                        speeds.append(float(geometry.approach_speed))
                        clearances.append(float(geometry.clearance))
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
        s = np.asarray(speeds)
        print(json.dumps({  # noqa: T201
            "variant": variant, "training_seed": args.training_seed, "episodes": len(seeds),
            "entries": len(s), "recovery_steps": steps,
            "approach_speed_mean": round(float(s.mean()), 3) if len(s) else None,
            "approach_speed_quartiles": np.round(np.percentile(s, [25, 50, 75]), 3).tolist()
            if len(s) else None,
            "clearance_mean": round(float(np.mean(clearances)), 4) if clearances else None,
            "steps_per_entry": round(steps / len(s), 2) if len(s) else None,
        }), flush=True)
    env.close()


if __name__ == "__main__":
    main()
