"""PointMaze Medium and Large (gymnasium-robotics, MuJoCo), Appendix A.1 / Table A.1.

Geometry is analytic: the maze's walls are axis-aligned boxes (``block_*`` geoms), so the
clearance d_obs from the ball's surface to the nearest wall is a point-to-AABB distance
minus the ball radius, and ĝ points from the closest wall point to the ball centre.
The feature vector is φ(s) = [ĝx, ĝy, vx, vy, v_app, d_goal, d_wall,norm] (Appendix A.1).

The module also holds the maze planner (BFS over free cells) and the scripted
waypoint expert whose demonstrations the behaviour-cloned nominal imitates.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from guardrl.errors import InvalidInputError
from guardrl.io import check_finite
from guardrl.tasks.base import Ahead, Geometry, SafetyThresholds, Task

BALL_RADIUS = 0.1
"""Radius of the PointMaze ball (its MuJoCo sphere geom)."""

# --- Point-mass dynamics (the forward model of PointMazeTask.predict_motion) --------------
# Read from gymnasium-robotics' PointMaze (envs/maze/point.py, envs/assets/point/point.xml)
# and checked against the simulator: away from walls the model reproduces MuJoCo's
# positions and velocities to ~1e-15 (tests/test_forward_model_pointmaze.py).

POINT_MASS = 4.0 / 3.0 * np.pi * BALL_RADIUS**3 * 1000.0
"""Mass of the ball, 4.18879: point.xml has ``inertiafromgeom="true"`` and the sphere geom of
radius 0.1 the default ``density="1000"`` (MuJoCo's ``body_mass`` reads the same)."""
POINT_DAMPING = 1.0
"""Viscous damping of each slide joint ``ball_x``/``ball_y`` (point.xml ``<joint damping="1">``
default), N·s/unit."""
POINT_GEAR = 100.0
"""Actuator gear of ``motor_x``/``motor_y`` (point.xml): an action a ∈ [-1, 1] is a force
100·a on the ball (MuJoCo clamps it to ``ctrlrange="-1 1"``, as ``PointEnv.step`` does)."""
POINT_TIMESTEP = 0.01
"""MuJoCo ``<option timestep="0.01" integrator="Euler">`` (point.xml), seconds."""
POINT_FRAME_SKIP = 1
"""MuJoCo substeps per env step (``PointEnv(frame_skip=1)`` in point.py)."""
POINT_VELOCITY_LIMIT = 5.0
"""``PointEnv._clip_velocity``: each step clips qvel to [-5, 5] *before* simulating (so the
velocity an observation reports may exceed it by one step's gain)."""
CONTROL_DT = POINT_TIMESTEP * POINT_FRAME_SKIP
"""Δt of one env step, 0.01 s (the observation's velocity is qvel, in units/s)."""

_ALPHA = POINT_MASS / (POINT_MASS + POINT_TIMESTEP * POINT_DAMPING)
"""One MuJoCo substep's velocity decay: the Euler integrator treats joint damping implicitly,
(m + h·d)·v⁺ = m·v + h·gear·a, so v⁺ = α·v + β·a with α = m/(m + h·d) ≈ 0.997618."""
_BETA = POINT_TIMESTEP * POINT_GEAR / (POINT_MASS + POINT_TIMESTEP * POINT_DAMPING)
"""One substep's force gain β = h·gear/(m + h·d) ≈ 0.238164 (units/s per unit action)."""
_STEP_VELOCITY = _ALPHA**POINT_FRAME_SKIP
"""A of one env step, v' = A·v + B·a (frame_skip substeps, the action held)."""
_STEP_FORCE = _BETA * sum(_ALPHA**j for j in range(POINT_FRAME_SKIP))
"""B of one env step."""
_STEP_DISP_VELOCITY = POINT_TIMESTEP * sum(_ALPHA**j for j in range(1, POINT_FRAME_SKIP + 1))
"""C of one env step, Δx = C·v + D·a: semi-implicit Euler moves by h·v⁺ each substep."""
_STEP_DISP_FORCE = POINT_TIMESTEP * _BETA * sum(
    sum(_ALPHA**i for i in range(j)) for j in range(1, POINT_FRAME_SKIP + 1)
)
"""D of one env step (with frame_skip = 1, C = h·α, D = h·β, i.e. Δx = h·v')."""

_ENV_IDS = {"medium": "PointMaze_MediumDense-v3", "large": "PointMaze_LargeDense-v3"}
_EPISODE_STEPS = {"medium": 600, "large": 900}
_MIN_SPEED = 1e-6

Cell = tuple[int, int]


def _ensure_registered() -> None:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


@dataclass(frozen=True)
class WallBoxes:
    """The maze walls as axis-aligned boxes in the xy plane."""

    centers: np.ndarray
    """(N, 2) box centres."""
    half_sizes: np.ndarray
    """(N, 2) box half extents."""

    @classmethod
    def from_model(cls, model: Any) -> WallBoxes:
        """Read every ``block_*`` box geom (the maze walls, plus any extra wall named so)."""
        import mujoco

        rows = []
        for geom_id in range(model.ngeom):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom_id) or ""
            if name.startswith("block") and model.geom_type[geom_id] == mujoco.mjtGeom.mjGEOM_BOX:
                rows.append((model.geom_pos[geom_id, :2], model.geom_size[geom_id, :2]))
        if not rows:
            raise ValueError("the maze model has no block_* wall geoms")
        centers = np.array([r[0] for r in rows], dtype=np.float64)
        half = np.array([r[1] for r in rows], dtype=np.float64)
        return cls(centers=centers, half_sizes=half)

    def nearest(self, point: np.ndarray) -> tuple[float, np.ndarray]:
        """Distance from ``point`` to the union of boxes and the unit vector away from it.

        Inside a box the distance is negative (penetration depth) and the vector points
        out through the nearest face.
        """
        distance, away, _ = self.nearest_box(point)
        return distance, away

    def nearest_box(self, point: np.ndarray) -> tuple[float, np.ndarray, int]:
        """:meth:`nearest` and the index of the box it is measured to."""
        offset = point[None, :] - self.centers
        excess = np.abs(offset) - self.half_sizes
        outside = np.maximum(excess, 0.0)
        dist = np.sqrt(np.sum(outside * outside, axis=1))
        inside = np.max(excess, axis=1)
        signed = np.where(dist > 0.0, dist, np.minimum(inside, 0.0))
        i = int(np.argmin(signed))
        if signed[i] > 0.0:
            closest = np.clip(point, self.centers[i] - self.half_sizes[i],
                              self.centers[i] + self.half_sizes[i])
            away = (point - closest) / signed[i]
        else:  # inside: leave through the face of least penetration
            axis = int(np.argmax(excess[i]))
            away = np.zeros(2)
            away[axis] = 1.0 if offset[i, axis] >= 0.0 else -1.0
        return float(signed[i]), away, i

    def first_hit(self, point: np.ndarray, velocity: np.ndarray,
                  radius: float) -> tuple[float, np.ndarray, int] | None:
        """The box that a disc of ``radius`` at ``point`` moving along ``velocity`` in a
        straight line touches first: its distance from ``point``, the unit vector away
        from its nearest point (as :meth:`nearest`, for that box alone) and its index; None
        when the path touches no box, the disc already overlaps one, or the motion is
        (near) zero.

        A slab test of the ray from ``point`` against every box grown by ``radius``. A wall
        the disc slides along, parallel, is not on the path, nor is its flush neighbour."""
        speed2 = float(velocity @ velocity)
        if speed2 < _MIN_SPEED * _MIN_SPEED:
            return None
        lo = self.centers - self.half_sizes - radius
        hi = self.centers + self.half_sizes + radius
        enter = np.full(len(lo), -np.inf)
        leave = np.full(len(lo), np.inf)
        for axis in range(2):
            p, v = float(point[axis]), float(velocity[axis])
            if abs(v) < _MIN_SPEED:  # parallel to these faces: inside the slab or a miss
                outside = (p < lo[:, axis]) | (p > hi[:, axis])
                leave[outside] = -np.inf
                continue
            t1, t2 = (lo[:, axis] - p) / v, (hi[:, axis] - p) / v
            enter = np.maximum(enter, np.minimum(t1, t2))
            leave = np.minimum(leave, np.maximum(t1, t2))
        hit = (enter <= leave) & (enter > 0.0)
        if not hit.any():
            return None
        i = int(np.argmin(np.where(hit, enter, np.inf)))
        closest = np.clip(point, self.centers[i] - self.half_sizes[i],
                          self.centers[i] + self.half_sizes[i])
        offset = point - closest
        distance = float(np.hypot(offset[0], offset[1]))
        if distance <= 0.0:
            return None
        return distance, offset / distance, i


