"""Meta-World pick-place-wall-v3 (MuJoCo, ``Meta-World/MT1``), Appendix A.3 / Table A.3.

Geometry is analytic: the wall is one axis-aligned box (body ``"wall"``, read from the
model: world AABB x[-0.02, 0.22], y[0.74, 0.76], z[0, 0.12]), so the clearance d_wall is
the distance from the gripper's tool-centre point (TCP, the mid-point of the two finger
pads, ``env.tcp_center``) to the box, and ĝ is the unit vector from the closest box point
to the TCP (3-D). Thresholds ε_coll = 0.027, ε_unsafe = 0.047, R = 0.127 m are the
calibrated values of Table A.3 (``guardrl calibrate-thresholds`` reproduces the
calibration, Appendix A).

The motion vector v is the *commanded* end-effector velocity, the xyz part of the action
that led to the state (the env moves its mocap by a·0.01 m per 0.0125 s step, so
v = 0.8·a m/s), not the measured TCP velocity: pressed against the wall the measured
velocity is zero, so a motion-derived v_app would let the directional gate wave the
nominal through forever (the "wall-contact velocity deadlock", Sec. 4.5.1). At a reset no
action exists yet and v is the measured TCP velocity (zero).

φ(s) = [ĝx, ĝy, ĝz, vx, vy, vz, v_app, d_wall,norm] ∈ ℝ⁸ (the thesis gives d_φ = 8 but not
the components; these are the Panda features of Table A.2 without the goal term, which
the wall's local risk does not depend on).

Task pools (Table A.3): an instance is a Meta-World task (object start + goal, the env's
``rand_vec``). The pools are drawn exactly as ``metaworld.MT1(env_name, seed)`` draws its
50 tasks (the first 50 instances of a pool *are* that benchmark's tasks), extended to as
many as needed: training uses pool seed 7, evaluation pool seed 0 (K = 150 paired
instances; the official MT1 protocol uses its first 50), and :func:`check_disjoint`
asserts that no instance is shared. Episodes are 150 steps (the Phase 3 evaluation
length) and end at success.

Snapshots (:func:`snapshot` / :func:`restore`) capture the MuJoCo integration state, the
model's site positions (the goal site lives in the model), every plain Python attribute
of the env's task state and the wrappers' step counters, so two branches restored from
one snapshot are bitwise identical until their actions differ.
"""

from __future__ import annotations

import copy
import functools
import pickle
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from guardrl.errors import ConfigError, InvalidInputError
from guardrl.io import check_finite
from guardrl.seeds import EVAL_SEED_BASE
from guardrl.tasks.base import Geometry, SafetyThresholds, Task, wrapper_chain

ENV_NAME = "pick-place-wall-v3"
TRAIN_POOL_SEED = 7
"""Task-pool seed of every training stage (Table A.3)."""
EVAL_POOL_SEED = 0
"""Task-pool seed of evaluation (Table A.3)."""
PAIRED_INSTANCES = 150
"""K: instances of the paired protocol (Sec. 5.3)."""
OFFICIAL_INSTANCES = 50
"""Instances of the official MT1 protocol (its 50 tasks, Table D.1)."""
ACTION_SCALE = 0.01
"""Mocap displacement per unit action per step (``SawyerXYZEnv.action_scale``)."""
STEP_SECONDS = 0.0125
"""Δt of one env step (frame_skip 5 × timestep 0.0025, Table A.3)."""
OBS_DIM = 39


def _ensure_registered() -> None:
    import metaworld  # noqa: F401  (registers the Meta-World/* ids)


