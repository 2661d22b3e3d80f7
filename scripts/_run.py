"""What the scripts in this folder share: the run arguments and opening a trained run."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from guardrl.experiments.artifacts import load_guard, online_dir
from guardrl.nominal.bc import box_bounds
from guardrl.nominal.load import nominal_factory, run_nominal_factory
from guardrl.runtime.config import VARIANTS
from guardrl.seeds import SELECTION_SEED_BASE
from guardrl.tasks import make_task
from guardrl.tasks.base import Task


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """TASK RUN_DIR EPISODES and the options every script takes."""
    parser.add_argument("task")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("episodes", type=int)
    parser.add_argument("--training-seed", type=int, default=0)
    parser.add_argument("--seed-base", type=int, default=SELECTION_SEED_BASE,
                        help="first episode seed (default: the selection pool)")
    parser.add_argument("--motion-gate", action="store_true",
                        help="gate on the motion-derived v_app only")
    parser.add_argument("--nominal", type=Path, default=None,
                        help="the nominal instead of RUN/nominal/actor.pt (as guardrl evaluate "
                             "--nominal: a guardrl checkpoint or an SB3 zip)")
    parser.add_argument("--variant", default="guardrail", choices=sorted(VARIANTS),
                        help="the guard variant that run_guard loads (default: guardrail)")


def open_run(args: argparse.Namespace) -> tuple[Task, Any, np.ndarray, np.ndarray, Any]:
    """(task, env, action low, action high, frozen nominal) of ``args.run_dir``; with
    ``--motion-gate`` the task's gate reads the motion-derived v_app alone (no
    :meth:`Task.commanded_velocity`); ``--nominal PATH`` replaces the run's nominal."""
    task = make_task(args.task)
    if args.motion_gate:  # no commanded velocity: Task.gate_approach falls back to the motion
        task.commanded_velocity = lambda nominal_action: None  # type: ignore[method-assign]
    env = task.make_env()
    low, high = box_bounds(env)
    path = getattr(args, "nominal", None)
    factory = (run_nominal_factory(task, args.run_dir) if path is None
               else nominal_factory(task, path))
    return task, env, low, high, factory(env)


def run_guard(args: argparse.Namespace, task: Task, low: np.ndarray, high: np.ndarray,
              deploy: dict[str, dict[str, Any]] | None = None) -> Any:
    """The guard of ``args.run_dir``'s training seed ``args.training_seed`` (the variant
    ``--variant``, Full by default), with ``deploy`` overrides (``{"guard": {...},
    "recovery": {...}}``, as in ``load_guard``)."""
    return load_guard(task.name, online_dir(args.run_dir, args.training_seed),
                      args.run_dir / "critic" / "critic.pt", args.variant, low, high, deploy)


def start_episode(task: Task, env: Any, guard: Any, proposer: Any, seed: int) -> tuple[Any, Any]:
    """Reset the env to episode ``seed``, the guard and the proposer (when it has a
    ``reset``); returns the first observation and its geometry."""
    obs, _ = task.reset(env, seed)
    guard.reset()
    reset = getattr(proposer, "reset", None)
    if callable(reset):
        reset()
    return obs, task.geometry(env, obs)
