"""PointMazeTask.predict_motion / predict_geometry against the real MuJoCo simulator.

Away from walls the point-mass model (implicit-damping Euler, velocity clip before each
step) reproduces the simulator to round-off (measured max errors ~3e-15 for horizons 1–3),
so the tolerance is tight: an explicit-damping model (velocity error ~6e-4 per step) or
α = 1, β = 0 fails it. The base class's clearance update d' = d + ĝᵀΔx is exact (~3e-16)
while the same wall face stays nearest; where the nearest wall changes over the horizon
it is only bounded by the 1-Lipschitz distance, |d'_pred − d'| ≤ 2‖Δx‖ (measured up to
1.83‖Δx‖, i.e. ~0.25 at 7 units/s over 3 steps).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from guardrl.tasks import make_task
from guardrl.tasks.pointmaze import POINT_VELOCITY_LIMIT

TIGHT = 1e-9
"""Model vs simulator, away from walls (measured ≤ 3e-15)."""
CLEARANCE_FAR = 0.3
"""Minimum clearance over the horizon for a sample to count as away from walls."""
SAMPLES_PER_HORIZON = 30


@pytest.fixture(scope="module")
def maze() -> Any:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    yield task, env
    env.close()


def _obs(env: Any) -> dict[str, np.ndarray]:
    data = env.unwrapped.point_env.data
    state = np.concatenate([data.qpos, data.qvel]).astype(np.float64)
    return {"observation": state, "achieved_goal": state[:2].copy(),
            "desired_goal": np.asarray(env.unwrapped.goal, dtype=np.float64).copy()}


def _samples(task: Any, env: Any) -> list[tuple[Any, ...]]:
    """(start obs, start geometry, actions, end obs, end geometry) rollouts in open space,
    from random positions and velocities (|v| up to 7 > the clip limit 5), horizons 1–3."""
    rng = np.random.default_rng(20240601)
    point_env = env.unwrapped.point_env
    found: dict[int, list[tuple[Any, ...]]] = {1: [], 2: [], 3: []}
    for seed in range(3000):
        if min(len(v) for v in found.values()) >= SAMPLES_PER_HORIZON:
            break
        task.reset(env, seed)
        qpos = point_env.data.qpos.copy() + rng.uniform(-0.45, 0.45, 2)
        point_env.set_state(qpos, rng.uniform(-7.0, 7.0, 2))
        horizon = int(rng.integers(1, 4))
        start = _obs(env)
        geometry0 = task.geometry(env, start)
        actions = rng.uniform(-1.2, 1.2, (horizon, 2)).astype(np.float32)  # some clipped
        clearance, terminated, obs = geometry0.clearance, False, start
        for action in actions:
            obs, _, terminated, _, _ = env.step(action)
            clearance = min(clearance, task.geometry(env, obs).clearance)
            if terminated:
                break
        if not terminated and clearance > CLEARANCE_FAR:
            found[horizon].append((start, geometry0, actions, obs, task.geometry(env, obs)))
    assert all(len(v) >= SAMPLES_PER_HORIZON for v in found.values()), \
        {h: len(v) for h, v in found.items()}
    return [s for v in found.values() for s in v]


def test_control_dt_is_the_env_step(maze: Any) -> None:
    task, env = maze
    assert task.control_dt == pytest.approx(env.unwrapped.point_env.dt) == 0.01


def test_no_actions_is_identity(maze: Any) -> None:
    task, _ = maze
    velocity = np.array([0.3, -7.0])  # beyond the clip limit: n = 0 must not clip it
    for empty in (np.zeros((0, 2)), np.zeros((0, 2), dtype=np.float32)):
        displacement, after = task.predict_motion(velocity, empty)
        np.testing.assert_array_equal(displacement, np.zeros(2))
        np.testing.assert_array_equal(after, velocity)
        assert after is not velocity


def test_motion_matches_simulator_away_from_walls(maze: Any) -> None:
    task, env = maze
    samples = _samples(task, env)
    assert any(np.abs(s[0]["observation"][2:]).max() > POINT_VELOCITY_LIMIT for s in samples)
    worst: dict[int, tuple[float, float]] = {}
    for start, _, actions, end, _ in samples:
        displacement, velocity = task.predict_motion(start["observation"][2:], actions)
        err_x = np.abs(start["observation"][:2] + displacement - end["observation"][:2]).max()
        err_v = np.abs(velocity - end["observation"][2:]).max()
        prev = worst.get(len(actions), (0.0, 0.0))
        worst[len(actions)] = (max(prev[0], err_x), max(prev[1], err_v))
    assert sorted(worst) == [1, 2, 3]
    for horizon, (err_x, err_v) in worst.items():
        assert err_x < TIGHT and err_v < TIGHT, (horizon, err_x, err_v)


def test_predicted_clearance_away_from_walls(maze: Any) -> None:
    task, env = maze
    same_face = 0
    for start, geometry0, actions, end, geometry1 in _samples(task, env):
        predicted = task.predict_geometry(geometry0, actions)
        error = abs(predicted.clearance - geometry1.clearance)
        np.testing.assert_allclose(predicted.velocity, geometry1.velocity, atol=TIGHT)
        if (np.array_equal(geometry0.away, geometry1.away)
                and np.abs(geometry0.away).max() == 1.0):  # the same wall face stays nearest
            same_face += 1
            assert error < TIGHT, (len(actions), error)
            assert predicted.approach_speed == pytest.approx(geometry1.approach_speed,
                                                             abs=TIGHT)
        else:  # nearest wall changed (or a corner): only the Lipschitz bound holds
            moved = float(np.linalg.norm(end["observation"][:2] - start["observation"][:2]))
            assert error <= 2.0 * moved + TIGHT, (len(actions), error, moved)
    assert same_face >= 20
