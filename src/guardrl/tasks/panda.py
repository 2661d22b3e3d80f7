"""Panda reach-obstacle on PyBullet (panda-gym's robot and simulation), Appendix A.2 / Table A.2.

The env, :class:`PandaReachObstacleEnv` (gymnasium id :data:`ENV_ID`), is an A→B two-stage
reach: the end effector first reaches goal A, then goal B, each within 0.05 m; success
(reaching B) ends the episode, 200 steps at most. Actions are end-effector displacements
in [−0.01, 0.01]³ m per step; the env divides them by panda-gym's 0.05 m action scale
before handing them to :class:`panda_gym.envs.robots.panda.Panda`. Two fixed, physical
plates (depth 0.12 m along x, thickness 0.02 m along y, height 0.40 m, standing on the
table) form a 0.28 m passage between A and B whose axis points radially away from the
robot's base; B lies on the passage's lane and A up to :data:`PASSAGE_OFFSET` across it,
so a straight A→B reach often enters the passage within ε_coll of a plate, while the
scripted expert (which first moves onto the lane) rarely does.

The env's observation is the 15-D flat vector of Table A.2,
``[p_ee, v_ee, goal, goal − p_ee, passage − p_ee]`` (positions in m, velocity in m/s, goal
the current stage's goal, passage the passage centre). :class:`GoalDictObservation` turns
it into the goal-conditioned dictionary SB3's HER needs (a 9-D ``observation``
``[p_ee, v_ee, passage − p_ee]`` plus ``achieved_goal`` = p_ee and ``desired_goal``), and
:func:`goal_dict` does the same for one flat observation, so the nominal trained on the
dictionary runs on the flat observation.

The hand is yawed by 90° (fingers along the passage) so its 0.07 m side faces the plates;
the forearm (~0.16 m across) then limits the clearance in the centre of the passage to
about 0.05 m per side, and a straight reach offset by more than ~3 cm from the centre
comes within ε_coll of a plate.

Geometry (Sec. 4.2, Appendix A.2): PyBullet closest-point queries between the distal and
gripper links (:data:`SAFETY_LINKS`) and both plates; d_obs is the minimum signed distance
(negative in penetration), ĝ the contact normal on the plate (pointing from the plate to
the robot), v the end-effector velocity, v_app = vᵀ(−ĝ). The feature vector is
φ(s) = [ĝx, ĝy, ĝz, vx, vy, vz, v_app, d_min,norm, d_goal,norm] with
d_min,norm = min(d_obs / d_safe, 1) and d_goal,norm = d_goal / :data:`GOAL_DISTANCE_SCALE`.
ε_coll = 0.02 m; d_safe = 0.08 m is the active range R of c_pot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from guardrl.errors import InvalidInputError
from guardrl.io import check_finite
from guardrl.tasks.base import Geometry, SafetyThresholds, Task

ENV_ID = "guardrl/PandaReachObstacle-v0"
"""The gymnasium id of :class:`PandaReachObstacleEnv` (registered on import)."""

ACTION_LIMIT = 0.01
"""Largest end-effector displacement per step and axis, in m (Table A.2)."""
CONTROL_DT = 0.04
"""Seconds per env step: panda-gym's PyBullet timestep 0.002 s × 20 substeps."""
PANDA_GYM_ACTION_SCALE = 0.05
"""panda-gym multiplies its [-1, 1] ee action by this many metres."""
MAX_EPISODE_STEPS = 200
SUCCESS_DISTANCE = 0.05
"""A stage is done when the end effector is within this distance of its goal (Table A.2)."""
PLATE_HALF_EXTENTS = np.array([0.06, 0.01, 0.20])
"""Half of (depth along x, thickness along y, height) = (0.12, 0.02, 0.40) m (Table A.2)."""
PASSAGE_GAP = 0.28
"""Free width between the two plates' inner faces, in m (Table A.2)."""
PASSAGE_OFFSET = 0.15
"""Largest lateral offset of goal A from the passage's lane, in m."""
PASSAGE_LANE = -0.03
"""Lateral position (along w) of the end effector that centres the arm in the passage: the
forearm's elbow housing bulges ~0.125 m to the +w side and ~0.07 m to the −w side."""
COLLISION_DISTANCE = 0.02
"""ε_coll (Table A.2)."""
UNSAFE_DISTANCE = 0.04
"""ε_unsafe, the warning band of the anticipatory risk c_risk (Eq. 4.4); Table A.2 gives
none. 2 cm beyond ε_coll, like Meta-World's calibrated 0.027 → 0.047 m (Table A.3): with
ε_unsafe = ε_coll, c_risk (the discounted share of states within ε_unsafe among the next
H, and so Q̂_S and trigger C2) counts only upcoming contacts. Chosen after the variant
runs described in the README's Panda section."""
SAFE_DISTANCE = 0.08
"""d_safe (Table A.2): the soft-safety distance, used as the active range R of c_pot."""
GOAL_DISTANCE_SCALE = 0.4
"""d_goal,norm = d_goal / this (the A→B distance is about 0.4 m)."""
SAFETY_LINKS = (4, 5, 6, 8, 9, 10)
"""Panda links queried for clearance (PyBullet link indices): the distal links 4, 5, 6
(URDF ``panda_link5`` the forearm, ``panda_link6``, ``panda_link7`` the wrist) and the
gripper: 8 (hand), 9, 10 (fingers). The forearm is the widest (about ±0.09 m across the
passage), so it limits the clearance in the passage's centre to about 0.05 m."""
QUERY_RANGE = 0.5
"""Closest-point search radius, in m; farther plates report this clearance."""
BASE_POSITION = np.array([-0.6, 0.0, 0.0])
"""The robot's base, as in panda-gym's own tasks."""
START_EE = np.array([-0.24, 0.0, 0.45])
"""Where the end effector starts every episode: above the plates' tops (0.40 m)."""
HAND_YAW = np.pi / 2
"""The hand's yaw about the vertical, applied to panda-gym's pointing-down orientation."""


