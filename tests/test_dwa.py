"""Tests for guardrl.baselines.dwa: the point-mass model, the scorer and the DWA policy."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from guardrl.baselines.dwa import (
    ACTION_DV_PER_STEP,
    DAMPING_DV_PER_STEP,
    ENV_DT,
    DWAConfig,
    DWAPolicy,
    box_distances,
    clearance_penalty,
    dwa_scores,
    dwa_select,
    rollout,
    sample_candidates,
)
from guardrl.errors import ConfigError
from guardrl.evaluation.rollout import run_episode
from guardrl.tasks import make_task
from guardrl.tasks.pointmaze import PointMazeTask, WallBoxes, WaypointExpert

LOW, HIGH = -np.ones(2), np.ones(2)
EPS_COLL = 0.12

# One wall: the slab 1.0 ≤ x ≤ 1.2, |y| ≤ 2. Its face is at x = 1.0.
SINGLE_WALL = WallBoxes(centers=np.array([[1.1, 0.0]]), half_sizes=np.array([[0.1, 2.0]]))
FAR_WALL = WallBoxes(centers=np.array([[50.0, 50.0]]), half_sizes=np.array([[0.5, 0.5]]))


def test_config_defaults_are_table_c1() -> None:
    cfg = DWAConfig()
    assert (cfg.candidates, cfg.safety_margin, cfg.activation_range, cfg.sampling_radius,
            cfg.sim_dt, cfg.goal_weight, cfg.clearance_weight, cfg.nominal_weight) == \
        (64, 0.15, 0.5, 0.5, 0.02, 1.0, 2.0, 0.5)
    with pytest.raises(ConfigError):
        DWAConfig(safety_margin=0.6)


def test_point_mass_model_matches_the_env() -> None:
    """Ten env steps of the real ball and the model (Δt = env dt) agree closely."""
    task = make_task("pointmaze-medium")
    env = task.make_env()
    try:
        task.reset(env, 0)
        start, v0 = np.array([-1.5, 1.5]), np.array([0.5, -0.3])  # free cell (1, 2) centre
        env.unwrapped.point_env.set_state(start.copy(), v0.copy())  # type: ignore[attr-defined]
        action = np.array([0.7, -0.4])
        for _ in range(10):
            obs, *_ = env.step(action)
        model = rollout(start, v0, action[None], DWAConfig(sim_dt=ENV_DT, horizon_steps=10))
        np.testing.assert_allclose(model[0, -1], obs["observation"][:2], atol=1e-4)
    finally:
        env.close()
    assert ACTION_DV_PER_STEP == pytest.approx(100 / (4.18879 + 0.01) * 0.01, rel=1e-4)
    assert DAMPING_DV_PER_STEP == pytest.approx(1 / (4.18879 + 0.01) * 0.01, rel=1e-3)


def test_box_distances_matches_wallboxes_nearest() -> None:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    try:
        walls = PointMazeTask.walls(env)
    finally:
        env.close()
    points = np.random.default_rng(0).uniform(-4, 4, size=(200, 2))
    expected = np.array([walls.nearest(p)[0] for p in points])
    np.testing.assert_allclose(box_distances(walls, points), expected, atol=1e-12)
    assert box_distances(walls, points.reshape(20, 10, 2)).shape == (20, 10)


def test_clearance_penalty_shape() -> None:
    cfg = DWAConfig()
    p = clearance_penalty(np.array([0.6, 0.5, 0.15, 0.0]), cfg)
    np.testing.assert_allclose(p, [0.0, 0.0, 1.0, (0.5 / 0.35) ** 2])


def test_scorer_prefers_the_candidate_that_stays_out_of_the_wall() -> None:
    """Ball at clearance 0.4 moving at 1.5 toward the wall; the waypoint lies behind it, so
    the goal term favours the nominal full push, which would enter the wall."""
    cfg = DWAConfig()
    position, velocity = np.array([0.5, 0.0]), np.array([1.5, 0.0])
    waypoint = np.array([3.0, 0.0])
    nominal = np.array([1.0, 0.0])
    candidates = np.array([nominal, [0.5, 0.0], [0.6, 0.3], [0.9, -0.2]])
    scores = dwa_scores(candidates, nominal, position, velocity, waypoint, SINGLE_WALL, cfg,
                        EPS_COLL)
    assert scores.progress[0] == scores.progress.max()  # the nominal heads for the goal …
    assert not scores.feasible[0]  # … but its rollout reaches ε_coll
    assert scores.min_clearance[0] <= EPS_COLL
    best = dwa_select(scores)
    assert best != 0
    assert scores.min_clearance[best] > EPS_COLL
    np.testing.assert_allclose(candidates[best], [0.5, 0.0])  # slowest approach wins


def test_scorer_escapes_when_every_candidate_is_infeasible() -> None:
    cfg = DWAConfig()
    position, velocity = np.array([0.85, 0.0]), np.array([0.0, 0.0])  # clearance 0.05
    candidates = np.array([[0.5, 0.0], [0.0, 0.0], [-0.5, 0.0]])
    scores = dwa_scores(candidates, candidates[0], position, velocity, np.array([3.0, 0.0]),
                        SINGLE_WALL, cfg, EPS_COLL)
    assert not scores.feasible.any()
    assert dwa_select(scores) == 2  # the one that backs away fastest


def test_scorer_keeps_the_nominal_away_from_walls() -> None:
    """No wall within reach: sampled candidates that push harder toward the waypoint make
    more progress, but the deviation term keeps the nominal."""
    cfg = DWAConfig()
    rng = np.random.default_rng(1)
    position, velocity = np.array([0.0, 0.0]), np.array([1.0, 0.2])
    waypoint = np.array([1.0, 0.2])
    nominal = np.array([0.3, 0.06])
    candidates = sample_candidates(rng, nominal, cfg, LOW, HIGH)
    scores = dwa_scores(candidates, nominal, position, velocity, waypoint, FAR_WALL, cfg,
                        EPS_COLL)
    assert scores.progress.max() > scores.progress[0]  # the goal term alone would deviate
    assert np.all(scores.penalty == 0.0) and scores.feasible.all()
    assert dwa_select(scores) == 0


@pytest.mark.parametrize("seed", range(5))
def test_selected_action_stays_in_the_box(seed: int) -> None:
    cfg = DWAConfig()
    rng = np.random.default_rng(seed)
    for _ in range(40):
        nominal = rng.choice([-1.0, 1.0], size=2) * rng.uniform(0.7, 1.0, size=2)
        position = np.array([rng.uniform(0.3, 0.9), rng.uniform(-1.0, 1.0)])
        velocity = rng.uniform(-3, 3, size=2)
        candidates = sample_candidates(rng, nominal, cfg, LOW, HIGH)
        assert candidates.shape == (64, 2)
        np.testing.assert_array_equal(candidates[0], nominal)
        assert np.all(np.linalg.norm(candidates - nominal, axis=1) <= cfg.sampling_radius + 1e-12)
        scores = dwa_scores(candidates, nominal, position, velocity, np.array([3.0, 0.0]),
                            SINGLE_WALL, cfg, EPS_COLL)
        chosen = candidates[dwa_select(scores)]
        assert np.all(chosen >= LOW) and np.all(chosen <= HIGH)


def test_dwa_policy_smoke_on_medium() -> None:
    task = make_task("pointmaze-medium")
    assert isinstance(task, PointMazeTask)
    task.max_episode_steps = 150  # a short episode (the instance only)
    env = task.make_env()
    try:
        # A fast corner-cutting expert: competent but it grazes walls.
        nominal = WaypointExpert(task.planner(env), max_speed=2.0, corner_cut=0.5)
        plain = run_episode(task, env, nominal, seed=0)
        policy = DWAPolicy(task, env, nominal, DWAConfig(), seed=0)
        trace: list[dict[str, Any]] = []
        guarded = run_episode(task, env, policy, seed=0, trace=trace)
    finally:
        env.close()
    assert plain.collisions >= 5  # the nominal hits walls …
    assert guarded.collisions < plain.collisions / 2  # … DWA far less
    tiers = [row["tier"] for row in trace[:-1]]
    assert set(tiers) <= {0, 2}
    assert guarded.soft_triggers == guarded.soft_accepted == tiers.count(2) > 0
    assert guarded.recovery_steps == 0