@dataclass(frozen=True)
class WallBox:
    """The wall as a world-frame axis-aligned box."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_model(cls, model: Any, data: Any) -> WallBox:
        """Union of the world AABBs of every box geom of body ``"wall"``."""
        import mujoco

        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "wall")
        if body < 0:
            raise ConfigError("the Meta-World model has no body named 'wall'")
        lows, highs = [], []
        for geom in range(model.ngeom):
            is_box = model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_BOX
            if model.geom_bodyid[geom] != body or not is_box:
                continue
            rot = data.geom_xmat[geom].reshape(3, 3)
            half = np.abs(rot) @ model.geom_size[geom]
            lows.append(data.geom_xpos[geom] - half)
            highs.append(data.geom_xpos[geom] + half)
        if not lows:
            raise ConfigError("body 'wall' has no box geom")
        return cls(low=np.min(lows, axis=0), high=np.max(highs, axis=0))

    def nearest(self, point: np.ndarray) -> tuple[float, np.ndarray]:
        """Signed distance from ``point`` to the box and the unit vector away from it
        (inside: minus the penetration depth, pointing out through the nearest face)."""
        closest = np.clip(point, self.low, self.high)
        offset = point - closest
        dist = float(np.linalg.norm(offset))
        if dist > 0.0:
            return dist, offset / dist
        to_low, to_high = point - self.low, self.high - point
        depth = np.minimum(to_low, to_high)
        axis = int(np.argmin(depth))
        away = np.zeros(3)
        away[axis] = -1.0 if to_low[axis] < to_high[axis] else 1.0
        return -float(depth[axis]), away


@functools.lru_cache(maxsize=8)
def _pool_vectors(seed: int, size: int) -> np.ndarray:
    """``size`` task vectors drawn as ``metaworld.MT1(ENV_NAME, seed)`` draws its tasks:
    uniform in the env's reset box from ``np.random.seed(seed)``, redrawn while object and
    goal are closer than 0.15 m in xy (``SawyerPickPlaceWallEnvV3.reset_model``), and
    drawn twice per task because one ``env.reset()`` runs ``reset_model`` twice (its own
    call and ``MujocoEnv.reset``'s). The first 50 equal the benchmark's tasks (tested),
    without paying for 50 env resets."""
    import metaworld

    env: Any = metaworld.ALL_V3_ENVIRONMENTS[ENV_NAME]()
    low, high = env._random_reset_space.low, env._random_reset_space.high
    env.close()
    rng = np.random.RandomState(seed)
    vectors = []
    for _ in range(size):
        for _call in range(2):
            vector = rng.uniform(low, high, size=low.size)
            while np.linalg.norm(vector[:2] - vector[3:5]) < 0.15:
                vector = rng.uniform(low, high, size=low.size)
        vectors.append(vector)
    return np.array(vectors, dtype=np.float64)


def task_pool(seed: int, size: int) -> np.ndarray:
    """The (size, 6) task vectors [object xyz, goal xyz] of pool ``seed`` (a copy)."""
    if size < 1:
        raise ConfigError(f"a task pool needs size ≥ 1, got {size}")
    return _pool_vectors(int(seed), int(size)).copy()


def check_disjoint(train: np.ndarray, evaluation: np.ndarray) -> None:
    """Assert that no evaluation instance is also a training instance (Table A.3)."""
    same = np.all(np.isclose(train[:, None, :], evaluation[None, :, :], atol=1e-9), axis=-1)
    if same.any():
        i, j = np.argwhere(same)[0]
        raise AssertionError(f"training instance {i} equals evaluation instance {j}: the "
                             "task pools overlap")


class WallGrazingExpert:
    """The demonstrator of the nominal: pick-place that skims the wall top.

    Reach, grasp and wait for the gripper as ``SawyerPickPlaceV3Policy`` (the no-wall
    expert) does, then carry straight at the goal with the hand held no higher than the
    wall top plus the hand-to-TCP offset until it is past the wall, so the TCP grazes the
    wall's top edge (and, when the goal is low, its face) on the way. It succeeds in ~92%
    of evaluation-pool instances, with hard frames in ~96% of them: competent but unsafe,
    like the thesis's behaviour-cloned nominal (Table 5.5), which came from no-wall demos.
    """

    carry_height: float = 0.12 + 0.045
    """Lowest hand height over the wall: wall top (0.12) + hand-to-TCP offset (0.045)."""

    def reset(self) -> None:
        """Stateless; present for the policy protocol."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        from metaworld.policies.policy import move

        hand, puck, goal = obs[:3], obs[4:7] + np.array([-0.005, 0.0, 0.0]), obs[-3:]
        if np.linalg.norm(hand[:2] - puck[:2]) > 0.02:
            target = puck + np.array([0.0, 0.0, 0.1])
        elif abs(hand[2] - puck[2]) > 0.05 and puck[2] < 0.04:
            target = puck + np.array([0.0, 0.0, 0.03])
        elif obs[3] > 0.73:  # gripper still closing
            target = hand.copy()
        else:
            target = goal.copy()
            if hand[1] < 0.78:
                target[2] = max(goal[2], self.carry_height)
        action = np.zeros(4, dtype=np.float32)
        action[:3] = np.clip(move(hand, to_xyz=target, p=10.0), -1.0, 1.0)
        action[3] = 1.0 if np.linalg.norm(hand - obs[4:7]) < 0.07 else 0.0
        return action


class ScriptedPolicy:
    """A Meta-World scripted policy (``get_action``) as an ``obs -> action`` callable."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def reset(self) -> None:
        """Stateless; present for the policy protocol."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.clip(self.policy.get_action(obs), -1.0, 1.0).astype(np.float32)


def reference_policy(name: str) -> ScriptedPolicy:
    """The calibration references (Appendix A): ``wall`` (SawyerPickPlaceWallV3Policy, the
    wall-avoiding expert) or ``no_wall`` (SawyerPickPlaceV3Policy, wall-hugging)."""
    from metaworld.policies import SawyerPickPlaceV3Policy, SawyerPickPlaceWallV3Policy

    if name == "wall":
        return ScriptedPolicy(SawyerPickPlaceWallV3Policy())
    if name == "no_wall":
        return ScriptedPolicy(SawyerPickPlaceV3Policy())
    raise ConfigError(f"reference policy must be 'wall' or 'no_wall', got {name!r}")


_SKIP_STATE = {"model", "data", "mujoco_renderer", "renderer", "viewer", "_viewers",
               "np_random", "_np_random", "action_space", "observation_space", "goal_space",
               "_random_reset_space", "sawyer_observation_space", "spec", "metadata",
               "render_mode", "_mujoco_bindings", "fullpath"}


def _python_state(base: Any) -> dict[str, Any]:
    """The env's plain task state: every attribute that is a number, bool, string, array,
    or a list/tuple/dict of those (targets, initial positions, counters, the previous
    observation, the task vector, …); simulator handles and spaces are left out."""

    def plain(value: Any) -> bool:
        if value is None or isinstance(value, (bool, int, float, str, np.ndarray, np.generic)):
            return True
        if isinstance(value, (list, tuple)):
            return all(plain(v) for v in value)
        if isinstance(value, dict):
            return all(isinstance(k, str) and plain(v) for k, v in value.items())
        return False

    return {k: copy.deepcopy(v) for k, v in vars(base).items()
            if k not in _SKIP_STATE and plain(v)}


@dataclass(frozen=True)
class Snapshot:
    """An exact copy of one Meta-World env's state (see :func:`snapshot`)."""

    physics: np.ndarray
    site_pos: np.ndarray
    python: dict[str, Any]
    wrappers: tuple[tuple[int, dict[str, Any]], ...]
    observation: np.ndarray


_WRAPPER_FIELDS = ("_elapsed_steps", "episode_returns", "episode_lengths", "episode_start_time",
                   "_has_reset", "_disable_render_order_enforcing")


def snapshot(env: gym.Env, observation: np.ndarray) -> Snapshot:
    """Capture ``env`` (whose latest observation is ``observation``) exactly."""
    import mujoco

    base: Any = env.unwrapped
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    physics = np.empty(mujoco.mj_stateSize(base.model, spec))
    mujoco.mj_getState(base.model, base.data, physics, spec)
    wrappers = tuple((i, {f: copy.deepcopy(getattr(w, f)) for f in _WRAPPER_FIELDS
                          if f in vars(w)}) for i, w in enumerate(wrapper_chain(env)))
    return Snapshot(physics=physics, site_pos=base.model.site_pos.copy(),
                    python=_python_state(base), wrappers=wrappers,
                    observation=np.array(observation, copy=True))


def restore(env: gym.Env, snap: Snapshot) -> np.ndarray:
    """Put ``env`` back into the snapshot's state; returns the snapshot's observation."""
    import mujoco

    base: Any = env.unwrapped
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    base.model.site_pos[:] = snap.site_pos
    for key, value in snap.python.items():
        setattr(base, key, copy.deepcopy(value))
    mujoco.mj_setState(base.model, base.data, snap.physics, spec)
    mujoco.mj_forward(base.model, base.data)
    mujoco.mj_setState(base.model, base.data, snap.physics, spec)  # mj_forward overwrote
    chain = wrapper_chain(env)
    for i, fields in snap.wrappers:
        for key, value in fields.items():
            setattr(chain[i], key, copy.deepcopy(value))
    return np.array(snap.observation, copy=True)


def _tcp_velocity(action: np.ndarray) -> np.ndarray:
    """The TCP velocity (m/s) that action(s) (…, 4) command: xyz clipped to [−1, 1] as the
    env does, times the mocap step over the control period."""
    return np.clip(np.asarray(action, dtype=np.float64)[..., :3], -1.0, 1.0) * (
        ACTION_SCALE / STEP_SECONDS)


class MetaWorldPickPlaceWallTask(Task):
    """Meta-World pick-place-wall-v3 through ``Meta-World/MT1`` (Table A.3).

    ``reset(env, seed)``: seeds from :data:`guardrl.seeds.EVAL_SEED_BASE` on select
    evaluation instance ``seed − EVAL_SEED_BASE`` of the seed-0 pool (K = 150); any other
    seed selects training instance ``seed mod train_pool_size`` of the seed-7 pool.
    """

    name = "metaworld-pick-place-wall"
    env_id = "Meta-World/MT1"
    feature_names = ("away_x", "away_y", "away_z", "velocity_x", "velocity_y", "velocity_z",
                     "approach_speed", "clearance_norm")
    thresholds = SafetyThresholds(collision=0.027, unsafe=0.047, active_range=0.127)
    max_episode_steps = 150
    action_dim = 4
    """Mocap displacement xyz and the gripper, [-1, 1]⁴."""
    control_dt = STEP_SECONDS
    motion_lag = 0.90
    motion_gain = 0.097
    """The hand follows the mocap target with a lag: d_i = 0.90·d_(i−1) + 0.097·c_i
    (least squares on the simulator, ``tests/test_sensing.py``)."""
    velocity_is_commanded = True
    sensing_gain = 0.6
    sensing_filters_away = False
    sensing_pessimistic = True
    """All three chosen on the selection pool (``scripts/sensing_select.py``): the forward
    model errs near the wall, so a measurement gets more weight and ĝ is not smoothed; and
    the features are read at the lower bound, without which the emergency test (Eq. 4.13)
    fired 1-2 cm later than on raw readings (σ 0.01, guards 0 / 1: 0.150 / 0.183 collision
    rate at the estimate, 0.000 / 0.000 at the bound, 0.067 / 0.117 as trained)."""

    def __init__(self, train_pool_size: int = 500, eval_pool_size: int = PAIRED_INSTANCES) -> None:
        self.train_pool_size, self.eval_pool_size = train_pool_size, eval_pool_size

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return {"env_name": ENV_NAME, "seed": EVAL_POOL_SEED,
                "max_episode_steps": self.max_episode_steps, "terminate_on_success": True}

    def pools(self) -> tuple[np.ndarray, np.ndarray]:
        """(training pool, evaluation pool), asserted disjoint."""
        train = task_pool(TRAIN_POOL_SEED, self.train_pool_size)
        evaluation = task_pool(EVAL_POOL_SEED, self.eval_pool_size)
        check_disjoint(train, evaluation)
        return train, evaluation

    def make_env(self) -> gym.Env:
        _ensure_registered()
        env = gym.make(self.env_id, **self.env_kwargs)
        env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        base: Any = env.unwrapped
        template = pickle.loads(env.get_wrapper_attr("tasks")[0].data)
        train, evaluation = self.pools()
        base._guardrl_task_template = template
        base._guardrl_pools = (train, evaluation)
        base._guardrl_wall = WallBox.from_model(base.model, base.data)
        return env

    @staticmethod
    def wall(env: gym.Env) -> WallBox:
        wall: WallBox = env.unwrapped._guardrl_wall  # type: ignore[attr-defined]
        return wall

    def instance(self, seed: int) -> tuple[str, int]:
        """Which pool and index ``seed`` selects: (``"eval"`` | ``"train"``, index)."""

        if seed >= EVAL_SEED_BASE:
            index = seed - EVAL_SEED_BASE
            if index >= self.eval_pool_size:
                raise InvalidInputError(
                    f"evaluation seed {seed} selects instance {index}, but the evaluation "
                    f"pool has {self.eval_pool_size} instances")
            return "eval", index
        return "train", int(seed) % self.train_pool_size

    def set_instance(self, env: gym.Env, pool: str, index: int) -> None:
        """Make ``env``'s next reset start instance ``index`` of ``pool``."""
        import metaworld

        base: Any = env.unwrapped
        train, evaluation = base._guardrl_pools
        vectors = evaluation if pool == "eval" else train
        data = dict(base._guardrl_task_template)
        data["rand_vec"] = vectors[index].copy()
        base.set_task(metaworld.Task(env_name=ENV_NAME, data=pickle.dumps(data)))

    def reset(self, env: gym.Env, seed: int) -> tuple[Any, dict[str, Any]]:
        pool, index = self.instance(seed)
        self.set_instance(env, pool, index)
        return env.reset(seed=seed)

    @staticmethod
    def _check(obs: Any) -> np.ndarray:
        state = np.asarray(obs, dtype=np.float64)
        check_finite("Meta-World observation", state, (OBS_DIM,))
        return state

    def geometry(self, env: gym.Env, obs: Any, action: np.ndarray | None = None) -> Geometry:
        state = self._check(obs)
        tcp = np.asarray(env.unwrapped.tcp_center, dtype=np.float64)  # type: ignore[attr-defined]
        clearance, away = self.wall(env).nearest(tcp)
        if action is not None:
            commanded = np.asarray(action, dtype=np.float64)
            check_finite("Meta-World action", commanded, (4,))
            velocity = _tcp_velocity(commanded)
        else:
            velocity = (state[:3] - state[18:21]) / STEP_SECONDS
        return Geometry(clearance=clearance, away=away, velocity=velocity,
                        approach_speed=float(-velocity @ away),
                        goal_distance=float(np.linalg.norm(state[4:7] - state[36:39])))

    def commanded_velocity(self, nominal_action: np.ndarray) -> np.ndarray | None:
        """The TCP velocity an action commands: its xyz part, clipped to [−1, 1] like the
        env does, times the mocap step over the control period (m/s). The geometry derives
        the state's motion from the executed action the same way, and the gate reads the
        larger of that and the proposal's approach (Sec. 4.5.1, :meth:`Task.gate_approach`)."""
        return _tcp_velocity(nominal_action) if nominal_action.shape[-1:] == (4,) else None

    def features(self, geometry: Geometry) -> np.ndarray:
        """φ(s); d_wall,norm = min(d_wall / R, 1)."""
        g, v = geometry.away, geometry.velocity
        return np.array([g[0], g[1], g[2], v[0], v[1], v[2], geometry.approach_speed,
                         min(geometry.clearance / self.thresholds.active_range, 1.0)],
                        dtype=np.float32)

    def position(self, obs: Any) -> np.ndarray:
        """The hand position (obs[0:3]); the TCP is 0.045 m below it."""
        return self._check(obs)[:3].copy()

    def tcp(self, env: gym.Env) -> np.ndarray:
        """The TCP position of the env's current state."""
        return np.array(env.unwrapped.tcp_center, dtype=np.float64)  # type: ignore[attr-defined]

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info.get("success", 0.0) >= 1.0)

    def expert(self, env: gym.Env) -> WallGrazingExpert:
        return WallGrazingExpert()

    def policy_observation(self, env: gym.Env, obs: Any) -> np.ndarray:
        """The nominal sees the native 39-D observation (Table A.3), as float32."""
        return self._check(obs).astype(np.float32)


def make_task() -> MetaWorldPickPlaceWallTask:
    return MetaWorldPickPlaceWallTask()