def _yawed_down_orientation(yaw: float) -> np.ndarray:
    """Quaternion (x, y, z, w) of panda-gym's pointing-down hand turned by ``yaw`` about z."""
    # panda-gym's orientation is (1, 0, 0, 0): 180° about x. Yaw first about the world z.
    half = yaw / 2.0
    qz = np.array([0.0, 0.0, np.sin(half), np.cos(half)])
    qx = np.array([1.0, 0.0, 0.0, 0.0])
    x1, y1, z1, w1 = qz
    x2, y2, z2, w2 = qx
    return np.array([
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ])


def _make_robot(sim: Any) -> Any:
    from panda_gym.envs.robots.panda import Panda

    class YawedPanda(Panda):
        """panda-gym's Panda with the hand yawed by :data:`HAND_YAW` in its IK target."""

        orientation = _yawed_down_orientation(HAND_YAW)

        def ee_displacement_to_target_arm_angles(self, ee_displacement: np.ndarray,
                                                 ) -> np.ndarray:
            target = self.get_ee_position() + ee_displacement[:3] * PANDA_GYM_ACTION_SCALE
            target[2] = max(0.0, float(target[2]))
            angles = self.inverse_kinematics(link=self.ee_link, position=target,
                                             orientation=self.orientation)
            return np.asarray(angles[:7])

    return YawedPanda(sim, block_gripper=True, base_position=BASE_POSITION, control_type="ee")


@dataclass(frozen=True)
class Layout:
    """One episode's goals and passage. The passage's axis points radially away from the
    robot's base, so the forearm runs along the plates rather than across them."""

    goal_a: np.ndarray
    goal_b: np.ndarray
    passage: np.ndarray
    """Centre of the passage (x, y) at the plates' mid-height."""

    @property
    def axis(self) -> np.ndarray:
        """u: unit vector along the passage (horizontal, away from the base)."""
        return passage_axis(self.passage)

    @property
    def lateral(self) -> np.ndarray:
        """w: unit vector across the passage (u turned by +90° about z)."""
        u = self.axis
        return np.array([-u[1], u[0], 0.0])

    @property
    def yaw(self) -> float:
        """The plates' yaw about z (their depth runs along u)."""
        u = self.axis
        return float(np.arctan2(u[1], u[0]))

    @property
    def plate_centres(self) -> tuple[np.ndarray, np.ndarray]:
        offset = (PASSAGE_GAP / 2 + PLATE_HALF_EXTENTS[1]) * self.lateral
        return self.passage - offset, self.passage + offset


def passage_axis(passage: np.ndarray) -> np.ndarray:
    """The unit vector from the robot's base toward ``passage``, in the horizontal plane."""
    direction = np.array([passage[0] - BASE_POSITION[0], passage[1] - BASE_POSITION[1], 0.0])
    return direction / np.linalg.norm(direction)


