"""Shared fixtures: tiny real-PointMaze artifacts built once per test session."""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import pytest

warnings.filterwarnings("ignore", message=".*AdroitHand.*")


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with a real 1,500-step Medium dataset and a tiny nominal."""
    from guardrl import pipeline, presets

    run_dir = tmp_path_factory.mktemp("run")
    col = presets.collect_stage("pointmaze-medium")
    pipeline.run_collect(replace(col, run_dir=run_dir, progress=False,
                                 collect=replace(col.collect, steps=1500, episode_steps=150)))
    nom = presets.nominal_stage("pointmaze-medium")
    pipeline.run_train_nominal(replace(nom, run_dir=run_dir, progress=False, results_dir=None,
                                       eval_episodes=0,
                                       bc=replace(nom.bc, demo_episodes=3, epochs=2)))
    return run_dir
