"""Probe (not an option of the guard): a corner-aware imminent-obstacle view.

The trust-0.75 Large guard lets the collision seeker into a corner because the imminent
view (:func:`guardrl.runtime.step.imminent_view`) switches between the wall ahead and the
side wall at every step (``results/ablations/trust_seeker/``). This script replaces the
view, for the run of the script only, by one that reads a corner as one obstacle: where
the wall ahead is itself within ``--corner`` of the ball, ĝ is the normalised sum of the
nearest wall's and the ahead wall's directions and v_app the approach along it (the
clearance stays the nearest). Elsewhere the view is unchanged. It then evaluates the
trained guard on selection-pool episodes with the trained nominal (``clean``) and the
collision seeker (``seeker``), once with the committed view and once with the probe,
and prints one JSON line each::

    python scripts/corner_view_probe.py pointmaze-large RUN 20 --corner 0.45
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from guardrl.evaluation.faults import CollisionSeeker
from guardrl.evaluation.rollout import GuardedPolicy, run_episode, summarize
from guardrl.experiments.artifacts import load_guard, online_dir
from guardrl.nominal.bc import box_bounds
from guardrl.nominal.load import run_nominal_factory
from guardrl.runtime import step
from guardrl.seeds import selection_seeds
from guardrl.tasks import make_task

METRICS = ("task_success", "collision_rate", "hard_frame_ratio", "mean_steps",
           "recovery_steps", "soft_accepted")


def corner_view(committed, corner: float):  # type: ignore[no-untyped-def]
    """The committed view, with a corner read as one obstacle (see the module docstring)."""
    def view(geometry, lookahead):  # type: ignore[no-untyped-def]
        ahead = getattr(geometry, "ahead", None)
        if lookahead <= 0.0 or ahead is None or ahead.clearance >= corner:
            return committed(geometry, lookahead)
        away = np.asarray(geometry.away, dtype=np.float64) + np.asarray(ahead.away)
        norm = float(np.linalg.norm(away))
        if norm < 1e-9:
            return committed(geometry, lookahead)
        away = away / norm
        approach = float(-np.asarray(geometry.velocity) @ away)
        return dataclasses.replace(geometry, away=away, approach_speed=approach, ahead=None)
    return view


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("episodes", type=int)
    parser.add_argument("--training-seed", type=int, default=0)
    parser.add_argument("--corner", type=float, default=0.45,
                        help="the wall ahead counts as a corner within this clearance")
    args = parser.parse_args()
    task = make_task(args.task)
    env = task.make_env()
    low, high = box_bounds(env)
    nominal = run_nominal_factory(task, args.run_dir)(env)
    seeds = selection_seeds(args.episodes)
    committed = step.imminent_view
    for name, view in (("committed", committed), ("corner", corner_view(committed, args.corner))):
        step.imminent_view = view
        out = {}
        for kind in ("clean", "seeker"):
            guard = load_guard(task.name, online_dir(args.run_dir, args.training_seed),
                               args.run_dir / "critic" / "critic.pt", "guardrail", low, high)
            proposer = nominal if kind == "clean" else CollisionSeeker(task, env, low, high)
            policy = GuardedPolicy(task, env, proposer, guard)
            summary = summarize([run_episode(task, env, policy, s) for s in seeds])
            out[kind] = {k: round(summary[k], 4) for k in METRICS}
        print(json.dumps({"view": name, "corner": args.corner, "run": str(args.run_dir),  # noqa: T201
                          "training_seed": args.training_seed, **out}), flush=True)
    step.imminent_view = committed
    env.close()


if __name__ == "__main__":
    main()