def sample_layout(rng: np.random.Generator) -> Layout:
    """The passage centre m (x ∈ [−0.06, −0.01], y ∈ [−0.10, 0.10]) with u the radial
    direction from the base through it and w across; B = m + U(0.20, 0.21)·u on the lane
    (:data:`PASSAGE_LANE` ± 1 cm across), A = m − U(0.20, 0.22)·u offset from the lane by
    U(−0.15, 0.15) across; heights U(0.12, 0.22), B's ±4 cm from A's. The straight A→B reach
    thus enters the passage off its lane, close to one plate.

    A and B stand about 0.21 m before and after the plates' centre, so the hand (which
    reaches 0.12 m ahead of the end effector) is clear of the plates at either goal."""
    m = np.array([rng.uniform(-0.06, -0.01), rng.uniform(-0.10, 0.10), 0.0])
    u = passage_axis(m)
    w = np.array([-u[1], u[0], 0.0])
    height = rng.uniform(0.12, 0.22)
    offset = PASSAGE_LANE + rng.uniform(-PASSAGE_OFFSET, PASSAGE_OFFSET)
    goal_a = m - rng.uniform(0.20, 0.22) * u + offset * w
    goal_a[2] = height
    goal_b = m + rng.uniform(0.20, 0.21) * u + (PASSAGE_LANE + rng.uniform(-0.01, 0.01)) * w
    goal_b[2] = height + rng.uniform(-0.04, 0.04)
    passage = m.copy()
    passage[2] = PLATE_HALF_EXTENTS[2]
    return Layout(goal_a=goal_a, goal_b=goal_b, passage=passage)


