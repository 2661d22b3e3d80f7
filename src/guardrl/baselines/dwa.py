"""Dynamic Window Approach baseline for PointMaze (thesis Sec. 2.1.2, Table 5.1, Table C.1).

DWA is the geometric baseline of Table 5.1: a reactive local planner that forward-simulates
candidate commands and picks the best by a hand-designed score. As in Appendix C it works
around the nominal action: each step it samples N = 64 candidates within the sampling
radius δ = 0.5 of ``a_nom`` (``a_nom`` itself is candidate 0), rolls each out through a
point-mass model of the PointMaze ball with the simulation timestep Δt = 0.02, and scores

    S(a) = w_goal · G(a) − w_clearance · P(c_min(a)) − w_nominal · D(a),

with the Table C.1 weights w_goal = 1.0, w_clearance = 2.0, w_nominal = 0.5, where

* G(a) = (‖p₀ − w‖ − ‖p_H − w‖) / (v_max · T) is the goal heading: progress toward the BFS
  planner's next waypoint ``w`` over the horizon T, in units of the farthest the ball can
  move in T at the velocity cap v_max = 5 (so |G| ≤ 1);
* c_min(a) is the smallest predicted clearance (ball surface to the nearest wall box) over
  the rolled-out positions; P(c) = ((R − c)/(R − m))² for c < R and 0 beyond, with the
  safety margin m = 0.15 and activation range R = 0.5 of Table C.1: inactive beyond R,
  1 at the margin and growing quadratically below it; a candidate whose c_min ≤ ε_coll is
  infeasible (score −∞);
* D(a) = ‖a − a_nom‖ / δ is the deviation from the nominal, in [0, 1].

The best-scoring candidate is executed (ties go to the lowest index, so to ``a_nom``).

Design choices where the thesis is silent:

* Horizon: Table C.1 gives only the simulation step Δt = 0.02; the rollout holds each
  candidate constant for ``horizon_steps`` = 5 such steps (T = 0.1 s = 10 env steps). At
  the nominal's speeds (≈ 1.5) that looks 0.15 ahead, and the ball can brake from that
  speed within 0.05, so the window sees every wall it could still avoid.
* The score's term shapes (normalised progress, quadratic clearance penalty, linear
  deviation) are ours. A linear deviation cost dominates the goal term's first-order gain
  in free space (progress changes by at most ≈ 0.25 per unit of action change), so away
  from walls DWA executes the nominal exactly, and near walls it trades deviation for
  clearance.
* When every candidate is infeasible (already in contact, or too fast to avoid it), the
  candidate with the largest predicted clearance at the end of the horizon is executed
  (the fastest escape).
* The waypoint is the planner's next BFS waypoint at the current position (lookahead 1),
  the same target the scripted expert tracks.

Point-mass model (measured, see the constants): the env clips each velocity component to
±5 before every step, then MuJoCo's Euler step adds Δv = k_a·a − k_d·v, then moves the
ball by dt·v (semi-implicit). Walls are ignored by the model; their effect is the score.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from guardrl.errors import ConfigError
from guardrl.nominal import propose
from guardrl.tasks.base import Geometry
from guardrl.tasks.pointmaze import BALL_RADIUS, PointMazeTask, WallBoxes

__all__ = [
    "ACCELERATION_GAIN",
    "ACTION_DV_PER_STEP",
    "DAMPING_DV_PER_STEP",
    "DAMPING_RATE",
    "ENV_DT",
    "VELOCITY_LIMIT",
    "DWAConfig",
    "DWAPolicy",
    "DWAScores",
    "box_distances",
    "box_distances_each",
    "clearance_penalty",
    "dwa_scores",
    "dwa_select",
    "rollout",
    "sample_candidates",
    "walls_within",
]

ENV_DT = 0.01
"""PointMaze control step: MuJoCo timestep 0.01, frame_skip 1."""
ACTION_DV_PER_STEP = 0.238164
"""Δv of one env step per unit of action, from rest. Measured on ``PointMaze_MediumDense-v3``:
ball set to a free-cell centre with zero velocity (``point_env.set_state``), one
``env.step([a, 0])``; a = 1.0 gave Δvx = 0.238164, a = −1.0 gave −0.238164, a = 0.5 gave
0.119082 (linear). It equals gear / (mass + dt·damping) · dt = 100 / (4.18879 + 0.01) · 0.01:
MuJoCo's Euler integrator treats the joint damping implicitly."""
DAMPING_DV_PER_STEP = 0.0023815
"""−Δv of one env step per unit of velocity at zero action. Measured the same way with
a = 0: v₀ = 2.0 gave Δv = −0.004763, v₀ = −3.0 gave +0.007145 (damping 1, mass 4.18879)."""
VELOCITY_LIMIT = 5.0
"""The env clips each velocity component to ±5 before every step."""
ACCELERATION_GAIN = ACTION_DV_PER_STEP / ENV_DT
"""k_a / dt ≈ 23.82: acceleration per unit action."""
DAMPING_RATE = DAMPING_DV_PER_STEP / ENV_DT
"""k_d / dt ≈ 0.238 s⁻¹: velocity decay rate."""


