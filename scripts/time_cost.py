"""Where a guard's task time goes: how each tier's corrections point against the motion.

Rolls out guard rows of ``guardrl evaluate`` on selection-pool episodes (by default) and
splits every executed change Δ = a_exec − a_nom by tier into its component along the
agent's motion (v̂ᵀΔ: negative brakes), along the direction away from the obstacle the gate
reads (ĝᵀΔ), and along the nominal's own direction of travel past that obstacle (t̂ᵀΔ, t̂
the part of a_nom orthogonal to ĝ: negative takes thrust off the nominal's progress).
Recovery steps are also split into those that still approach (v_app > 0) and those that
have stopped the approach (``recovery_receding``). Prints one JSON line per row: steps
and success over the episodes, and per tier the step count per episode and the mean components; with
``--nominal`` also the nominal's steps on the same episodes. Used to find which part of a
correction costs the time (``docs/results/pointmaze.md#the-time-cost``)::

    python scripts/time_cost.py pointmaze-medium RUN --episodes 20 --methods guardrail
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path
from typing import Any

import numpy as np

from guardrl.evaluation.rollout import run_episode
from guardrl.experiments.artifacts import method_policy
from guardrl.nominal import propose
from guardrl.nominal.load import run_nominal_factory
from guardrl.runtime.records import Tier
from guardrl.runtime.step import corner_of, imminent_view, lookahead_of
from guardrl.seeds import eval_seeds, selection_seeds
from guardrl.tasks import make_task

TIERS = {int(t): t.label for t in Tier}


Row = tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def recording(policy: Any, task: Any, rows: list[Row]) -> Any:
    """``policy`` with its ``act`` wrapped to append (tier, a_nom, a_exec, v, ĝ) per step;
    a Recovery step that no longer approaches is tier ``recovery_receding``."""
    tau, corner = lookahead_of(task, policy.guard), corner_of(task, policy.guard)

    def act(obs: Any, geometry: Any) -> np.ndarray:
        proposal = np.asarray(propose(policy.nominal, obs, geometry), dtype=np.float64)
        action = policy.decide(proposal, geometry)
        seen = imminent_view(geometry, tau, corner)
        tier = TIERS.get(policy.last_tier, str(policy.last_tier))
        if tier == "recovery" and seen.approach_speed <= 0.0:
            tier = "recovery_receding"
        rows.append((tier, proposal, np.asarray(action, dtype=np.float64),
                     np.asarray(geometry.velocity, dtype=np.float64),
                     np.asarray(seen.away, dtype=np.float64)))
        return action

    policy.act = act
    return policy


def summarise(rows: list[Row], episodes: int, min_speed: float) -> dict[str, dict[str, float]]:
    by_tier: dict[str, list[tuple[float, float, float, float]]] = collections.defaultdict(list)
    for tier, nom, act, vel, away in rows:
        delta = (act - nom)[: len(vel)]
        speed = float(np.linalg.norm(vel))
        along = float(delta @ vel / speed) if speed >= min_speed else 0.0
        g = away[: len(delta)]
        tangent = nom[: len(delta)] - (nom[: len(delta)] @ g) * g
        norm_t = float(np.linalg.norm(tangent))
        progress = float(delta @ tangent / norm_t) if norm_t > 1e-6 else 0.0
        by_tier[tier].append((along, float(delta @ g), progress, float(np.linalg.norm(delta))))
    out = {}
    for tier, parts in sorted(by_tier.items()):
        arr = np.asarray(parts)
        out[tier] = {
            "steps_per_episode": round(len(arr) / episodes, 2),
            "along_motion": round(float(arr[:, 0].mean()), 4),
            "away": round(float(arr[:, 1].mean()), 4),
            "progress": round(float(arr[:, 2].mean()), 4),
            "norm": round(float(arr[:, 3].mean()), 4),
            "along_motion_per_episode": round(float(arr[:, 0].sum()) / episodes, 3)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--held-out", action="store_true",
                        help="the evaluation seeds instead of the selection pool")
    parser.add_argument("--training-seed", type=int, default=0)
    parser.add_argument("--methods", nargs="+", default=["guardrail"])
    parser.add_argument("--deploy", type=json.loads, default=None,
                        help="JSON overrides of the trained configs, as guardrl evaluate --deploy")
    parser.add_argument("--nominal", action="store_true", help="also the nominal's steps")
    parser.add_argument("--min-speed", type=float, default=0.1,
                        help="below this speed the along-motion component counts as 0")
    args = parser.parse_args()
    task = make_task(args.task)
    env = task.make_env()
    make_nominal = run_nominal_factory(task, args.run_dir)
    seeds = (eval_seeds if args.held_out else selection_seeds)(args.episodes)
    if args.nominal:
        nominal = method_policy(task, env, "nominal", args.run_dir, args.training_seed,
                                make_nominal)
        ms = [run_episode(task, env, nominal, s) for s in seeds]
        print(json.dumps({"method": "nominal", "steps": float(np.mean([m.steps for m in ms])),  # noqa: T201
                          "success": float(np.mean([m.task_success for m in ms])),
                          "collision_rate": float(np.mean([m.collisions > 0 for m in ms]))}),
              flush=True)
    for method in args.methods:
        rows: list[Row] = []
        policy = recording(method_policy(task, env, method, args.run_dir, args.training_seed,
                                         make_nominal, args.deploy), task, rows)
        ms = [run_episode(task, env, policy, s) for s in seeds]
        print(json.dumps({"method": method, "deploy": args.deploy,  # noqa: T201
                          "steps": float(np.mean([m.steps for m in ms])),
                          "success": float(np.mean([m.task_success for m in ms])),
                          "collision_rate": float(np.mean([m.collisions > 0 for m in ms])),
                          "tiers": summarise(rows, len(seeds), args.min_speed)}), flush=True)
    env.close()


if __name__ == "__main__":
    main()