class PandaReachObstacleEnv(gym.Env):
    """A→B reach past two plates with the Franka Panda in PyBullet (Table A.2).

    ``info`` carries ``is_success`` (B reached), ``stage`` (0: going to A, 1: to B) and
    ``reached_a``. :meth:`compute_reward` is the sparse goal reward −[d > 0.05] that HER
    relabels. :meth:`save_state` / :meth:`restore_state` snapshot the simulation and the
    episode's stage and layout.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, render_mode: str | None = None) -> None:
        from panda_gym.pybullet import PyBullet

        self.sim = PyBullet(render_mode="rgb_array", renderer="Tiny")
        self.render_mode = render_mode
        self.robot = _make_robot(self.sim)
        self.client = self.sim.physics_client
        self.robot_id = self.sim._bodies_idx["panda"]
        with self.sim.no_rendering():
            self.sim.create_plane(z_offset=-0.4)
            self.sim.create_table(length=1.1, width=0.9, height=0.4, x_offset=-0.3)
            for i in range(2):
                self.sim.create_box(body_name=f"plate{i}", half_extents=PLATE_HALF_EXTENTS,
                                    mass=0.0, position=np.array([0.0, 0.5 * (2 * i - 1), 0.2]),
                                    rgba_color=np.array([0.8, 0.3, 0.2, 1.0]))
            for name, colour in (("goal_a", (0.1, 0.4, 0.9, 0.4)),
                                 ("goal_b", (0.1, 0.9, 0.1, 0.4))):
                self.sim.create_sphere(body_name=name, radius=0.02, mass=0.0, ghost=True,
                                       position=np.zeros(3), rgba_color=np.array(colour))
        self.plate_ids = tuple(self.sim._bodies_idx[f"plate{i}"] for i in range(2))
        self.start_joints = self._solve_start_joints()
        self.action_space = spaces.Box(-ACTION_LIMIT, ACTION_LIMIT, shape=(3,), dtype=np.float32)
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(15,), dtype=np.float32)
        self.layout = sample_layout(np.random.default_rng(0))
        self.stage = 0
        self._saved: dict[int, tuple[Layout, int]] = {}

    # -- episode ----------------------------------------------------------------------

    def _solve_start_joints(self) -> np.ndarray:
        """Joint angles putting the end effector at :data:`START_EE` with the yawed hand."""
        angles = np.array(self.robot.neutral_joint_values, dtype=np.float64)
        self.robot.set_joint_angles(angles)
        for _ in range(50):  # iterate IK from the current pose until it converges
            solution = self.robot.inverse_kinematics(self.robot.ee_link, START_EE,
                                                     self.robot.orientation)
            angles[:7] = solution[:7]
            self.robot.set_joint_angles(angles)
        return angles

    @property
    def goal(self) -> np.ndarray:
        return self.layout.goal_a if self.stage == 0 else self.layout.goal_b

    def _place(self) -> None:
        yaw = self.layout.yaw
        orientation = [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]
        for plate_id, centre in zip(self.plate_ids, self.layout.plate_centres, strict=True):
            self.client.resetBasePositionAndOrientation(plate_id, centre.tolist(), orientation)
        self.sim.set_base_pose("goal_a", self.layout.goal_a, np.array([0.0, 0.0, 0.0, 1.0]))
        self.sim.set_base_pose("goal_b", self.layout.goal_b, np.array([0.0, 0.0, 0.0, 1.0]))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed, options=options)
        self.layout = sample_layout(self.np_random)
        self.stage = 0
        self.robot.set_joint_angles(self.start_joints)
        self.robot.control_joints(self.start_joints)
        self._place()
        obs = self.flat_observation()
        return obs, {"is_success": False, "stage": 0, "reached_a": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (3,) or not np.all(np.isfinite(action)):
            raise InvalidInputError(f"PandaReachObstacle action: expected 3 finite numbers, "
                                    f"got {action!r}")
        action = np.clip(action, -ACTION_LIMIT, ACTION_LIMIT)
        self.robot.set_action(action / PANDA_GYM_ACTION_SCALE)
        self.sim.step()
        ee = self.robot.get_ee_position()
        reward = float(self.compute_reward(ee, self.goal, {}))
        reached = bool(np.linalg.norm(ee - self.goal) < SUCCESS_DISTANCE)
        success = False
        if reached and self.stage == 0:
            self.stage = 1
        elif reached:
            success = True
        obs = self.flat_observation()
        info = {"is_success": success, "stage": self.stage, "reached_a": self.stage == 1}
        return obs, reward, success, False, info

    def flat_observation(self) -> np.ndarray:
        """The 15-D observation of Table A.2: [p_ee, v_ee, goal, goal − p_ee, passage − p_ee]."""
        ee = self.robot.get_ee_position()
        velocity = self.robot.get_ee_velocity()
        goal = self.goal
        return np.concatenate([ee, velocity, goal, goal - ee, self.layout.passage - ee]
                              ).astype(np.float32)

    @staticmethod
    def compute_reward(achieved_goal: np.ndarray, desired_goal: np.ndarray,
                       info: Any) -> np.ndarray:
        """Sparse goal reward −[‖achieved − desired‖ > 0.05] (vectorised, for HER)."""
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > SUCCESS_DISTANCE).astype(np.float32)

    # -- geometry ---------------------------------------------------------------------

    def closest_points(self) -> list[tuple[int, int, float, np.ndarray, np.ndarray]]:
        """(link, plate index, signed distance, normal on the plate, point on the plate) of
        every safety-link–plate pair within :data:`QUERY_RANGE`."""
        out = []
        for link in SAFETY_LINKS:
            for index, plate_id in enumerate(self.plate_ids):
                points = self.client.getClosestPoints(bodyA=self.robot_id, bodyB=plate_id,
                                                      distance=QUERY_RANGE, linkIndexA=link)
                for p in points:
                    out.append((link, index, float(p[8]), np.asarray(p[7], dtype=np.float64),
                                np.asarray(p[6], dtype=np.float64)))
        return out

    def nearest_plate(self) -> tuple[float, np.ndarray]:
        """(d_obs, ĝ): the minimum signed link–plate distance and the plate normal there."""
        points = self.closest_points()
        if not points:  # every plate beyond the query range
            ee = self.robot.get_ee_position()
            centres = self.layout.plate_centres
            nearest = min(centres, key=lambda c: float(np.linalg.norm(ee - c)))
            away = ee - nearest
            away[2] = 0.0
            return QUERY_RANGE, away / (np.linalg.norm(away) + 1e-12)
        _, _, distance, normal, _ = min(points, key=lambda p: p[2])
        norm = float(np.linalg.norm(normal))
        away = normal / norm if norm > 1e-9 else np.array([0.0, 1.0, 0.0])
        return distance, away

    def save_state(self) -> int:
        state_id = int(self.sim.save_state())
        self._saved[state_id] = (self.layout, self.stage)
        return state_id

    def restore_state(self, state_id: int) -> None:
        self.sim.restore_state(state_id)  # bodies' poses too: the plates come back as saved
        self.layout, self.stage = self._saved[state_id]

    def remove_state(self, state_id: int) -> None:
        self._saved.pop(state_id, None)
        self.sim.remove_state(state_id)

    def render(self) -> np.ndarray | None:
        image: np.ndarray = self.sim.render(width=480, height=360,
                                            target_position=np.array([0.0, 0.0, 0.15]),
                                            distance=1.1, yaw=60.0, pitch=-35.0)
        return image

    def close(self) -> None:
        self.sim.close()


def goal_dict(flat: np.ndarray) -> dict[str, np.ndarray]:
    """The SB3 dictionary of a flat observation (Table A.2's nominal-policy observation):
    ``observation`` = [p_ee, v_ee, passage − p_ee] (9-D), ``achieved_goal`` = p_ee,
    ``desired_goal`` = the current goal. Works on one observation or a batch."""
    flat = np.asarray(flat, dtype=np.float32)
    return {"observation": np.concatenate([flat[..., 0:6], flat[..., 12:15]], axis=-1),
            "achieved_goal": flat[..., 0:3].copy(), "desired_goal": flat[..., 6:9].copy()}


class GoalDictObservation(gym.ObservationWrapper):
    """The goal-conditioned dictionary observation for SB3 + HER (see :func:`goal_dict`)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if env.observation_space.shape != (15,):
            raise TypeError(f"GoalDictObservation needs the 15-D PandaReachObstacle "
                            f"observation, got {env.observation_space}")
        box = lambda n: spaces.Box(-10.0, 10.0, shape=(n,), dtype=np.float32)  # noqa: E731
        self.observation_space = spaces.Dict({"observation": box(9), "achieved_goal": box(3),
                                              "desired_goal": box(3)})

    def observation(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        return goal_dict(observation)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray,
                       info: Any) -> np.ndarray:
        return PandaReachObstacleEnv.compute_reward(achieved_goal, desired_goal, info)


def register_env() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="guardrl.tasks.panda:PandaReachObstacleEnv",
                     max_episode_steps=MAX_EPISODE_STEPS)


