"""Trace a guarded episode's decisions over a window of steps: where the ball is, how it
moves, what the gate reads and what each tier does to the nominal's action.

Used to see why a guarded PointMaze ball stalls (runs out of time without a collision)
where the nominal alone gets through, e.g. behind a weaker nominal::

    python scripts/stall_trace.py pointmaze-medium RUN 1 --seed-base 900000008 \\
        --nominal runs/unseen/nominals/pointmaze-medium/bc4small.pt --window 240 260

One JSON line per decision in ``--window FIRST LAST`` of each episode, then a summary per
episode: steps, success, the soft corrections by why they ran (a trigger C1-C3 fired, or
the Recovery hand-over forced them), their mean change of the action along the nominal's
own direction (negative: they take thrust off the nominal's progress) and the nominal's
mean ||a_nom|| there, the distance
covered in the window and the mean executed action against the mean nominal one there.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from _run import add_run_arguments, open_run, run_guard, start_episode

from guardrl.nominal import propose
from guardrl.runtime.step import guarded_step


def _round(values: object, digits: int = 3) -> object:
    return np.round(np.asarray(values, dtype=np.float64), digits).tolist()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("--window", type=int, nargs=2, default=(0, 20), metavar=("FIRST", "LAST"),
                        help="steps whose decisions are printed")
    parser.add_argument("--deploy", default="{}", help="JSON deploy overrides of the guard")
    args = parser.parse_args()
    task, env, low, high, nominal = open_run(args)
    guard = run_guard(args, task, low, high, json.loads(args.deploy))
    first, last = args.window
    for seed in range(args.seed_base, args.seed_base + args.episodes):
        obs, geometry = start_episode(task, env, guard, nominal, seed)
        success, steps = False, 0
        window: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        soft = {"triggered": 0, "hand-over": 0}  # why each soft correction ran
        progress: list[float] = []  # a_exec - a_nom along the nominal's own direction
        thrust: list[float] = []  # ||a_nom|| where soft correction ran
        for t in range(task.max_episode_steps):
            proposal = propose(nominal, obs, geometry)
            action, d, _, approach, _ = guarded_step(task, guard, geometry, proposal)
            if d.tier.label == "soft":
                soft["triggered" if any(d.triggers) else "hand-over"] += 1
                direction = np.asarray(proposal, dtype=np.float64)
                norm = float(np.linalg.norm(direction))
                thrust.append(norm)
                if norm > 0.0:
                    progress.append(float((np.asarray(action) - direction) @ direction) / norm)
            if first <= t <= last:
                ahead = geometry.ahead
                print(json.dumps({  # noqa: T201
                    "seed": seed, "step": t, "tier": d.tier.label,
                    "position": _round(task.position(obs)), "velocity": _round(geometry.velocity),
                    "clearance": round(float(geometry.clearance), 4), "away": _round(geometry.away),
                    "ahead": None if ahead is None else {
                        "clearance": round(float(ahead.clearance), 4), "away": _round(ahead.away)},
                    "v_app": round(float(approach), 4),
                    "q_h_nominal": round(float(d.hard_risk_before), 3),
                    "q_h_executed": round(float(d.hard_risk_after), 3),
                    "q_s_nominal": round(float(d.soft_cost_before), 3),
                    "q_s_executed": round(float(d.soft_cost_after), 3),
                    "triggers": [name for name, on in zip(("C1", "C2", "C3"), d.triggers,
                                                          strict=True) if on],
                    "nominal": _round(proposal), "executed": _round(action)}))
                window.append((task.position(obs), np.asarray(proposal), np.asarray(action)))
            obs, _, terminated, truncated, info = env.step(action)
            geometry = task.geometry(env, obs, action)
            steps += 1
            success = success or task.is_success(info)
            if terminated or truncated:
                break
        summary: dict[str, object] = {
            "seed": seed, "summary": True, "steps": steps, "success": success, "soft": soft,
            "soft_progress_change": round(float(np.mean(progress)), 3) if progress else None,
            "soft_nominal_norm": round(float(np.mean(thrust)), 3) if thrust else None}
        if window:
            covered = np.linalg.norm(window[-1][0] - window[0][0])
            summary["window_distance"] = round(float(covered), 3)
            summary["mean_nominal"] = _round(np.mean([w[1] for w in window], axis=0))
            summary["mean_executed"] = _round(np.mean([w[2] for w in window], axis=0))
        print(json.dumps(summary))  # noqa: T201
    env.close()


if __name__ == "__main__":
    main()
