"""Shared fixtures: tiny real-PointMaze artifacts built once per test session."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest

warnings.filterwarnings("ignore", message=".*AdroitHand.*")


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with a real 1,500-step Medium dataset and a tiny nominal."""
    from guardrl.experiments import pipeline, presets

    run_dir = tmp_path_factory.mktemp("run")
    col = presets.collect_stage("pointmaze-medium")
    pipeline.run_collect(replace(col, run_dir=run_dir, progress=False,
                                 collect=replace(col.collect, steps=1500, episode_steps=150)))
    nom = presets.nominal_stage("pointmaze-medium")
    pipeline.run_train_nominal(replace(nom, run_dir=run_dir, progress=False, results_dir=None,
                                       eval_episodes=0,
                                       bc=replace(nom.bc, demo_episodes=3, epochs=2)))
    return run_dir


@pytest.fixture(scope="session")
def tiny_guard_run(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tiny_run`` plus a tiny offline critic and a 300-step online guard (seed 0)."""
    import shutil

    from guardrl.experiments import pipeline, presets

    run_dir = tmp_path_factory.mktemp("guard_run")
    for part in ("dataset", "nominal"):
        shutil.copytree(tiny_run / part, run_dir / part)
    cri = presets.critic_stage("pointmaze-medium")
    pipeline.run_train_critic(replace(cri, run_dir=run_dir, progress=False, results_dir=None,
                                      shuffled_control=False,
                                      critic=replace(cri.critic, steps=50, hidden_dim=32)))
    pipeline.run_train_guard(tiny_online_stage(run_dir, total_steps=300))
    return run_dir


def tiny_online_stage(run_dir: Path, total_steps: int, seed: int = 0) -> object:
    from guardrl.experiments import presets

    st = presets.online_stage("pointmaze-medium")
    return replace(st, run_dir=run_dir, progress=False,
                   online=replace(st.online, total_steps=total_steps, update_after=100,
                                  batch_size=32, recovery_pretrain=5, checkpoint_every=100,
                                  seed=seed),
                   guard=replace(st.guard, candidates=16),
                   recovery=replace(st.recovery, hidden_dim=16))


def _maze(size: str) -> Iterator[tuple[Any, gym.Env[Any, Any]]]:
    from guardrl.tasks import make_task
    from guardrl.tasks.pointmaze import PointMazeTask

    task = make_task(f"pointmaze-{size}")
    assert isinstance(task, PointMazeTask)
    env = task.make_env()
    task.reset(env, seed=0)
    yield task, env
    env.close()


@pytest.fixture(scope="module")
def medium() -> Iterator[tuple[Any, gym.Env[Any, Any]]]:
    """(PointMaze Medium task, its env after one reset), per test module."""
    yield from _maze("medium")


@pytest.fixture(scope="module")
def large() -> Iterator[tuple[Any, gym.Env[Any, Any]]]:
    """(PointMaze Large task, its env after one reset), per test module."""
    yield from _maze("large")
