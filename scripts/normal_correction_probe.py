"""Probe: would a soft correction that pushes only along the obstacle normal keep the
nominal's progress and the guard's safety?

The trained guard decides every step as deployed. Where it executes a soft correction,
this probe replaces a_soft by a correction along the away direction ĝ of the view the
gate reads (φ's first components on PointMaze): a_nom + t·ĝ, with t the smallest of
``--grid`` values in (0, δ] whose Q̂_H reaches the hinge target κ·Q̂_H(a_nom) of Eq. 4.20
(the lowest Q̂_H when none does), clipped to the action box. It is executed only if it
passes Eq. 4.21 (Q̂_H(a_nom) − Q̂_H ≥ ε_F); otherwise the guard's own a_soft runs. The
component of a_nom along the wall is left alone. Recovery, the gate and the triggers are
the guard's. One JSON line per nominal and mode (``guard``: as deployed; ``normal``: the
probe), on selection-pool episodes::

    python scripts/normal_correction_probe.py pointmaze-medium RUN 20 [--nominal PATH]

A probe, not a guard option: it measures whether the idea is worth building into the
soft correction's search (and training) before anything is built.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from _run import add_run_arguments, open_run, run_guard, start_episode

from guardrl.evaluation.faults import CollisionSeeker, ConstantThrust
from guardrl.nominal import propose
from guardrl.runtime.step import guarded_step


def normal_correction(guard: object, phi: np.ndarray, nominal: np.ndarray, low: np.ndarray,
                      high: np.ndarray, grid: int) -> np.ndarray | None:
    """a_nom + t·ĝ as in the module docstring, or None when it fails Eq. 4.21."""
    cfg = guard.config  # type: ignore[attr-defined]
    away = np.asarray(phi[:2], dtype=np.float64)
    norm = float(np.linalg.norm(away))
    if norm == 0.0:
        return None
    steps = np.linspace(cfg.trust_radius / grid, cfg.trust_radius, grid)
    points = np.clip(nominal[None, :] + steps[:, None] * (away / norm)[None, :], low, high)
    rows = np.vstack([nominal[None, :], points]).astype(np.float32)
    hard, _, _ = guard.critic.evaluate_pairs(  # type: ignore[attr-defined]
        np.repeat(np.asarray(phi, np.float32)[None], len(rows), axis=0), rows)
    base, values = float(hard[0]), hard[1:]
    reached = np.flatnonzero(values <= cfg.hinge_ratio * base)
    pick = int(reached[0]) if reached.size else int(np.argmin(values))
    if base - float(values[pick]) < cfg.feasibility_margin:
        return None
    return points[pick]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("--grid", type=int, default=16, help="t values tried in (0, δ]")
    parser.add_argument("--proposers", default="clean",
                        help="comma-separated: clean (the nominal), seeker, thrust")
    args = parser.parse_args()
    task, env, low, high, nominal = open_run(args)
    guard = run_guard(args, task, low, high, {})
    for name in args.proposers.split(","):
        proposer = {"clean": nominal, "seeker": CollisionSeeker(task, env, low, high),
                    "thrust": ConstantThrust(low, high)}[name]
        for mode in ("guard", "normal"):
            totals = {"success": 0, "collided": 0, "hard_frames": 0, "steps": 0,
                      "soft": 0, "replaced": 0, "recovery": 0}
            for seed in range(args.seed_base, args.seed_base + args.episodes):
                obs, geometry = start_episode(task, env, guard, proposer, seed)
                hard_frames, success = 0, False
                for _ in range(task.max_episode_steps):
                    a_nom = np.asarray(propose(proposer, obs, geometry), dtype=np.float64)
                    action, d, _, _, phi = guarded_step(task, guard, geometry, a_nom)
                    totals["recovery"] += d.tier.label == "recovery"
                    if d.tier.label == "soft":
                        totals["soft"] += 1
                        if mode == "normal":
                            other = normal_correction(guard, phi, a_nom, low, high, args.grid)
                            if other is not None:
                                action = other
                                totals["replaced"] += 1
                    obs, _, terminated, truncated, info = env.step(np.asarray(action))
                    geometry = task.geometry(env, obs, action)
                    hard_frames += int(task.hard(geometry))
                    totals["steps"] += 1
                    success = success or task.is_success(info)
                    if terminated or truncated:
                        break
                totals["success"] += success
                totals["collided"] += hard_frames > 0
                totals["hard_frames"] += hard_frames
            n = args.episodes
            print(json.dumps({  # noqa: T201
                "proposer": name, "mode": mode, "nominal": str(args.nominal or "run"),
                "episodes": n, "task_success": totals["success"] / n,
                "collision_rate": totals["collided"] / n,
                "hard_frames_per_ep": totals["hard_frames"] / n,
                "mean_steps": totals["steps"] / n, "soft_per_ep": totals["soft"] / n,
                "replaced_per_ep": totals["replaced"] / n,
                "recovery_steps_per_ep": totals["recovery"] / n}), flush=True)
    env.close()


if __name__ == "__main__":
    main()
