"""An experiment against Panda's remaining Recovery bounces (issue 18), not a guard option:
during the hand-over after a Recovery lock (``GuardConfig.recovery_handover``), remove the
executed displacement's component toward the obstacle (a ← a + max(0, −ĝᵀa)·ĝ, clipped
to the box), so that the arm cannot creep back to δ_enter under accepted corrections.

Runs the committed guard of ``RUN/online/seed<k>`` on selection-pool episodes only, with
the hand-over alone and with the projection, and prints the bouncing-episode count
(more than 3 Recovery entries), Recovery steps, collisions and task success.

    python scripts/handover_no_approach.py panda-reach-obstacle runs/panda-reach-obstacle 100
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _run import add_run_arguments, open_run, run_guard  # noqa: E402

from guardrl.evaluation.rollout import GuardedPolicy, evaluate_policy  # noqa: E402
from guardrl.nominal.load import run_nominal_factory  # noqa: E402
from guardrl.runtime.records import Tier  # noqa: E402
from guardrl.tasks.base import Geometry  # noqa: E402


class NoApproachHandover(GuardedPolicy):
    """:class:`GuardedPolicy` whose executed action, while the guard's hand-over counter
    runs, has no component toward the obstacle (displacement-commanded arms)."""

    def decide(self, proposal: np.ndarray, geometry: Geometry,
               stamp: int | None = None) -> np.ndarray:
        handing = bool(self.guard.lock.handover[0] > 0)
        action = super().decide(proposal, geometry, stamp)
        if handing and self.last_tier != Tier.RECOVERY:
            away = np.asarray(geometry.away, dtype=np.float64)[: action.shape[0]]
            toward = float(away @ action)
            if toward < 0:
                action = action - toward * away
            space = self.env.action_space
            action = np.clip(action, space.low, space.high).astype(np.float32)
        return action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser)
    parser.add_argument("--handover", type=int, default=20)
    parser.add_argument("--entries", action="store_true",
                        help="also print every Recovery entry (step, clearance, reach "
                             "stage, hand position) of the episodes with more than 3, "
                             "with the projection on")
    parser.add_argument("--trace", type=int, default=None, metavar="SEED",
                        help="print every step of episode SEED under the hand-over alone: "
                             "tier, clearance, v_app, Recovery lock step, hand-over steps "
                             "left")
    args = parser.parse_args()
    task, env, low, high, _ = open_run(args)
    env.close()
    make_nominal = run_nominal_factory(task, args.run_dir)
    seeds = [args.seed_base + i for i in range(args.episodes)]
    for name, cls in (("hand-over", GuardedPolicy), ("hand-over, no approach",
                                                     NoApproachHandover)):
        def make_policy(env: Any, cls: Any = cls) -> Any:
            guard = run_guard(args, task, low, high,
                              {"guard": {"recovery_handover": args.handover}})
            return cls(task, env, make_nominal(env), guard)

        summary, _ = evaluate_policy(task, make_policy, seeds, progress=False)
        print(json.dumps({"row": name, "training_seed": args.training_seed,
                          **{k: summary[k] for k in ("bounce_episodes", "recovery_entries_max",
                                                     "recovery_steps", "collision_rate",
                                                     "task_success", "mean_steps")}}),
              flush=True)
    if args.trace is not None:
        env = task.make_env()
        policy = make_policy(env, GuardedPolicy)
        obs, _ = task.reset(env, args.trace)
        policy.reset()
        for t in range(task.max_episode_steps):
            geometry = task.geometry(env, obs)
            left = int(policy.guard.lock.handover[0])
            action = policy.act(obs, geometry)
            print(json.dumps({"step": t, "tier": Tier(policy.last_tier).label,
                              "clearance": round(geometry.clearance, 4),
                              "approach": round(geometry.approach_speed, 3),
                              "lock_step": policy.last_lock_steps, "handover_left": left}))
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        env.close()
    if args.entries:
        env = task.make_env()
        policy = make_policy(env, NoApproachHandover)
        for seed in seeds:
            obs, _ = task.reset(env, seed)
            policy.reset()
            entries = []
            for t in range(task.max_episode_steps):
                geometry = task.geometry(env, obs)
                action = policy.act(obs, geometry)
                if policy.last_tier == Tier.RECOVERY and policy.last_lock_steps == 1:
                    entries.append({"step": t, "clearance": round(geometry.clearance, 4),
                                    "stage": int(task.sim(env).stage),
                                    "hand": np.round(task.position(obs), 3).tolist()})
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
            if len(entries) > 3:
                print(json.dumps({"seed": seed, "entries": entries}), flush=True)
        env.close()


if __name__ == "__main__":
    main()
