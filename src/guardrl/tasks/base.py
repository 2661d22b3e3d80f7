"""The task interface: what every task family (PointMaze, Panda, Meta-World) provides.

A task adapter owns the environment and its safety geometry. It turns a raw observation
into a :class:`Geometry` (clearance d_obs, away-from-obstacle unit vector ĝ, motion v,
approach speed v_app = vᵀ(−ĝ), goal distance; Eq. 4.1) and the feature vector φ(s)
the critic reads (Appendix A). It knows nothing about critics or training.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class SafetyThresholds:
    """Distances that define the hard and soft labels (Appendix A)."""

    collision: float
    """ε_coll: a state with clearance ≤ ε_coll is a collision (c_hard = 1, Eq. 4.2)."""
    unsafe: float
    """ε_unsafe ≥ ε_coll: the warning band used by the anticipatory risk (Eq. 4.4)."""
    active_range: float
    """R: the proximity kernel of c_pot vanishes beyond this clearance (Eq. 4.3)."""


@dataclass(frozen=True)
class Geometry:
    """Local safety geometry of one state (Sec. 4.2)."""

    clearance: float
    """d_obs: distance from the agent's surface to the nearest obstacle."""
    away: np.ndarray
    """ĝ: unit vector pointing away from the nearest obstacle."""
    velocity: np.ndarray
    """v: the agent's motion vector (task-specific, Sec. 4.2)."""
    approach_speed: float
    """v_app = vᵀ(−ĝ) (Eq. 4.1); positive means moving toward the obstacle."""
    goal_distance: float
    """d_goal: distance to the current goal, task context for the critic."""
    ahead: Ahead | None = None
    """The first obstacle on the agent's straight-line path, where the task computes it
    (PointMaze: :meth:`~guardrl.tasks.pointmaze.WallBoxes.first_hit`) and it is not the
    nearest one; the guard's imminent-obstacle view reads it
    (:func:`guardrl.runtime.step.imminent_view`). None: nothing ahead, or not computed."""


@dataclass(frozen=True)
class Ahead:
    """The obstacle the agent's motion heads for (Geometry.ahead): its clearance, the unit
    vector away from it and the approach speed vᵀ(−ĝ) toward it."""

    clearance: float
    away: np.ndarray
    approach_speed: float


def away_in_action_space(away: np.ndarray, action_dim: int) -> np.ndarray:
    """ĝ as an action direction: ĝ on the first ``len(ĝ)`` action components (the motion
    part: xy for PointMaze, xyz for the arms) and zero on the rest (e.g. a gripper).
    Works on one vector (D,) or a batch (N, D)."""
    away = np.asarray(away, dtype=np.float64)
    if away.shape[-1] > action_dim:
        raise ValueError(f"ĝ has {away.shape[-1]} components but the action only {action_dim}")
    out = np.zeros((*away.shape[:-1], action_dim))
    out[..., : away.shape[-1]] = away
    return out


