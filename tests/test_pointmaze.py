"""Tests for guardrl.tasks.pointmaze: wall geometry, planner, expert, resets, registry.

The hand-computed cases use the Medium map (row 0 at the top, x = c − 3.5, y = 3.5 − r):

    r0  1 1 1 1 1 1 1 1
    r1  1 0 0 1 1 0 0 1
    r2  1 0 0 1 0 0 0 1
    r3  1 1 0 0 0 1 1 1
    r4  1 0 0 1 0 0 0 1
    r5  1 0 1 0 0 1 0 1
    r6  1 0 0 0 1 0 0 1
    r7  1 1 1 1 1 1 1 1
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from guardrl.errors import UnknownTaskError
from guardrl.tasks import Geometry, make_task, task_names
from guardrl.tasks.pointmaze import BALL_RADIUS, MazePlanner, PointMazeTask, WallBoxes

MEDIUM_MAP = [
    [1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 1, 1, 0, 0, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 1, 0, 0, 0, 1, 1, 1],
    [1, 0, 0, 1, 0, 0, 0, 1],
    [1, 0, 1, 0, 0, 1, 0, 1],
    [1, 0, 0, 0, 1, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1, 1],
]


def place(env: gym.Env[Any, Any], xy: Any, v: Any = (0.0, 0.0)) -> dict[str, np.ndarray]:
    """Put the ball at ``xy`` with velocity ``v`` and return the env's observation dict."""
    base = env.unwrapped
    base.point_env.set_state(np.asarray(xy, dtype=np.float64), np.asarray(v, dtype=np.float64))
    point_obs, _ = base.point_env._get_obs()
    obs: dict[str, np.ndarray] = base._get_obs(point_obs)
    return obs


def map_distance(maze_map: list[list[int]], xy: np.ndarray) -> float:
    """Independent brute force: distance from ``xy`` to the nearest unit wall square
    (an 8 × 8 map, cell (r, c) centred at (c − 3.5, 3.5 − r))."""
    best = np.inf
    for r, row in enumerate(maze_map):
        for c, cell in enumerate(row):
            if cell != 1:
                continue
            centre = np.array([c - 3.5, 3.5 - r])
            outside = np.maximum(np.abs(xy - centre) - 0.5, 0.0)
            best = min(best, float(np.hypot(*outside)))
    return best


# --- WallBoxes.nearest on synthetic boxes ---------------------------------------------

BOX = WallBoxes(centers=np.array([[0.0, 0.0]]), half_sizes=np.array([[1.0, 0.5]]))


@pytest.mark.parametrize(
    ("point", "distance", "away"),
    [
        ((2.5, 0.2), 1.5, (1.0, 0.0)),  # right face
        ((-1.25, -0.4), 0.25, (-1.0, 0.0)),  # left face
        ((0.3, 1.5), 1.0, (0.0, 1.0)),  # top face
        ((-0.9, -0.7), 0.2, (0.0, -1.0)),  # bottom face
    ],
)
def test_nearest_beside_a_face(point: tuple[float, float], distance: float,
                               away: tuple[float, float]) -> None:
    d, g = BOX.nearest(np.array(point))
    assert d == pytest.approx(distance)
    np.testing.assert_allclose(g, away, atol=1e-12)


