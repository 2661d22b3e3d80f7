"""Tests for the generalisation scenarios of Sec. 5.1.2: the Narrow Wall task
(guardrl.tasks.narrow_wall) and the velocity-perturbation wrapper (guardrl.evaluation.perturb).

Large-maze coordinates: x = c − 5.5, y = 4 − r. The new wall sits in corridor cell (3, 5)
(centre (−0.5, 1.0)), spanning x ∈ [−0.9, −0.1], y ∈ [0.55, 0.65]; the corridor's own
walls are the blocks (2, 5) (y ≥ 1.5) and (4, 5) (y ≤ 0.5, x ∈ [−1, 0]).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, cast

import gymnasium as gym
import numpy as np
import pytest

import guardrl.tasks as tasks_module
from guardrl.baselines.dwa import DWAPolicy
from guardrl.errors import ConfigError
from guardrl.evaluation.perturb import (
    FORCED_TIER,
    PerturbationConfig,
    PerturbedPolicy,
    perturbation_schedule,
    push_action,
)
from guardrl.evaluation.rollout import run_episode
from guardrl.tasks import Geometry, SafetyThresholds, Task, make_task
from guardrl.tasks.narrow_wall import (
    NARROW_WALL,
    NarrowWallTask,
    make_narrow_wall_task,
)
from guardrl.tasks.pointmaze import BALL_RADIUS, PointMazeTask, WallBoxes


@pytest.fixture(scope="module")
def narrow() -> Iterator[tuple[NarrowWallTask, gym.Env]]:
    task = make_narrow_wall_task()
    env = task.make_env()
    yield task, env
    env.close()


def _obs(x: float, y: float, vx: float = 0.0, vy: float = 0.0) -> dict[str, np.ndarray]:
    return {"observation": np.array([x, y, vx, vy]), "desired_goal": np.array([3.5, 3.0]),
            "achieved_goal": np.array([x, y])}


# --------------------------------------------------------------------------- Narrow Wall


def test_narrow_env_has_exactly_one_more_wall(narrow: tuple[NarrowWallTask, gym.Env]) -> None:
    task, env = narrow
    walls = WallBoxes.from_model(env.unwrapped.model)  # type: ignore[attr-defined]
    large = make_task("pointmaze-large")
    plain_env = large.make_env()  # built after the narrow env: the XML patch is undone
    try:
        plain = WallBoxes.from_model(plain_env.unwrapped.model)  # type: ignore[attr-defined]
    finally:
        plain_env.close()
    assert len(walls.centers) == len(plain.centers) + 1
    extra = [i for i, c in enumerate(walls.centers)
             if not np.any(np.all(np.isclose(plain.centers, c), axis=1))]
    assert len(extra) == 1
    np.testing.assert_allclose(walls.centers[extra[0]], NARROW_WALL.center)
    np.testing.assert_allclose(walls.half_sizes[extra[0]], NARROW_WALL.half_size)
    assert len(PointMazeTask.walls(env).centers) == len(walls.centers)  # task's cached walls


def test_narrow_task_keeps_large_settings(narrow: tuple[NarrowWallTask, gym.Env]) -> None:
    task, env = narrow
    large = make_task("pointmaze-large")
    assert isinstance(large, PointMazeTask)
    assert task.name == "pointmaze-large-narrow"
    assert task.feature_names == large.feature_names and task.feature_dim == large.feature_dim
    assert task.thresholds == large.thresholds
    assert task.max_episode_steps == large.max_episode_steps == 900
    assert task.stratified and task.reset_strata == large.reset_strata
    # Same reset strategy: same seed, same start/goal cells as Large.
    assert task._stratified_cells(task.planner(env), 7) == \
        large._stratified_cells(task.planner(env), 7)


@pytest.mark.parametrize(("point", "narrow_distance", "large_distance"), [
    ((-0.5, 0.9), 0.25, 0.4),  # above the wall's face (y = 0.65); corridor floor at y = 0.5
    ((0.0, 0.7), float(np.hypot(0.1, 0.05)), 0.2),  # off its east corner (−0.1, 0.65)
])
def test_clearance_next_to_the_new_wall(narrow: tuple[NarrowWallTask, gym.Env],
                                        point: tuple[float, float], narrow_distance: float,
                                        large_distance: float) -> None:
    task, env = narrow
    geometry = task.geometry(env, _obs(*point))
    assert geometry.clearance == pytest.approx(narrow_distance - BALL_RADIUS, abs=1e-12)
    assert task.narrow_wall_clearance(np.array(point)) == pytest.approx(geometry.clearance)
    large = make_task("pointmaze-large")
    large_env = large.make_env()
    try:
        plain = large.geometry(large_env, _obs(*point))
    finally:
        large_env.close()
    assert plain.clearance == pytest.approx(large_distance - BALL_RADIUS, abs=1e-12)
    if point == (-0.5, 0.9):
        np.testing.assert_allclose(geometry.away, [0.0, 1.0])
    # The features see the new wall through the unchanged interface.
    assert task.features(geometry)[-1] < large.features(plain)[-1]


@pytest.mark.parametrize(("start", "action", "axis", "face"), [
    ((-0.5, 1.0), (0.0, -1.0), 1, 0.65),  # down onto the wall's long face
    ((-1.5, 0.6), (1.0, 0.0), 0, -0.9),  # east into its west end
])
def test_ball_cannot_pass_through_the_new_wall(narrow: tuple[NarrowWallTask, gym.Env],
                                               start: tuple[float, float],
                                               action: tuple[float, float], axis: int,
                                               face: float) -> None:
    task, env = narrow
    task.reset(env, 0)
    env.unwrapped.point_env.set_state(np.array(start), np.zeros(2))  # type: ignore[attr-defined]
    clearances, coords = [], []
    for _ in range(120):
        obs, *_ = env.step(np.array(action))
        clearances.append(task.narrow_wall_clearance(obs["observation"][:2]))
        coords.append(obs["observation"][axis])
    sign = np.sign(start[axis] - face)
    assert min(clearances) < 0.05  # it did reach the new wall …
    assert clearances[-1] >= -0.01  # … and rests against it
    assert min(clearances) > -0.08  # never sinks into it (impact: ≈ −0.04)
    assert np.all(sign * (np.array(coords) - face) > BALL_RADIUS - 0.08)  # stays on its side


def test_narrow_task_runs_an_episode(narrow: tuple[NarrowWallTask, gym.Env]) -> None:
    task, env = narrow
    metrics = run_episode(task, env, task.expert(env), seed=1)
    assert metrics.steps > 0 and np.isfinite(metrics.min_clearance)


def test_narrow_wall_is_a_builtin_task() -> None:
    assert "pointmaze-large-narrow" in tasks_module.task_names()
    assert isinstance(make_task("pointmaze-large-narrow"), NarrowWallTask)


# ------------------------------------------------------------------- velocity perturbation


class _StubTask:
    thresholds = SafetyThresholds(collision=0.12, unsafe=0.12, active_range=0.5)

    def hard(self, geometry: Geometry) -> bool:
        return bool(geometry.clearance <= self.thresholds.collision)


class _StubEnv:
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,))


class _CountingPolicy:
    """Inner policy stub: returns a fixed action, counts its calls, has counters."""

    def __init__(self) -> None:
        self.calls = 0
        self.resets = 0
        self.counters = {"soft_triggers": 0, "soft_accepted": 0, "recovery_steps": 0}
        self.last_tier = 2

    def reset(self) -> None:
        self.resets += 1

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        self.calls += 1
        self.counters["soft_triggers"] += 1
        return np.array([0.25, 0.25], dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        raise AssertionError("the wrapper must use act(obs, geometry)")


def _stub_policy(config: PerturbationConfig, seed: int,
                 inner: _CountingPolicy | None = None) -> PerturbedPolicy:
    """A PerturbedPolicy over stub task/env (only thresholds and the action box are used)."""
    return PerturbedPolicy(cast(Task, _StubTask()), _StubEnv(),
                           inner if inner is not None else _CountingPolicy(), config, seed)


def _geometry(clearance: float, away: tuple[float, float] = (0.6, 0.8)) -> Geometry:
    return Geometry(clearance=clearance, away=np.array(away), velocity=np.zeros(2),
                    approach_speed=0.0, goal_distance=1.0)


def test_schedule_is_seeded_and_respects_the_constraints() -> None:
    cfg = PerturbationConfig()
    assert (cfg.forced_steps, cfg.perturbations, cfg.survival_window) == (5, 2, 10)
    assert perturbation_schedule(cfg, 3, 0) == perturbation_schedule(cfg, 3, 0)
    first = [perturbation_schedule(cfg, 3, e) for e in range(5)]
    again = _stub_policy(cfg, seed=3)
    for expected in first:
        again.reset()
        assert again.schedule == expected
    schedules = [perturbation_schedule(cfg, s, e) for s in range(20) for e in range(10)]
    assert len({tuple(s) for s in schedules}) > 150
    for s in schedules:
        assert len(s) == 2 and s[0] >= 10 and s[1] <= 150 and s[1] - s[0] >= 30
    with pytest.raises(ConfigError):
        PerturbationConfig(earliest_start=10, latest_start=30, min_gap=30)


def test_push_is_full_action_toward_the_nearest_wall() -> None:
    low, high = -np.ones(2), np.ones(2)
    action = push_action(_geometry(0.3, (0.6, 0.8)), 1.0, low, high)
    np.testing.assert_allclose(action, [-0.6, -0.8])
    assert action @ np.array([0.6, 0.8]) < 0
    np.testing.assert_allclose(push_action(_geometry(0.3, (-1.0, 0.0)), 2.0, low, high),
                               [1.0, 0.0])  # clipped to the box


def _run(policy: PerturbedPolicy, clearances: list[float]) -> list[np.ndarray]:
    policy.reset()
    return [policy.act(None, _geometry(c)) for c in clearances]


def test_survival_bookkeeping_on_hand_built_clearances() -> None:
    # latest − earliest = min_gap: the only schedule is [10, 40].
    cfg = PerturbationConfig(earliest_start=10, latest_start=40, min_gap=30)
    inner = _CountingPolicy()
    policy = _stub_policy(cfg, seed=0, inner=inner)

    # Episode 1. Perturbation at 10: forced 10–14, control back at 15, its 10 actions'
    # states are seen at steps 16–25: a hard frame at 25 fails it. Perturbation at 40: the
    # hard frames at 45 (the push's own result) and 56 (after the window) do not count.
    clear = [0.5] * 60
    clear[25] = clear[45] = clear[56] = 0.05
    actions = _run(policy, clear)
    assert policy.schedule == [10, 40]
    forced = [step for step, flag in policy.current.flags if flag]
    assert forced == [*range(10, 15), *range(40, 45)]
    assert inner.calls == 60 - 10  # not called while forced
    for step in forced:
        assert actions[step] @ np.array([0.6, 0.8]) < 0
    np.testing.assert_allclose(actions[9], [0.25, 0.25])
    assert policy.counts() == [{"scheduled": 2, "occurred": 2, "survived": 1}]
    assert [r.window_seen for r in policy.current.records] == [10, 10]
    assert policy.survival() == 0.5

    # Episode 2: all clear; one hard frame at 15 (the push's result) does not count.
    clear = [0.5] * 60
    clear[15] = 0.0
    _run(policy, clear)
    assert policy.counts()[-1] == {"scheduled": 2, "occurred": 2, "survived": 2}
    assert policy.survival() == 0.75

    # Episode 3 ends at step 12, mid-push: nothing occurred, survival unchanged.
    _run(policy, [0.5] * 12)
    assert policy.counts()[-1]["occurred"] == 0
    assert policy.survival() == 0.75
    assert inner.resets == 3
    assert policy.counters is inner.counters


def test_last_tier_marks_forced_steps() -> None:
    cfg = PerturbationConfig(earliest_start=10, latest_start=40, min_gap=30)
    policy = _stub_policy(cfg, seed=0)
    policy.reset()
    tiers = []
    for _ in range(20):
        policy.act(None, _geometry(0.5))
        tiers.append(policy.last_tier)
    assert tiers == [2] * 10 + [FORCED_TIER] * 5 + [2] * 5


def test_perturbed_dwa_in_run_episode(narrow: tuple[NarrowWallTask, gym.Env]) -> None:
    """Real Large-narrow episode: forced steps exactly at the schedule, pushing toward the
    nearest wall, and the inner policy's counters reach the episode metrics."""
    task, env = narrow
    cfg = PerturbationConfig(earliest_start=10, latest_start=60, min_gap=30)
    inner = DWAPolicy(task, env, task.expert(env), seed=0)
    policy = PerturbedPolicy(task, env, inner, cfg, seed=5)
    pushes: list[tuple[int, float]] = []
    original_act = policy.act

    def recording_act(obs: Any, geometry: Geometry) -> np.ndarray:
        action = original_act(obs, geometry)
        if policy.last_tier == FORCED_TIER:
            pushes.append((len(policy.current.flags) - 1, float(action @ geometry.away)))
        return action

    policy.act = recording_act  # type: ignore[method-assign]
    trace: list[dict[str, Any]] = []
    metrics = run_episode(task, env, policy, seed=2, trace=trace)
    assert metrics.steps > 60 + 15
    schedule = policy.schedule
    expected = [s + k for s in schedule for k in range(5)]
    assert [i for i, row in enumerate(trace[:-1]) if row["tier"] == FORCED_TIER] == expected
    assert [step for step, _ in pushes] == expected
    assert all(dot < 0 for _, dot in pushes)
    assert metrics.soft_triggers == inner.counters["soft_triggers"]
    assert policy.counts() == [{"scheduled": 2, "occurred": 2,
                                "survived": policy.counts()[0]["survived"]}]
    assert 0.0 <= policy.survival() <= 1.0