register_env()


class PassageExpert:
    """Scripted expert: to A; then to the passage entrance, through the passage centre, to B.

    Moves at full speed (:data:`ACTION_LIMIT` per axis, direction-preserving) toward the
    current waypoint, proportionally slower within ``slow_radius``. It never comes near a
    plate when the passage is centred; it is the 'task' behaviour of data collection.
    """

    def __init__(self, slow_radius: float = 0.03, margin: float = 0.10) -> None:
        self.slow_radius, self.margin = slow_radius, margin

    def reset(self) -> None:
        """Stateless; present for the policy protocol."""

    def waypoint(self, flat: np.ndarray) -> np.ndarray:
        ee, goal, passage = flat[0:3], flat[6:9], flat[0:3] + flat[12:15]
        u = passage_axis(passage)
        w = np.array([-u[1], u[0], 0.0])
        along, lateral = float((ee - passage) @ u), float((ee - passage) @ w)
        if float((goal - passage) @ u) < 0.0 or along > PLATE_HALF_EXTENTS[0]:
            return goal  # stage A (A lies before the passage), or past the plates
        lane = passage + PASSAGE_LANE * w
        entrance = lane - (PLATE_HALF_EXTENTS[0] + self.margin / 2) * u
        exit_ = lane + (PLATE_HALF_EXTENTS[0] + 0.02) * u
        entrance[2] = exit_[2] = float(np.clip(ee[2], 0.08, 0.30))
        if along < -(PLATE_HALF_EXTENTS[0] + self.margin / 2) - 0.005 or (
                along < 0.0 and abs(lateral - PASSAGE_LANE) > 0.01):
            return entrance
        return exit_

    def __call__(self, obs: Any) -> np.ndarray:
        flat = np.asarray(obs, dtype=np.float64)
        error = self.waypoint(flat) - flat[0:3]
        size = float(np.max(np.abs(error))) + 1e-12
        speed = ACTION_LIMIT * min(1.0, float(np.linalg.norm(error)) / self.slow_radius)
        return (error / size * speed).astype(np.float32)