class Task(abc.ABC):
    """One task family instance: env construction, reset strategy, geometry, features.

    Subclasses set the class attributes and implement the abstract methods; a task is
    cheap to create and holds no env itself, so one adapter serves many envs.
    """

    name: str
    """Registry name, e.g. ``pointmaze-medium``."""
    env_id: str
    """The gymnasium id the env is built from."""
    feature_names: tuple[str, ...]
    """Names of the components of φ(s), in order."""
    action_dim: int
    """Size A of the env's action (the guard's action box is read from the env itself)."""
    thresholds: SafetyThresholds
    max_episode_steps: int
    control_dt: float = 0.0
    """Δt of one env step in seconds (the time unit of :attr:`Geometry.velocity`)."""
    motion_lag: float = 0.0
    """α of the arms' forward model (:meth:`predict_motion`): the share of last step's
    displacement that carries over."""
    motion_gain: float = 1.0
    """β of the arms' forward model: the share of the commanded displacement realised."""
    sensing_gain: float = 0.35
    """K of the noise-aware clearance filter (:mod:`guardrl.runtime.sensing`): the weight of
    a new measurement against the forward model's prediction."""
    sensing_filters_away: bool = True
    """Whether the noise-aware filter also smooths ĝ (else ĝ is used as measured)."""
    sensing_pessimistic: bool = False
    """Whether the noise-aware guard computes the features φ at the clearance's lower bound
    d̂ − z·σ_f (else at the estimate d̂)."""
    obstacle_lookahead: float = 0.0
    """τ (seconds) of the guard's imminent-obstacle view
    (:func:`guardrl.runtime.step.imminent_view`) where its
    :attr:`~guardrl.runtime.config.GuardConfig.obstacle_lookahead` is None: the direction
    and approach speed the guard reads come from the obstacle ahead when
    d_ahead − τ·v_ahead < d_obs − τ·max(v_app, 0). 0: the nearest obstacle (Sec. 4.2)."""
    corner_clearance: float = 0.0
    """Clearance within which the imminent-obstacle view reads the obstacle ahead and the
    nearest one as one corner (:func:`guardrl.runtime.step.imminent_view`) where the
    guard's :attr:`~guardrl.runtime.config.GuardConfig.corner_clearance` is None. 0: off."""
    velocity_is_commanded: bool = False
    """The geometry's motion v is the executed action's commanded velocity (Meta-World,
    Sec. 4.5.1), not a measured one."""

    @property
    def feature_dim(self) -> int:
        return len(self.feature_names)

    @property
    @abc.abstractmethod
    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``gym.make(env_id, **env_kwargs)``."""

    @abc.abstractmethod
    def make_env(self) -> gym.Env:
        """Build a fresh env with this task's episode length and termination rules."""

    @abc.abstractmethod
    def reset(self, env: gym.Env, seed: int) -> tuple[Any, dict[str, Any]]:
        """Reset ``env`` with this task's reset strategy; same seed, same episode."""

    @abc.abstractmethod
    def geometry(self, env: gym.Env, obs: Any, action: np.ndarray | None = None) -> Geometry:
        """Safety geometry of the current state (``action``: the commanded action, for
        tasks whose motion vector comes from it, e.g. Meta-World Sec. 4.5.1)."""

    @abc.abstractmethod
    def features(self, geometry: Geometry) -> np.ndarray:
        """φ(s) as a float32 vector of length :attr:`feature_dim` (Appendix A)."""

    @abc.abstractmethod
    def is_success(self, info: dict[str, Any]) -> bool:
        """The task's own success flag from a step's ``info``."""

    @abc.abstractmethod
    def expert(self, env: gym.Env) -> Any:
        """A scripted expert for ``env`` (a callable ``obs -> action`` with ``reset()``)."""

    def position(self, obs: Any) -> np.ndarray:
        """The agent's position (for trajectory figures)."""
        raise NotImplementedError(f"{type(self).__name__} does not expose a position")

    def commanded_velocity(self, nominal_action: np.ndarray) -> np.ndarray | None:
        """The motion v a proposed (numeric) action commands, in the units of
        :attr:`Geometry.velocity` ((D,) for one action (A,), (N, D) for rows (N, A)), or None
        where an action does not say where the agent goes next (the default: PointMaze's
        actions are forces). The arms' actions are end-effector displacements, so they
        override this."""
        return None

    def gate_approach(self, approach_speed: Any, away: Any, nominal_action: Any) -> Any:
        """The approach signal v_app that the directional gate (Eq. 4.12) and the Recovery
        trigger (Eq. 4.13) read for a proposed nominal action.

        Motion-derived (Sec. 4.5.1: the state's own ``approach_speed``) unless the task knows
        the velocity v_cmd the proposal commands (:meth:`commanded_velocity`); then the
        larger of the two, max(v_app, −ĝᵀv_cmd). The measured motion says where the agent
        went, the command where it goes next: with the motion alone, the step after a
        correction reads "moving away" and the gate passes a nominal that commands a step
        back into the obstacle (the velocity deadlock the thesis avoids on Meta-World by
        using the commanded action). Works on one state (a float, ĝ (D,), a_nom (A,)) or on
        rows ((N,), (N, D), (N, A)); a proposal of the wrong shape is left to the guard's
        own validation (the motion-derived v_app is returned)."""
        nominal = np.asarray(nominal_action)
        if nominal.dtype.kind not in "biuf" or nominal.ndim not in (1, 2):
            return approach_speed
        velocity = self.commanded_velocity(nominal)  # None (no allocation) for PointMaze
        g = np.asarray(away, dtype=np.float64)
        if velocity is None or velocity.shape != g.shape:
            return approach_speed
        out = np.maximum(approach_speed, -np.sum(velocity * g, axis=-1))
        return float(out) if out.ndim == 0 else out

    def predict_motion(self, velocity: np.ndarray, actions: np.ndarray,
                       before: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The forward model of delay- and noise-aware sensing (:mod:`guardrl.runtime.sensing`):
        (Δx, v') for executing ``actions`` (n, A) in order from a state whose motion is
        ``velocity`` (the units of :attr:`Geometry.velocity`): the displacement of the agent's
        safety point over the n steps and its motion after the last one.

        The default is the arms' model: an action commands the displacement
        c = v_cmd(a)·Δt (:meth:`commanded_velocity`, :attr:`control_dt`), and the controller
        realises it with a first-order lag, d_i = α·d_(i−1) + β·c_i per step
        (:attr:`motion_lag` α, :attr:`motion_gain` β, identified on the simulator), starting
        from d_0 = v·Δt, or, with a lag and ``before`` (the actions executed before the
        measured state, oldest first), from d_0 replayed through the same lag from rest;
        Δx = Σ d_i. v' is d_n / Δt, or v_cmd(a_n) where the task's
        geometry reports the commanded motion (:attr:`velocity_is_commanded`). With n = 0,
        Δx = 0 and v' = ``velocity``. Tasks whose actions are not displacements (PointMaze's
        forces) override it."""
        actions = np.asarray(actions, dtype=np.float64)
        velocity = np.asarray(velocity, dtype=np.float64)
        if len(actions) == 0:
            return np.zeros_like(velocity), velocity.copy()
        commanded = self.commanded_velocity(actions)
        if commanded is None:
            raise NotImplementedError(f"{type(self).__name__} has no forward model")
        dt, lag, gain = self.control_dt, self.motion_lag, self.motion_gain
        step = velocity * dt
        if lag > 0 and before is not None and len(before):
            past = self.commanded_velocity(np.asarray(before, dtype=np.float64))
            step = np.zeros_like(step)
            for command in past if past is not None else ():
                step = lag * step + gain * dt * command
        total = np.zeros_like(step)
        for command in commanded:
            step = lag * step + gain * dt * command
            total += step
        return total, (commanded[-1].copy() if self.velocity_is_commanded else step / dt)

    def predict_geometry(self, geometry: Geometry, actions: np.ndarray,
                         before: np.ndarray | None = None) -> Geometry:
        """``geometry`` moved on by executing ``actions`` (n, A): the state n steps later as
        the forward model :meth:`predict_motion` predicts it.

        d_obs' = d_obs + ĝᵀΔx: the signed distance to the nearest face changes by the
        displacement's component along its normal ĝ, exactly while the same planar face
        stays nearest and the nearest point moves with the safety point (to first order
        otherwise, e.g. round a corner). ``before``: see :meth:`predict_motion`. ĝ is
        kept; v' and v_app' = v'ᵀ(−ĝ) come from the forward model; d_goal is kept (context,
        not a safety signal)."""
        if len(actions) == 0:
            return geometry
        displacement, velocity = self.predict_motion(geometry.velocity, actions, before)
        away = np.asarray(geometry.away, dtype=np.float64)
        return Geometry(clearance=float(geometry.clearance + away @ displacement), away=away,
                        velocity=velocity, approach_speed=float(-velocity @ away),
                        goal_distance=geometry.goal_distance)

    def hard(self, geometry: Geometry) -> bool:
        """c_hard of a state (Eq. 4.2)."""
        return bool(geometry.clearance <= self.thresholds.collision)


def wrapper_chain(env: gym.Env) -> list[Any]:
    """The wrappers around ``env``'s base environment, outermost first (what a snapshot of
    the env must also capture: step counters, last observations)."""
    chain: list[Any] = []
    current: Any = env
    while isinstance(current, gym.Wrapper):
        chain.append(current)
        current = current.env
    return chain