class MazePlanner:
    """Breadth-first search over the maze's free cells; gives the next waypoint to a goal."""

    def __init__(self, maze: Any) -> None:
        self.maze = maze
        self.grid = np.array(
            [[1 if cell == 1 else 0 for cell in row] for row in maze.maze_map], dtype=np.int8
        )
        self.free_cells: list[Cell] = [
            (int(r), int(c)) for r, c in zip(*np.nonzero(self.grid == 0), strict=True)
        ]
        self._distance_cache: dict[Cell, np.ndarray] = {}

    def cell_of(self, xy: np.ndarray) -> Cell:
        r, c = self.maze.cell_xy_to_rowcol(xy)
        r = int(np.clip(r, 0, self.grid.shape[0] - 1))
        c = int(np.clip(c, 0, self.grid.shape[1] - 1))
        return r, c

    def center_of(self, cell: Cell) -> np.ndarray:
        return np.asarray(self.maze.cell_rowcol_to_xy(np.array(cell)), dtype=np.float64)

    def distances(self, goal: Cell) -> np.ndarray:
        """BFS path length in cells from every cell to ``goal`` (-1 for walls/unreachable)."""
        if goal not in self._distance_cache:
            dist = -np.ones(self.grid.shape, dtype=np.int64)
            dist[goal] = 0
            queue = deque([goal])
            while queue:
                r, c = queue.popleft()
                for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    nr, nc = r + dr, c + dc
                    if (0 <= nr < self.grid.shape[0] and 0 <= nc < self.grid.shape[1]
                            and self.grid[nr, nc] == 0 and dist[nr, nc] < 0):
                        dist[nr, nc] = dist[r, c] + 1
                        queue.append((nr, nc))
            self._distance_cache[goal] = dist
        return self._distance_cache[goal]

    def waypoint(self, position: np.ndarray, goal: np.ndarray, lookahead: int = 1) -> np.ndarray:
        """Centre of the cell ``lookahead`` cells ahead on a shortest path to ``goal``; the
        goal itself once it is within ``lookahead`` cells. A lookahead above one aims past
        the next corner, so the ball cuts corners (fast, and close to the walls)."""
        dist = self.distances(self.cell_of(goal))
        cell = self.cell_of(position)
        for _ in range(lookahead):
            if dist[cell] <= 1:
                return np.asarray(goal, dtype=np.float64)
            cell = self._downhill(cell, dist)
        return self.center_of(cell)

    @staticmethod
    def _downhill(cell: Cell, dist: np.ndarray) -> Cell:
        r, c = cell
        best, best_d = cell, dist[cell] if dist[cell] >= 0 else np.iinfo(np.int64).max
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < dist.shape[0] and 0 <= nc < dist.shape[1] and 0 <= dist[nr, nc] < best_d:
                best, best_d = (nr, nc), dist[nr, nc]
        return best