def test_nearest_diagonal_from_a_corner() -> None:
    # corner (-1, -0.5); offset (-0.3, -0.4): distance 0.5 along (-0.6, -0.8)
    d, g = BOX.nearest(np.array([-1.3, -0.9]))
    assert d == pytest.approx(0.5)
    np.testing.assert_allclose(g, [-0.6, -0.8], atol=1e-12)
    # corner (1, 0.5); offset (1, 1)
    d, g = BOX.nearest(np.array([2.0, 1.5]))
    assert d == pytest.approx(np.sqrt(2.0))
    np.testing.assert_allclose(g, [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_nearest_picks_the_nearer_box() -> None:
    boxes = WallBoxes(centers=np.array([[0.0, 0.0], [5.0, 0.0]]),
                      half_sizes=np.array([[1.0, 0.5], [0.5, 0.5]]))
    d, g = boxes.nearest(np.array([3.8, 0.0]))  # 2.8 to box 0, 0.7 to box 1
    assert d == pytest.approx(0.7)
    np.testing.assert_allclose(g, [-1.0, 0.0], atol=1e-12)
    d, g = boxes.nearest(np.array([1.5, 0.1]))  # 0.5 to box 0, 3.0 to box 1
    assert d == pytest.approx(0.5)
    np.testing.assert_allclose(g, [1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("point", "distance", "away"),
    [
        ((0.8, 0.1), -0.2, (1.0, 0.0)),  # nearest face +x
        ((-0.1, -0.35), -0.15, (0.0, -1.0)),  # nearest face −y
        ((-0.95, 0.0), -0.05, (-1.0, 0.0)),  # nearest face −x
    ],
)
def test_nearest_inside_gives_negative_depth_and_outward_normal(
        point: tuple[float, float], distance: float, away: tuple[float, float]) -> None:
    d, g = BOX.nearest(np.array(point))
    assert d == pytest.approx(distance)
    np.testing.assert_allclose(g, away, atol=1e-12)


def test_nearest_away_is_unit_on_random_points() -> None:
    rng = np.random.default_rng(0)
    for point in rng.uniform(-3, 3, size=(200, 2)):
        d, g = BOX.nearest(point)
        assert np.linalg.norm(g) == pytest.approx(1.0)
        outside = np.maximum(np.abs(point) - np.array([1.0, 0.5]), 0.0)
        if np.any(outside > 0):
            assert d == pytest.approx(np.hypot(*outside))


# --- walls read from the real model ---------------------------------------------------


def test_walls_match_the_maze_map(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    maze = env.unwrapped.maze
    assert [list(row) for row in maze.maze_map] == MEDIUM_MAP
    walls = task.walls(env)
    expected = sorted(
        tuple(np.round(maze.cell_rowcol_to_xy(np.array([r, c])), 9))
        for r, row in enumerate(MEDIUM_MAP) for c, cell in enumerate(row) if cell == 1
    )
    got = sorted(tuple(np.round(xy, 9)) for xy in walls.centers)
    assert got == expected
    np.testing.assert_allclose(walls.half_sizes, 0.5)
    model = env.unwrapped.model
    ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "particle_geom")
    assert model.geom_size[ball, 0] == pytest.approx(BALL_RADIUS)


# --- geometry on the real env ---------------------------------------------------------


def test_geometry_beside_a_wall_face(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    # Cell (2, 4) spans x ∈ [0, 1], y ∈ [1, 2]; its left neighbour (2, 3) is a wall whose
    # right face is x = 0. At (0.3, 1.3) that face is 0.3 away; the next walls are the
    # top wall (1, 4) at 0.7 and the corner (1, 0) of wall (3, 5) at √(0.49 + 0.09).
    task, env = medium
    obs = place(env, [0.3, 1.3], [-0.8, 0.3])
    geo = task.geometry(env, obs)
    assert geo.clearance == pytest.approx(0.3 - BALL_RADIUS)
    np.testing.assert_allclose(geo.away, [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(geo.velocity, [-0.8, 0.3])
    assert geo.approach_speed == pytest.approx(0.8)  # moving toward the wall: positive
    goal = obs["desired_goal"]
    assert geo.goal_distance == pytest.approx(np.hypot(goal[0] - 0.3, goal[1] - 1.3))
    assert not task.hard(geo)

    away = task.geometry(env, place(env, [0.3, 1.3], [0.5, -0.2]))
    assert away.approach_speed == pytest.approx(-0.5)  # moving away: negative
    along = task.geometry(env, place(env, [0.3, 1.3], [0.0, 0.7]))
    assert along.approach_speed == pytest.approx(0.0, abs=1e-12)


def test_geometry_collision_band(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    geo = task.geometry(env, place(env, [0.2, 1.5]))
    assert geo.clearance == pytest.approx(0.1)
    assert task.hard(geo)  # 0.1 ≤ ε_coll = 0.12
    geo = task.geometry(env, place(env, [0.25, 1.5]))
    assert geo.clearance == pytest.approx(0.15)
    assert not task.hard(geo)


def test_geometry_diagonal_from_a_wall_corner(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    # (0.3, 0.8) lies in free cell (3, 4); the nearest wall point is the corner (0, 1) of
    # wall (2, 3), offset (0.3, −0.2); wall (4, 3) is 0.8 below, wall (3, 5) 0.7 right.
    task, env = medium
    obs = place(env, [0.3, 0.8], [-0.3, 0.2])
    geo = task.geometry(env, obs)
    dist = np.sqrt(0.3**2 + 0.2**2)
    assert geo.clearance == pytest.approx(dist - BALL_RADIUS)
    np.testing.assert_allclose(geo.away, np.array([0.3, -0.2]) / dist, atol=1e-12)
    # velocity straight at the corner: v_app = |v|
    assert geo.approach_speed == pytest.approx(np.hypot(0.3, 0.2))


def test_geometry_after_a_zero_action_step(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    task.reset(env, seed=3)
    place(env, [0.3, 1.3], [-0.5, 0.0])
    obs, *_ = env.step(np.zeros(2, dtype=np.float32))
    geo = task.geometry(env, obs)
    x, y, vx, vy = obs["observation"]
    assert x < 0.3  # it moved toward the wall
    assert geo.clearance == pytest.approx(x - BALL_RADIUS)
    assert geo.approach_speed == pytest.approx(-vx)
    assert geo.approach_speed > 0
    np.testing.assert_allclose(geo.velocity, [vx, vy])


def test_geometry_matches_map_and_mujoco_on_random_states(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    base = env.unwrapped
    model, data = base.model, base.data
    ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "particle_geom")
    blocks = [g for g in range(model.ngeom)
              if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("block")]
    free = [(r, c) for r, row in enumerate(MEDIUM_MAP) for c, cell in enumerate(row) if cell == 0]
    rng = np.random.default_rng(7)
    fromto = np.zeros(6)
    for _ in range(60):
        r, c = free[rng.integers(len(free))]
        xy = np.array([c - 3.5, 3.5 - r]) + rng.uniform(-0.45, 0.45, 2)
        v = rng.normal(size=2)
        geo = task.geometry(env, place(env, xy, v))
        assert geo.clearance == pytest.approx(map_distance(MEDIUM_MAP, xy) - BALL_RADIUS)
        assert geo.approach_speed == pytest.approx(-float(v @ geo.away))
        assert np.linalg.norm(geo.away) == pytest.approx(1.0)
        mj_best, mj_away = np.inf, np.zeros(2)
        for g in blocks:
            dist = mujoco.mj_geomDistance(model, data, ball, g, 10.0, fromto)
            if dist < mj_best:
                mj_best = dist
                mj_away = fromto[:2] - fromto[3:5]
        assert geo.clearance == pytest.approx(mj_best, abs=1e-6)
        if mj_best > 1e-3:
            np.testing.assert_allclose(geo.away, mj_away / np.linalg.norm(mj_away), atol=1e-5)


# --- features -------------------------------------------------------------------------


def test_features_layout(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    assert task.feature_dim == 7
    assert task.feature_names == ("away_x", "away_y", "velocity_x", "velocity_y",
                                  "approach_speed", "goal_distance", "clearance_norm")
    geo = task.geometry(env, place(env, [0.3, 1.3], [-0.8, 0.3]))
    phi = task.features(geo)
    assert phi.shape == (7,)
    assert phi.dtype == np.float32
    expected = [1.0, 0.0, -0.8, 0.3, 0.8, geo.goal_distance, 0.2 / 0.5]
    np.testing.assert_allclose(phi, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("clearance", "norm"), [(0.1, 0.2), (0.5, 1.0), (2.0, 1.0),
                                                 (-0.05, -0.1)])
def test_features_clearance_norm(medium: tuple[PointMazeTask, gym.Env[Any, Any]],
                                 clearance: float, norm: float) -> None:
    task, _ = medium
    geo = Geometry(clearance=clearance, away=np.array([0.6, -0.8]),
                   velocity=np.array([0.1, 0.2]), approach_speed=0.1, goal_distance=3.0)
    phi = task.features(geo)
    np.testing.assert_allclose(phi, [0.6, -0.8, 0.1, 0.2, 0.1, 3.0, norm], rtol=1e-6)


# --- thresholds, episode length, termination ------------------------------------------


def test_thresholds_and_episode_lengths(medium: tuple[PointMazeTask, gym.Env[Any, Any]],
                                        large: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    for (task, env), steps in ((medium, 600), (large, 900)):
        th = task.thresholds
        assert (th.collision, th.unsafe, th.active_range) == (0.12, 0.12, 0.5)
        assert task.max_episode_steps == steps
        assert env.spec is not None and env.spec.max_episode_steps == steps
        assert env.unwrapped.continuing_task is False
    assert medium[0].stratified is False and large[0].stratified is True


@pytest.mark.parametrize("name", ["pointmaze-medium", "pointmaze-large"])
def test_time_limit_truncates_at_max_steps(name: str) -> None:
    task = make_task(name)
    env = task.make_env()
    try:
        task.reset(env, seed=1)
        zero = np.zeros(2, dtype=np.float32)
        for step in range(1, task.max_episode_steps + 1):
            _, _, terminated, truncated, _ = env.step(zero)
            assert not terminated  # the ball sits still, > 0.45 from the goal
            assert truncated == (step == task.max_episode_steps)
    finally:
        env.close()


def test_expert_reaches_goal_and_success_ends_episode(
        medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    obs, _ = task.reset(env, seed=0)
    expert = task.expert(env)
    expert.reset()
    terminated = truncated = False
    info: dict[str, Any] = {}
    steps = 0
    while not (terminated or truncated):
        action = expert(obs)
        assert action.shape == (2,) and action.dtype == np.float32
        assert np.all(np.abs(action) <= 1.0)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
    assert terminated and not truncated
    assert steps < task.max_episode_steps
    assert info["success"] is True
    assert task.is_success(info)
    assert np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]) <= 0.45
    assert not task.is_success({})


# --- resets ---------------------------------------------------------------------------


def _cells(task: PointMazeTask, env: gym.Env[Any, Any],
           obs: dict[str, np.ndarray]) -> tuple[tuple[int, int], tuple[int, int]]:
    planner = task.planner(env)
    return planner.cell_of(obs["observation"][:2]), planner.cell_of(obs["desired_goal"])


def test_large_stratified_reset_shares(large: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = large
    planner = task.planner(env)
    lengths = np.array([int(planner.distances(g)[s]) for g in planner.free_cells
                        for s in planner.free_cells if s != g])
    assert lengths.min() > 0  # the Large maze is connected
    q1, q2 = np.quantile(lengths, [1 / 3, 2 / 3])

    def stratum(length: int) -> int:
        return 0 if length <= q1 else 1 if length <= q2 else 2

    # With integer path lengths the terciles are uneven: uniform pair sampling would give
    # about 0.39/0.33/0.28, which the tight check below tells apart from 0.3/0.4/0.3.
    pair_shares = np.bincount([stratum(x) for x in lengths], minlength=3) / len(lengths)
    assert abs(pair_shares[0] - 0.3) > 0.05
    n = 1000
    picked = np.zeros(n, dtype=np.int64)
    for seed in range(n):
        obs, _ = task.reset(env, seed=seed)
        start, goal = _cells(task, env, obs)
        if seed < 20:
            assert (start, goal) == task._stratified_cells(planner, seed)
        assert start != goal
        assert planner.grid[start] == 0 and planner.grid[goal] == 0
        picked[seed] = stratum(int(planner.distances(goal)[start]))
    first = np.bincount(picked[:200], minlength=3) / 200
    np.testing.assert_allclose(first, task.reset_strata, atol=0.1)
    np.testing.assert_allclose(first, [0.3, 0.4, 0.3], atol=0.1)
    shares = np.bincount(picked, minlength=3) / n
    np.testing.assert_allclose(shares, [0.3, 0.4, 0.3], atol=0.05)


@pytest.mark.parametrize("which", ["medium", "large"])
def test_reset_is_deterministic(which: str, request: pytest.FixtureRequest) -> None:
    task, env = request.getfixturevalue(which)
    a, _ = task.reset(env, seed=11)
    env.step(np.ones(2, dtype=np.float32))
    b, _ = task.reset(env, seed=11)
    c, _ = task.reset(env, seed=12)
    np.testing.assert_array_equal(a["observation"], b["observation"])
    np.testing.assert_array_equal(a["desired_goal"], b["desired_goal"])
    assert not (np.array_equal(a["observation"], c["observation"])
                and np.array_equal(a["desired_goal"], c["desired_goal"]))


def test_reset_starts_still_in_a_free_cell(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    for seed in range(20):
        obs, _ = task.reset(env, seed=seed)
        start, goal = _cells(task, env, obs)
        assert MEDIUM_MAP[start[0]][start[1]] == 0 and MEDIUM_MAP[goal[0]][goal[1]] == 0
        np.testing.assert_array_equal(obs["observation"][2:], [0.0, 0.0])


# --- MazePlanner ----------------------------------------------------------------------


def _centre(r: int, c: int) -> np.ndarray:
    return np.array([c - 3.5, 3.5 - r])


def test_planner_distances_on_medium(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    _, env = medium
    planner = MazePlanner(env.unwrapped.maze)
    dist = planner.distances((1, 1))
    assert dist[1, 1] == 0
    assert dist[1, 2] == 1 and dist[2, 1] == 1
    assert dist[2, 2] == 2
    # (1,1)→(1,2)→(2,2)→(3,2)→(3,3)→(3,4)→(2,4)→(2,5)→(1,5)
    assert dist[1, 5] == 8
    grid = np.array(MEDIUM_MAP)
    assert np.all(dist[grid == 1] == -1)
    assert np.all(dist[grid == 0] >= 0)
    assert len(planner.free_cells) == int((grid == 0).sum())
    # BFS consistency: every free cell but the goal has a neighbour one step closer
    for r, c in planner.free_cells:
        if (r, c) == (1, 1):
            continue
        around = [dist[r + dr, c + dc] for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        assert dist[r, c] - 1 in around
        assert all(a < 0 or abs(a - dist[r, c]) <= 1 for a in around)


def test_planner_cell_round_trip(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    planner = task.planner(env)
    for cell in planner.free_cells:
        np.testing.assert_allclose(planner.center_of(cell), _centre(*cell))
        assert planner.cell_of(planner.center_of(cell) + np.array([0.3, -0.3])) == cell


def test_waypoint_along_shortest_path(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    # From (3, 2) to a goal in (1, 5) the shortest path is unique:
    # (3,2) → (3,3) → (3,4) → (2,4) → (2,5) → (1,5).
    task, env = medium
    planner = task.planner(env)
    goal = _centre(1, 5) + np.array([0.1, -0.05])
    start = _centre(3, 2) + np.array([0.2, 0.1])
    np.testing.assert_allclose(planner.waypoint(start, goal, 1), _centre(3, 3))
    np.testing.assert_allclose(planner.waypoint(start, goal, 2), _centre(3, 4))
    np.testing.assert_allclose(planner.waypoint(start, goal, 3), _centre(2, 4))
    np.testing.assert_allclose(planner.waypoint(start, goal), _centre(3, 3))


def test_waypoint_returns_goal_when_close(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    planner = task.planner(env)
    goal = _centre(1, 5) + np.array([0.1, -0.05])
    # one cell away, and inside the goal cell: the goal itself
    np.testing.assert_allclose(planner.waypoint(_centre(2, 5), goal, 1), goal)
    np.testing.assert_allclose(planner.waypoint(_centre(1, 5), goal, 1), goal)
    # two cells away with lookahead 2: the goal, with lookahead 1: the next cell
    np.testing.assert_allclose(planner.waypoint(_centre(2, 4), goal, 2), goal)
    np.testing.assert_allclose(planner.waypoint(_centre(2, 4), goal, 1), _centre(2, 5))


def test_expert_target_blends_waypoints(medium: tuple[PointMazeTask, gym.Env[Any, Any]]) -> None:
    task, env = medium
    expert = task.expert(env)
    goal = _centre(1, 5)
    start = _centre(3, 2)
    cut = expert.corner_cut
    assert 0.0 < cut < 1.0
    expected = (1 - cut) * _centre(3, 3) + cut * _centre(3, 4)
    np.testing.assert_allclose(expert.target(start, goal), expected)


# --- registry -------------------------------------------------------------------------


def test_unknown_task_lists_known_tasks() -> None:
    with pytest.raises(UnknownTaskError) as info:
        make_task("pointmaze-huge")
    message = str(info.value)
    assert "pointmaze-huge" in message
    for name in ("pointmaze-medium", "pointmaze-large"):
        assert name in message
    assert isinstance(info.value, KeyError)
    assert {"pointmaze-medium", "pointmaze-large"} <= set(task_names())


def test_bad_size_rejected() -> None:
    with pytest.raises(ValueError, match="medium"):
        PointMazeTask("huge")  # type: ignore[arg-type]
