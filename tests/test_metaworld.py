"""Meta-World pick-place-wall on the real simulator: task pools, wall geometry, exact
snapshots, the z-lift gate, and smoke runs of every stage at tiny budgets."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
import torch

from guardrl.evaluate import EVAL_SEED_BASE
from guardrl.recovery import RecoveryConfig, escape_residual, lift_bias
from guardrl.tasks import make_task
from guardrl.tasks.base import away_in_action_space
from guardrl.tasks.metaworld import (
    EVAL_POOL_SEED,
    TRAIN_POOL_SEED,
    MetaWorldPickPlaceWallTask,
    WallBox,
    check_disjoint,
    restore,
    snapshot,
    task_pool,
)

warnings.filterwarnings("ignore", module="gymnasium.utils.passive_env_checker")

TASK = "metaworld-pick-place-wall"


@pytest.fixture(scope="module")
def task() -> MetaWorldPickPlaceWallTask:
    t = make_task(TASK)
    assert isinstance(t, MetaWorldPickPlaceWallTask)
    return t


@pytest.fixture(scope="module")
def env(task: MetaWorldPickPlaceWallTask):  # type: ignore[no-untyped-def]
    e = task.make_env()
    yield e
    e.close()


@pytest.mark.parametrize("seed", [TRAIN_POOL_SEED, EVAL_POOL_SEED])
def test_pool_starts_with_the_official_mt1_tasks(seed: int) -> None:
    import metaworld

    official = np.array([pickle.loads(t.data)["rand_vec"]
                         for t in metaworld.MT1("pick-place-wall-v3", seed=seed).train_tasks])
    np.testing.assert_array_equal(task_pool(seed, 120)[:50], official)


def test_training_and_evaluation_pools_share_no_task(task: MetaWorldPickPlaceWallTask) -> None:
    train, evaluation = task.pools()
    assert len(train) == task.train_pool_size and len(evaluation) == 150
    check_disjoint(train, evaluation)  # the real pools
    with pytest.raises(AssertionError, match="overlap"):
        check_disjoint(np.vstack([train[:3], evaluation[7:8]]), evaluation)


def test_seeds_select_pool_instances(task: MetaWorldPickPlaceWallTask, env) -> None:  # type: ignore[no-untyped-def]
    assert task.instance(EVAL_SEED_BASE + 4) == ("eval", 4)
    assert task.instance(3_000_007) == ("train", 3_000_007 % task.train_pool_size)
    _, evaluation = task.pools()
    obs, _ = task.reset(env, EVAL_SEED_BASE + 4)
    np.testing.assert_allclose(obs[36:39], evaluation[4, 3:], atol=1e-12)  # goal observed
    with pytest.raises(Exception, match="evaluation pool has 150"):
        task.reset(env, EVAL_SEED_BASE + 150)


def test_wall_box_from_the_model_is_table_a3(env) -> None:  # type: ignore[no-untyped-def]
    wall = MetaWorldPickPlaceWallTask.wall(env)
    np.testing.assert_allclose(wall.low, [-0.02, 0.74, 0.0], atol=1e-9)
    np.testing.assert_allclose(wall.high, [0.22, 0.76, 0.12], atol=1e-9)


def test_wall_distance_and_direction_by_hand() -> None:
    wall = WallBox(low=np.array([-0.02, 0.74, 0.0]), high=np.array([0.22, 0.76, 0.12]))
    d, g = wall.nearest(np.array([0.1, 0.70, 0.05]))  # in front of the face
    assert d == pytest.approx(0.04) and np.allclose(g, [0, -1, 0])
    d, g = wall.nearest(np.array([0.1, 0.78, 0.15]))  # above and behind the top edge
    assert d == pytest.approx(np.hypot(0.02, 0.03)) and np.allclose(g, np.array([0, 0.02, 0.03]) / d)
    d, g = wall.nearest(np.array([0.1, 0.745, 0.06]))  # inside: penetration, out the front
    assert d == pytest.approx(-0.005) and np.allclose(g, [0, -1, 0])


def test_geometry_uses_the_commanded_action(task: MetaWorldPickPlaceWallTask, env) -> None:  # type: ignore[no-untyped-def]
    obs, _ = task.reset(env, EVAL_SEED_BASE)
    toward = -np.append(task.geometry(env, obs).away, 0.0)
    g = task.geometry(env, obs, toward)
    assert g.approach_speed == pytest.approx(0.8)  # |a| = 1 → 0.01 m per 0.0125 s step
    assert task.geometry(env, obs, -toward).approach_speed == pytest.approx(-0.8)
    phi = task.features(g)
    assert phi.shape == (8,) and phi.dtype == np.float32
    assert phi[6] == pytest.approx(0.8)
    assert phi[7] == pytest.approx(min(g.clearance / 0.127, 1.0))
    assert task.hard(g) == (g.clearance <= 0.027)


def test_snapshot_branches_are_bitwise_identical_until_actions_differ(
        task: MetaWorldPickPlaceWallTask, env) -> None:  # type: ignore[no-untyped-def]
    obs, _ = task.reset(env, EVAL_SEED_BASE + 2)
    expert = task.expert(env)
    for _ in range(25):
        obs, *_ = env.step(expert(obs))
    snap = snapshot(env, obs)

    def branch(first_different: int) -> list[np.ndarray]:
        o = restore(env, snap)
        rows = [o]
        for k in range(30):
            a = expert(o)
            if k >= first_different:
                a = np.clip(a + 0.5, -1.0, 1.0)
            o, reward, _, _, info = env.step(a)
            base = env.unwrapped
            rows.append(np.concatenate([o, base.data.qpos, base.data.qvel,
                                        [reward, info["success"]]]))
        return rows

    a, b, c = branch(99), branch(99), branch(12)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    same = [np.array_equal(x, y) for x, y in zip(a, c, strict=True)]
    assert all(same[:13]) and not same[13]  # rows[13] follows the first differing action


def test_away_in_action_space_pads_the_gripper() -> None:
    np.testing.assert_array_equal(away_in_action_space(np.array([0.0, -1.0, 0.0]), 4),
                                  [0.0, -1.0, 0.0, 0.0])
    assert away_in_action_space(np.ones((5, 2)), 2).shape == (5, 2)
    with pytest.raises(ValueError):
        away_in_action_space(np.ones(3), 2)


def test_z_lift_gate_only_near_the_wall_with_a_horizontal_gradient() -> None:
    away = torch.tensor([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    clearance = torch.tensor([0.05, 0.2, 0.05])
    config = RecoveryConfig(lift_amplitude=0.5, lift_distance=0.10, lift_weak_z=0.2)
    lift = lift_bias(away, clearance, 4, config)
    assert lift is not None
    np.testing.assert_allclose(lift.numpy(), [[0, 0, 0.5, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
    assert lift_bias(away, clearance, 4, RecoveryConfig()) is None  # default: no gate
    nominal = torch.zeros(3, 4)
    low, high = -torch.ones(4), torch.ones(4)
    escape = escape_residual(nominal, away, 1.0, low, high, lift)
    np.testing.assert_allclose(escape.numpy()[0], [0, -1, 0.5, 0])