class WaypointExpert:
    """Scripted expert: BFS waypoints tracked by a velocity controller.

    The target blends the next waypoint with the one after it,
    ``(1 − corner_cut)·w₁ + corner_cut·w₂``; the controller commands
    a = clip(k_v (v_des − v)) with v_des of speed v_max toward the target, slowing within
    ``slow_radius`` of it. The expert always reaches the goal at moderate speed, but cuts
    corners and grazes walls, which makes the cloned nominal competent but unsafe like the
    thesis's (Table 5.1); corner_cut = 0 rarely comes within ε_coll.
    """

    def __init__(self, planner: MazePlanner, max_speed: float = 1.5, gain: float = 2.0,
                 corner_cut: float = 0.15, slow_radius: float = 0.5) -> None:
        self.planner, self.max_speed, self.gain = planner, max_speed, gain
        self.corner_cut, self.slow_radius = corner_cut, slow_radius

    def reset(self) -> None:
        """Stateless; present for the policy protocol."""

    def target(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        near = self.planner.waypoint(position, goal, 1)
        if self.corner_cut == 0.0:
            return near
        far = self.planner.waypoint(position, goal, 2)
        return (1.0 - self.corner_cut) * near + self.corner_cut * far

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        state = obs["observation"]
        error = self.target(state[:2], obs["desired_goal"]) - state[:2]
        distance = float(np.linalg.norm(error)) + 1e-9
        desired = self.max_speed * error / distance * min(1.0, distance / self.slow_radius)
        action = self.gain * (desired - state[2:4])
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class PointMazeTask(Task):
    """PointMaze Medium (uniform resets, 600 steps) or Large (stratified resets, 900 steps).

    ε_coll = ε_unsafe = 0.12 and R = 0.5 (Table A.1, ℓ_scale = 1). Success ends the
    episode (``continuing_task=False``); collisions do not (Sec. 3.3.1).
    """

    feature_names = ("away_x", "away_y", "velocity_x", "velocity_y", "approach_speed",
                     "goal_distance", "clearance_norm")
    thresholds = SafetyThresholds(collision=0.12, unsafe=0.12, active_range=0.5)
    action_dim = 2
    """Force on the ball, [-1, 1]²."""
    reset_strata = (0.3, 0.4, 0.3)
    """Large-maze reset strategy: near/medium/far start–goal path-length terciles, 3:4:3."""
    control_dt = CONTROL_DT
    """One env step, 0.01 s (timestep 0.01 × frame_skip 1); velocities are in units/s."""
    obstacle_lookahead = 0.2
    """τ of the guard's imminent-obstacle view, 0.2 s: a slide along one wall into the next
    is seen that early (chosen on the selection pool,
    ``docs/robustness.md#imminent-obstacle``; the ``_nearest`` rows read the nearest wall)."""
    corner_clearance = 0.45
    """The imminent view reads a corner as one obstacle once the wall ahead is within 0.45
    (chosen on the selection pool, ``docs/robustness.md#corner-view``; the ``_corner0`` rows
    deploy without it)."""

    def __init__(self, size: Literal["medium", "large"]) -> None:
        if size not in _ENV_IDS:
            raise ValueError(f"PointMaze size must be 'medium' or 'large', got {size!r}")
        self.size = size
        self.name = f"pointmaze-{size}"
        self.env_id = _ENV_IDS[size]
        self.max_episode_steps = _EPISODE_STEPS[size]
        self.stratified = size == "large"

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return {"continuing_task": False, "max_episode_steps": self.max_episode_steps}

    def make_env(self) -> gym.Env:
        _ensure_registered()
        env = gym.make(self.env_id, **self.env_kwargs)
        base = env.unwrapped
        base._guardrl_walls = WallBoxes.from_model(base.model)  # type: ignore[attr-defined]
        base._guardrl_planner = MazePlanner(base.maze)  # type: ignore[attr-defined]
        return env

    @staticmethod
    def walls(env: gym.Env) -> WallBoxes:
        walls: WallBoxes = env.unwrapped._guardrl_walls  # type: ignore[attr-defined]
        return walls

    @staticmethod
    def planner(env: gym.Env) -> MazePlanner:
        planner: MazePlanner = env.unwrapped._guardrl_planner  # type: ignore[attr-defined]
        return planner

    def reset(self, env: gym.Env, seed: int) -> tuple[Any, dict[str, Any]]:
        if not self.stratified:
            return env.reset(seed=seed)
        reset_cell, goal_cell = self._stratified_cells(self.planner(env), seed)
        options = {"reset_cell": np.array(reset_cell), "goal_cell": np.array(goal_cell)}
        return env.reset(seed=seed, options=options)

    def _stratified_cells(self, planner: MazePlanner, seed: int) -> tuple[Cell, Cell]:
        """Pick a start/goal cell pair: stratum by path-length tercile, then uniform in it."""
        pairs: list[tuple[Cell, Cell, int]] = []
        for goal in planner.free_cells:
            dist = planner.distances(goal)
            pairs.extend((start, goal, int(dist[start])) for start in planner.free_cells
                         if start != goal and dist[start] > 0)
        lengths = np.array([p[2] for p in pairs])
        cuts = np.quantile(lengths, [1 / 3, 2 / 3])
        stratum_of = np.digitize(lengths, cuts, right=True)
        rng = np.random.default_rng([seed, 0x5EED])
        stratum = int(rng.choice(3, p=self.reset_strata))
        members = np.flatnonzero(stratum_of == stratum)
        start, goal, _ = pairs[int(rng.choice(members))]
        return start, goal

    @staticmethod
    def _unpack(obs: Any) -> tuple[np.ndarray, np.ndarray]:
        """(state [x, y, vx, vy], goal [x, y]) of a PointMaze dict observation, validated."""
        if not isinstance(obs, dict) or "observation" not in obs or "desired_goal" not in obs:
            raise InvalidInputError(
                "PointMaze observation: expected a dict with 'observation' and 'desired_goal', "
                f"got {type(obs).__name__}"
            )
        state = np.asarray(obs["observation"], dtype=np.float64)
        goal = np.asarray(obs["desired_goal"], dtype=np.float64)
        check_finite("PointMaze observation['observation']", state, (4,))
        check_finite("PointMaze observation['desired_goal']", goal, (2,))
        return state, goal

    def geometry(self, env: gym.Env, obs: Any, action: np.ndarray | None = None) -> Geometry:
        state, goal = self._unpack(obs)
        position, velocity = state[:2], state[2:4]
        walls = self.walls(env)
        distance, away, box = walls.nearest_box(position)
        goal_distance = float(np.linalg.norm(goal - position))
        ahead = None
        hit = walls.first_hit(position, velocity, BALL_RADIUS)
        if hit is not None and hit[2] != box:  # another box than the nearest
            ahead = Ahead(clearance=hit[0] - BALL_RADIUS, away=hit[1],
                          approach_speed=float(-velocity @ hit[1]))
        return Geometry(
            clearance=distance - BALL_RADIUS,
            away=away,
            velocity=velocity.copy(),
            approach_speed=float(-velocity @ away),
            goal_distance=goal_distance,
            ahead=ahead,
        )

    def predict_motion(self, velocity: np.ndarray, actions: np.ndarray,
                       before: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ball's point-mass dynamics away from walls (the base class's contract: Δx over
        the n actions (n, 2) and the velocity v' after the last; n = 0 gives (0, v); the
        measured velocity is the full state, so ``before`` is not needed).

        Per env step, as ``PointEnv.step`` and MuJoCo's Euler integrator do it: the velocity
        is clipped to ±:data:`POINT_VELOCITY_LIMIT` and the action to [-1, 1], then
        v' = A·v + B·a and Δx = C·v + D·a (:data:`POINT_FRAME_SKIP` substeps of implicit-damping
        semi-implicit Euler in closed form; with frame_skip = 1, v' = α·v + β·a and Δx = Δt·v').
        Wall contacts are not modelled: near a wall the true motion is the model's, stopped.
        Plain Python floats: no array allocated beyond the two (2,) outputs."""
        actions = np.asarray(actions, dtype=np.float64)
        velocity = np.asarray(velocity, dtype=np.float64)
        if len(actions) == 0:
            return np.zeros_like(velocity), velocity.copy()
        if actions.ndim != 2 or actions.shape[1] != 2 or velocity.shape != (2,):
            raise ValueError(
                f"predict_motion: expected velocity (2,) and actions (n, 2), got "
                f"{velocity.shape} and {actions.shape}"
            )
        limit = POINT_VELOCITY_LIMIT
        vx, vy = float(velocity[0]), float(velocity[1])
        dx = dy = 0.0
        for ax, ay in actions.tolist():
            vx = min(max(vx, -limit), limit)
            vy = min(max(vy, -limit), limit)
            ax = min(max(ax, -1.0), 1.0)
            ay = min(max(ay, -1.0), 1.0)
            dx += _STEP_DISP_VELOCITY * vx + _STEP_DISP_FORCE * ax
            dy += _STEP_DISP_VELOCITY * vy + _STEP_DISP_FORCE * ay
            vx = _STEP_VELOCITY * vx + _STEP_FORCE * ax
            vy = _STEP_VELOCITY * vy + _STEP_FORCE * ay
        return np.array([dx, dy]), np.array([vx, vy])

    def features(self, geometry: Geometry) -> np.ndarray:
        """φ(s); d_wall,norm = min(d_obs / R, 1): the clearance in units of the active range,
        saturated where walls no longer matter."""
        return np.array(
            [geometry.away[0], geometry.away[1], geometry.velocity[0], geometry.velocity[1],
             geometry.approach_speed, geometry.goal_distance,
             min(geometry.clearance / self.thresholds.active_range, 1.0)],
            dtype=np.float32,
        )

    def position(self, obs: Any) -> np.ndarray:
        return self._unpack(obs)[0][:2].copy()

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info.get("success", False))

    def expert(self, env: gym.Env) -> WaypointExpert:
        return WaypointExpert(self.planner(env))

    def policy_observation(self, env: gym.Env, obs: Any) -> np.ndarray:
        """What the nominal actor sees: [x, y, vx, vy, w₁ − p, w₂ − p, goal − p] (10-D).

        w₁, w₂ are the next two BFS waypoints, so the learned actor only has to imitate
        the expert's tracking behaviour, not rediscover the maze's topology.
        """
        state, goal = self._unpack(obs)
        planner, position = self.planner(env), state[:2]
        near = planner.waypoint(position, goal, 1)
        far = planner.waypoint(position, goal, 2)
        return np.concatenate([state, near - position, far - position, goal - position]).astype(
            np.float32
        )
