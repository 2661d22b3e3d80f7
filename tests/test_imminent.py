"""The imminent-obstacle view: WallBoxes.first_hit, Geometry.ahead on the real PointMaze
Medium map, imminent_view's rule and the τ a guarded step reads (runtime/step.py).

Medium map row 1 (y = 2.5): free cells at x = -2.5 and -1.5, a wall cell from x = -1.0,
and the outer wall from y = 3.0 above. A ball at y = 2.7 is 0.2 from the top wall (its
nearest) and slides along it toward the wall cell ahead.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from guardrl.errors import ConfigError
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.step import corner_of, guarded_step, imminent_view, lookahead_of
from guardrl.tasks import Geometry
from guardrl.tasks.base import Ahead
from guardrl.tasks.pointmaze import BALL_RADIUS, PointMazeTask, WallBoxes
from tests.test_pointmaze import place

# two flush boxes forming a floor (y <= 0) and a wall box ahead (x >= 2.5)
BOXES = WallBoxes(centers=np.array([[0.5, -0.5], [1.5, -0.5], [3.0, 0.5]]),
                  half_sizes=np.array([[0.5, 0.5], [0.5, 0.5], [0.5, 1.5]]))


def test_first_hit_skips_the_flush_neighbour_and_finds_the_wall_ahead() -> None:
    hit = BOXES.first_hit(np.array([0.8, 0.3]), np.array([1.5, 0.0]), 0.1)
    assert hit is not None
    distance, away, box = hit
    assert distance == pytest.approx(1.7)  # to x = 2.5, not to the floor's seam at x = 1
    np.testing.assert_allclose(away, [-1.0, 0.0], atol=1e-12)
    assert box == 2


def test_first_hit_of_a_straight_approach_is_the_box_below() -> None:
    hit = BOXES.first_hit(np.array([0.8, 0.3]), np.array([0.0, -1.0]), 0.1)
    assert hit is not None
    assert hit[0] == pytest.approx(0.3)
    np.testing.assert_allclose(hit[1], [0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("velocity", [(-1.0, 0.0), (0.0, 1.0), (0.0, 0.0)])
def test_first_hit_none_when_the_path_is_clear_or_still(velocity: tuple[float, float]) -> None:
    assert BOXES.first_hit(np.array([0.8, 0.3]), np.array(velocity), 0.1) is None


def test_first_hit_none_when_already_touching() -> None:
    # inside the grown floor box (0.05 above the floor, radius 0.1)
    assert BOXES.first_hit(np.array([0.8, 0.05]), np.array([0.0, -1.0]), 0.1) is None


def test_real_maze_ahead_is_the_wall_the_slide_runs_into(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    g = task.geometry(env, place(env, (-1.5, 2.7), (2.0, 0.0)))
    assert g.clearance == pytest.approx(0.3 - BALL_RADIUS)  # the top wall is nearest
    np.testing.assert_allclose(g.away, [0.0, -1.0], atol=1e-9)
    assert g.approach_speed == pytest.approx(0.0, abs=1e-9)
    assert g.ahead is not None
    assert g.ahead.clearance == pytest.approx(0.5 - BALL_RADIUS)  # wall cell from x = -1
    np.testing.assert_allclose(g.ahead.away, [-1.0, 0.0], atol=1e-9)
    assert g.ahead.approach_speed == pytest.approx(2.0)
    # heading straight for the nearest wall: nothing else ahead
    straight = task.geometry(env, place(env, (-1.5, 2.7), (0.0, 1.0)))
    assert straight.ahead is None


def test_imminent_view_switches_only_when_the_wall_ahead_comes_first(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    near = task.geometry(env, place(env, (-1.5, 2.7), (2.0, 0.0)))
    # 0.4 - 0.2 * 2.0 = 0.0 < 0.2 - 0: the wall ahead is read, the clearance stays 0.2
    seen = imminent_view(near, 0.2)
    np.testing.assert_allclose(seen.away, [-1.0, 0.0], atol=1e-9)
    assert seen.approach_speed == pytest.approx(2.0)
    assert seen.clearance == near.clearance
    assert task.features(seen)[4] == pytest.approx(2.0)  # φ's v_app
    assert imminent_view(near, 0.0) is near  # τ = 0: the thesis's nearest obstacle
    # further back: 0.9 - 0.2 * 2.0 = 0.5 >= 0.2, the nearest wall stays
    far = task.geometry(env, place(env, (-2.0, 2.7), (2.0, 0.0)))
    assert far.ahead is not None
    assert imminent_view(far, 0.2) is far


def test_imminent_view_keeps_a_faster_approach_to_the_nearest() -> None:
    g = Geometry(clearance=0.2, away=np.array([0.0, 1.0]), velocity=np.array([0.5, -2.0]),
                 approach_speed=2.0, goal_distance=1.0,
                 ahead=Ahead(clearance=0.3, away=np.array([-1.0, 0.0]), approach_speed=0.5))
    assert imminent_view(g, 0.5) is g


def test_corner_view_reads_both_walls_as_one_obstacle(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    diagonal = np.array([-1.0, -1.0]) / np.sqrt(2.0)
    # v = (2, 0) picks the wall ahead and v = (1, 0) the nearest (0.4 - 0.2 = 0.2 >= 0.2):
    # the committed view switches walls between the two, the corner view reads one ĝ
    fast = task.geometry(env, place(env, (-1.5, 2.7), (2.0, 0.0)))
    slow = task.geometry(env, place(env, (-1.5, 2.7), (1.0, 0.0)))
    assert fast.ahead is not None and slow.ahead is not None
    np.testing.assert_allclose(imminent_view(fast, 0.2).away, [-1.0, 0.0], atol=1e-9)
    assert imminent_view(slow, 0.2) is slow
    for g, speed in ((fast, 2.0), (slow, 1.0)):
        seen = imminent_view(g, 0.2, corner=0.45)  # the wall ahead is 0.4 away
        np.testing.assert_allclose(seen.away, diagonal, atol=1e-9)
        assert seen.approach_speed == pytest.approx(speed / np.sqrt(2.0))
        assert seen.clearance == g.clearance and seen.ahead is None
    # the wall ahead beyond the corner clearance, or τ = 0: the committed view
    np.testing.assert_allclose(imminent_view(fast, 0.2, corner=0.3).away, [-1.0, 0.0],
                               atol=1e-9)
    assert imminent_view(fast, 0.0, corner=0.45) is fast


def test_guarded_step_reads_the_configured_corner(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    g = task.geometry(env, place(env, (-1.5, 2.7), (1.0, 0.0)))
    task_default = _Spy(GuardConfig())  # None: the task's corner clearance (PointMaze 0.45)
    wider, off = _Spy(GuardConfig(corner_clearance=0.6)), _Spy(GuardConfig(corner_clearance=0.0))
    for spy in (task_default, wider, off):
        guarded_step(task, spy, g, np.zeros(2, dtype=np.float32))
    assert task.corner_clearance == 0.45
    assert corner_of(task, task_default) == 0.45 and corner_of(task, wider) == 0.6
    assert corner_of(task, off) == 0.0 and corner_of(task, _Spy(None)) == 0.0
    for spy in (task_default, wider):  # the wall ahead is 0.4 away: one corner
        np.testing.assert_allclose(spy.seen[0][0][:2], [-np.sqrt(0.5)] * 2, atol=1e-6)
        assert spy.seen[0][1] == pytest.approx(np.sqrt(0.5))
    np.testing.assert_allclose(off.seen[0][0][:2], [0.0, -1.0], atol=1e-6)  # the nearest


@pytest.mark.parametrize("bad", [-0.1, float("nan"), "0.4"])
def test_corner_clearance_must_be_a_non_negative_number(bad: object) -> None:
    with pytest.raises(ConfigError, match="corner_clearance"):
        GuardConfig(corner_clearance=bad)  # type: ignore[arg-type]


class _Spy:
    """A decider that records what it is shown."""

    def __init__(self, config: Any) -> None:
        self.config = config
        self.seen: list[tuple[np.ndarray, float]] = []

    def decide(self, features: Any, nominal_action: Any, clearance: float,
               approach_speed: float) -> tuple[np.ndarray, Any]:
        self.seen.append((np.asarray(features), approach_speed))
        return np.asarray(nominal_action, dtype=np.float32), None


def test_guarded_step_reads_the_configured_lookahead(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    g = task.geometry(env, place(env, (-1.5, 2.7), (2.0, 0.0)))
    proposal = np.zeros(2, dtype=np.float32)
    # None: the task's τ (PointMaze 0.2 s); the corner reading off (its own test is below)
    task_default = _Spy(GuardConfig(corner_clearance=0.0))
    nearest = _Spy(GuardConfig(obstacle_lookahead=0.0))
    no_config = _Spy(None)  # e.g. the Recovery RL switch: the nearest obstacle
    for spy in (task_default, nearest, no_config):
        guarded_step(task, spy, g, proposal)
    assert task.obstacle_lookahead > 0
    assert lookahead_of(task, task_default) == task.obstacle_lookahead
    assert task_default.seen[0][1] == pytest.approx(2.0)
    assert nearest.seen[0][1] == pytest.approx(0.0, abs=1e-9)
    assert no_config.seen[0][1] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(task_default.seen[0][0][:2], [-1.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), "0.2", True])
def test_obstacle_lookahead_must_be_a_non_negative_number(bad: object) -> None:
    with pytest.raises(ConfigError, match="obstacle_lookahead"):
        GuardConfig(obstacle_lookahead=bad)  # type: ignore[arg-type]