class PandaReachObstacleTask(Task):
    """Panda reach-obstacle (Table A.2): ε_coll 0.02 m, ε_unsafe 0.04 m, R = d_safe = 0.08 m.

    Resets draw a fresh layout (goals A, B and the passage offset) from the episode seed.
    """

    name = "panda-reach-obstacle"
    env_id = ENV_ID
    feature_names = ("away_x", "away_y", "away_z", "velocity_x", "velocity_y", "velocity_z",
                     "approach_speed", "clearance_norm", "goal_distance_norm")
    thresholds = SafetyThresholds(collision=COLLISION_DISTANCE, unsafe=UNSAFE_DISTANCE,
                                  active_range=SAFE_DISTANCE)
    max_episode_steps = MAX_EPISODE_STEPS
    action_dim = 3
    """End-effector displacement (gripper blocked)."""
    control_dt = CONTROL_DT
    motion_gain = 0.73
    """The IK controller realises about 73% of a commanded displacement within the step and
    nothing carries over (least squares on the simulator, ``tests/test_sensing.py``)."""
    sensing_gain = 0.2
    """Chosen on the selection pool (``scripts/sensing_select.py``)."""
    observation_dim = 15
    """Size of the flat observation the nominal and the adapter read."""
    plate_half_extents = PLATE_HALF_EXTENTS

    @staticmethod
    def layout_of(seed: int) -> Layout:
        """The goals and passage ``reset(env, seed)`` draws (for figures)."""
        rng, _ = gym.utils.seeding.np_random(seed)
        return sample_layout(rng)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return {"max_episode_steps": self.max_episode_steps}

    def make_env(self) -> gym.Env:
        register_env()
        return gym.make(self.env_id, **self.env_kwargs)

    def make_goal_env(self) -> gym.Env:
        """The env with the goal-conditioned dictionary observation SB3's HER trains on."""
        return GoalDictObservation(self.make_env())

    @staticmethod
    def goal_dict(flat: np.ndarray) -> dict[str, np.ndarray]:
        """The SB3 dictionary of a flat observation (see :func:`goal_dict`)."""
        return goal_dict(flat)

    def reset(self, env: gym.Env, seed: int) -> tuple[Any, dict[str, Any]]:
        return env.reset(seed=seed)

    @staticmethod
    def _flat(obs: Any) -> np.ndarray:
        flat = np.asarray(obs, dtype=np.float64)
        if flat.shape != (15,):
            raise InvalidInputError(f"PandaReachObstacle observation: expected the 15-D flat "
                                    f"vector, got shape {flat.shape}")
        check_finite("PandaReachObstacle observation", flat, (15,))
        return flat

    def geometry(self, env: gym.Env, obs: Any,
                 action: np.ndarray | None = None) -> Geometry:
        flat = self._flat(obs)
        clearance, away = self.sim(env).nearest_plate()
        velocity = flat[3:6].copy()
        return Geometry(clearance=clearance, away=away, velocity=velocity,
                        approach_speed=float(-velocity @ away),
                        goal_distance=float(np.linalg.norm(flat[9:12])))

    def commanded_velocity(self, nominal_action: np.ndarray) -> np.ndarray | None:
        """An action is an end-effector displacement over one control step: v = a / Δt
        (m/s), the units of the observed ee velocity. The gate's v_app is then the larger of
        the motion-derived one and −ĝᵀa_nom / Δt (:meth:`Task.gate_approach`)."""
        if nominal_action.shape[-1:] != (3,):
            return None
        return np.asarray(nominal_action, dtype=np.float64) / CONTROL_DT

    def features(self, geometry: Geometry) -> np.ndarray:
        """φ(s) of Appendix A.2 (9-D)."""
        g, v = geometry.away, geometry.velocity
        return np.array([g[0], g[1], g[2], v[0], v[1], v[2], geometry.approach_speed,
                         min(geometry.clearance / SAFE_DISTANCE, 1.0),
                         geometry.goal_distance / GOAL_DISTANCE_SCALE], dtype=np.float32)

    @staticmethod
    def sim(env: gym.Env) -> PandaReachObstacleEnv:
        base = env.unwrapped
        if not isinstance(base, PandaReachObstacleEnv):
            raise InvalidInputError(f"expected a PandaReachObstacle env, got {type(base).__name__}")
        return base

    def position(self, obs: Any) -> np.ndarray:
        return self._flat(obs)[0:3].copy()

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info.get("is_success", False))

    def expert(self, env: gym.Env) -> PassageExpert:
        return PassageExpert()