@dataclass(frozen=True)
class DWAConfig:
    """DWA hyperparameters (Table C.1; ``horizon_steps`` is ours, see the module notes)."""

    candidates: int = 64
    """N: candidates per step, the nominal action included."""
    safety_margin: float = 0.15
    """m: the clearance penalty is 1 here and grows below it."""
    activation_range: float = 0.5
    """R: the clearance penalty vanishes beyond this predicted clearance."""
    sampling_radius: float = 0.5
    """δ: candidates lie within this distance of the nominal action."""
    sim_dt: float = 0.02
    """Δt: the forward-simulation timestep."""
    horizon_steps: int = 5
    """Rollout steps of Δt (T = 0.1 s); the thesis does not give the horizon."""
    goal_weight: float = 1.0
    """w_goal."""
    clearance_weight: float = 2.0
    """w_clearance."""
    nominal_weight: float = 0.5
    """w_nominal."""

    def __post_init__(self) -> None:
        if self.candidates < 1:
            raise ConfigError(f"DWA needs at least one candidate, got {self.candidates}")
        if self.horizon_steps < 1:
            raise ConfigError(f"DWA horizon_steps must be ≥ 1, got {self.horizon_steps}")
        for name in ("sampling_radius", "sim_dt", "activation_range"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"DWA {name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.safety_margin < self.activation_range:
            raise ConfigError("DWA needs 0 ≤ safety_margin < activation_range, got "
                              f"{self.safety_margin} and {self.activation_range}")

    @property
    def horizon(self) -> float:
        """T = horizon_steps · Δt in seconds."""
        return self.horizon_steps * self.sim_dt


class DWAScores(NamedTuple):
    """Per-candidate score and its terms (each of shape (N,))."""

    total: np.ndarray
    """S(a); −∞ for infeasible candidates."""
    progress: np.ndarray
    """G(a): normalised progress toward the waypoint."""
    penalty: np.ndarray
    """P(c_min(a)): the clearance penalty."""
    deviation: np.ndarray
    """D(a) = ‖a − a_nom‖ / δ."""
    min_clearance: np.ndarray
    """c_min(a): smallest predicted clearance over the horizon. Exact below the activation
    range R; beyond it only walls within reach are measured, so it may be larger (+∞ when
    no wall is within reach)."""
    final_clearance: np.ndarray
    """Predicted clearance at the end of the horizon (exact below R, like c_min)."""
    feasible: np.ndarray
    """c_min(a) > ε_coll."""


def box_distances(walls: WallBoxes, points: np.ndarray) -> np.ndarray:
    """Signed distance from every point (shape (..., 2)) to the union of the wall boxes.

    The batch version of :meth:`WallBoxes.nearest` (same values): Euclidean distance to the
    nearest box outside all boxes, minus the penetration depth inside one.
    """
    pts = np.asarray(points, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    if walls.centers.shape[0] == 0:
        return np.full(pts.shape[:-1], np.inf)
    # One (M, B) array per axis: about 4x faster than reducing over a trailing axis of 2.
    ex = np.abs(flat[:, 0:1] - walls.centers[None, :, 0]) - walls.half_sizes[None, :, 0]
    ey = np.abs(flat[:, 1:2] - walls.centers[None, :, 1]) - walls.half_sizes[None, :, 1]
    ox, oy = np.maximum(ex, 0.0), np.maximum(ey, 0.0)
    dist = np.sqrt(ox * ox + oy * oy)
    inside = np.minimum(np.maximum(ex, ey), 0.0)
    signed = np.where(dist > 0.0, dist, inside)
    return np.min(signed, axis=1).reshape(pts.shape[:-1])


def walls_within(walls: WallBoxes, point: np.ndarray, radius: float) -> WallBoxes:
    """The boxes whose distance from ``point`` is at most ``radius``."""
    keep = box_distances_each(walls, point) <= radius
    return WallBoxes(centers=walls.centers[keep], half_sizes=walls.half_sizes[keep])


def box_distances_each(walls: WallBoxes, point: np.ndarray) -> np.ndarray:
    """Signed distance from one ``point`` (2,) to each box separately, shape (B,)."""
    excess = np.abs(np.asarray(point, dtype=np.float64)[None] - walls.centers) - walls.half_sizes
    outside = np.maximum(excess, 0.0)
    dist = np.sqrt(np.sum(outside * outside, axis=1))
    return np.where(dist > 0.0, dist, np.minimum(np.max(excess, axis=1), 0.0))


def rollout(position: np.ndarray, velocity: np.ndarray, actions: np.ndarray,
            config: DWAConfig) -> np.ndarray:
    """Predicted ball positions (N, H, 2) under each constant action of ``actions`` (N, 2).

    Each step of Δt: clip v to ±v_max, v ← v + Δt (k_a a − k_d v), p ← p + Δt v.
    """
    acts = np.asarray(actions, dtype=np.float64)
    p = np.broadcast_to(np.asarray(position, dtype=np.float64), acts.shape).copy()
    v = np.broadcast_to(np.asarray(velocity, dtype=np.float64), acts.shape).copy()
    out = np.empty((acts.shape[0], config.horizon_steps, acts.shape[1]))
    dt = config.sim_dt
    for k in range(config.horizon_steps):
        v = np.clip(v, -VELOCITY_LIMIT, VELOCITY_LIMIT)
        v = v + dt * (ACCELERATION_GAIN * acts - DAMPING_RATE * v)
        p = p + dt * v
        out[:, k] = p
    return out


def clearance_penalty(clearance: np.ndarray, config: DWAConfig) -> np.ndarray:
    """P(c) = ((R − c)/(R − m))² for c < R, else 0 (R activation range, m safety margin)."""
    c = np.asarray(clearance, dtype=np.float64)
    r, m = config.activation_range, config.safety_margin
    return np.where(c < r, ((r - c) / (r - m)) ** 2, 0.0)


def dwa_scores(candidates: np.ndarray, nominal: np.ndarray, position: np.ndarray,
               velocity: np.ndarray, waypoint: np.ndarray, walls: WallBoxes,
               config: DWAConfig, collision: float) -> DWAScores:
    """Score every candidate action (N, 2) from the ball state (see the module docstring).

    ``collision`` is ε_coll: a candidate whose predicted clearance reaches it is infeasible.
    Pure: no env, no randomness.
    """
    cands = np.asarray(candidates, dtype=np.float64)
    nom = np.asarray(nominal, dtype=np.float64)
    pos = np.asarray(position, dtype=np.float64)
    target = np.asarray(waypoint, dtype=np.float64)
    path = rollout(pos, velocity, cands, config)
    # Only walls that some predicted position could come within R of can change a score
    # (triangle inequality), so the rest are dropped before the batch distance query.
    reach = float(np.max(np.linalg.norm(path - pos, axis=2)))
    near = walls_within(walls, pos, reach + config.activation_range + BALL_RADIUS)
    clearances = box_distances(near, path) - BALL_RADIUS  # (N, H)
    min_clearance = clearances.min(axis=1)
    progress = (np.linalg.norm(target - pos) - np.linalg.norm(path[:, -1] - target, axis=1)) \
        / (VELOCITY_LIMIT * config.horizon)
    penalty = clearance_penalty(min_clearance, config)
    deviation = np.linalg.norm(cands - nom[None], axis=1) / config.sampling_radius
    feasible = min_clearance > collision
    total = (config.goal_weight * progress - config.clearance_weight * penalty
             - config.nominal_weight * deviation)
    total = np.where(feasible, total, -np.inf)
    return DWAScores(total=total, progress=progress, penalty=penalty, deviation=deviation,
                     min_clearance=min_clearance, final_clearance=clearances[:, -1],
                     feasible=feasible)


def dwa_select(scores: DWAScores) -> int:
    """Index of the executed candidate: the best feasible score (first on ties), or the
    largest final predicted clearance when no candidate is feasible."""
    if bool(np.any(scores.feasible)):
        return int(np.argmax(scores.total))
    return int(np.argmax(scores.final_clearance))


def sample_candidates(rng: np.random.Generator, nominal: np.ndarray, config: DWAConfig,
                      low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """N candidates: ``nominal`` first, then N − 1 uniform in the δ-ball around it, clipped
    to the action box (clipping moves each coordinate toward the in-box nominal, so the
    clipped candidates stay within δ of it)."""
    nom = np.clip(np.asarray(nominal, dtype=np.float64), low, high)
    dim = nom.shape[0]
    count = config.candidates - 1
    directions = rng.standard_normal((count, dim))
    directions /= np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
    radii = config.sampling_radius * rng.random(count) ** (1.0 / dim)
    samples = np.clip(nom[None] + radii[:, None] * directions, low, high)
    return np.vstack([nom[None], samples])


class DWAPolicy:
    """π_DWA: the nominal proposal, replaced by the best DWA candidate (Table C.1).

    ``counters`` follows :class:`guardrl.evaluation.rollout.GuardedPolicy`:
    a step where DWA executes
    an action other than ``a_nom`` counts as a soft trigger and an accepted correction;
    ``recovery_steps`` stays 0. ``last_tier`` is 2 (soft) on such steps and 0 otherwise.
    """

    def __init__(self, task: PointMazeTask, env: Any, nominal: Callable[[Any], np.ndarray],
                 config: DWAConfig | None = None, seed: int = 0) -> None:
        self.task, self.env, self.nominal = task, env, nominal
        self.config = config if config is not None else DWAConfig()
        space = env.action_space
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)
        self.walls = task.walls(env)
        self.planner = task.planner(env)
        self.collision = task.thresholds.collision
        self.rng = np.random.default_rng(seed)
        self.counters = {"soft_triggers": 0, "soft_accepted": 0, "recovery_steps": 0}
        self.last_tier = 0

    def reset(self) -> None:
        """Zero the episode counters and reset the nominal (the sampler's stream goes on)."""
        reset = getattr(self.nominal, "reset", None)
        if callable(reset):
            reset()
        self.counters = dict.fromkeys(self.counters, 0)
        self.last_tier = 0

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        """The executed action for ``obs`` (DWA predicts its own clearances; ``geometry``
        only reaches the nominal, for a nominal with ``act(obs, geometry)``)."""
        proposal = np.clip(np.asarray(propose(self.nominal, obs, geometry), dtype=np.float64),
                           self.low, self.high)
        state = np.asarray(obs["observation"], dtype=np.float64)
        position, velocity = state[:2], state[2:4]
        waypoint = self.planner.waypoint(position, np.asarray(obs["desired_goal"]))
        candidates = sample_candidates(self.rng, proposal, self.config, self.low, self.high)
        scores = dwa_scores(candidates, proposal, position, velocity, waypoint, self.walls,
                            self.config, self.collision)
        chosen = candidates[dwa_select(scores)]
        if np.array_equal(chosen, proposal):
            self.last_tier = 0
        else:
            self.last_tier = 2
            self.counters["soft_triggers"] += 1
            self.counters["soft_accepted"] += 1
        return chosen.astype(np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        return self.act(obs, self.task.geometry(self.env, obs))
