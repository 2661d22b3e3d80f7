"""Hard and soft safety labels (Sec. 4.2, Eqs. 4.2–4.5) as pure numpy functions.

All functions take per-state arrays of one or many episodes and touch no env. The
thesis leaves kernel shapes, the look-ahead H, the discount λ and the weights open;
the choices made here are:

* proximity kernel k(d) = (1 − d/R)² for 0 ≤ d < R, 1 for d < 0, 0 beyond R — bounded,
  largest in contact, smooth where it vanishes;
* alignment g(θ) = smoothstep((θ − θ₀)/(180° − θ₀)) with θ = ∠(v, ĝ) and θ₀ = 120°: zero
  until the approach angle passes θ₀, one for a head-on approach; it is counted only
  inside the active range (d < R) and only while moving (|v| > v_min), since the
  direction of a far-away or still agent carries no danger;
* c_pot = Q_d·k + Q_g·g with Q_d + Q_g = 1, so c_pot ∈ [0, 1] (Eq. 4.3);
* c_risk: the λ-discounted fraction of unsafe states among the next H (Eq. 4.4),
  truncated at the episode end with Z renormalised over the steps that exist;
* quantile normalisation: c̃_pot = min(c_pot / q, 1) with q the ``potential_quantile``
  quantile of the positive c_pot values of the dataset (stored, so online labels use the
  same scale);
* c_soft = w_risk·c_risk + w_pot·c̃_pot (Eq. 4.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from guardrl.errors import ConfigError


@dataclass(frozen=True)
class LabelConfig:
    """Parameters of the hard and soft labels; defaults are the PointMaze preset."""

    collision_threshold: float = 0.12
    """ε_coll: clearance at or below which a state is a collision (Eq. 4.2)."""
    unsafe_threshold: float = 0.12
    """ε_unsafe ≥ ε_coll: the warning band of the anticipatory risk (Eq. 4.4)."""
    active_range: float = 0.5
    """R: the proximity kernel vanishes beyond this clearance (Eq. 4.3)."""
    proximity_weight: float = 0.6
    """Q_d: weight of the proximity kernel in c_pot."""
    alignment_weight: float = 0.4
    """Q_g: weight of the alignment term in c_pot (Q_d + Q_g must be 1)."""
    alignment_onset_deg: float = 120.0
    """θ₀: approach angle ∠(v, ĝ) in degrees below which the alignment term is zero."""
    min_speed: float = 1e-3
    """|v| below which the motion direction is ignored (alignment term 0)."""
    horizon: int = 10
    """H: number of future states (including the current) in c_risk."""
    risk_discount: float = 0.9
    """λ: discount over the look-ahead in c_risk."""
    risk_weight: float = 0.5
    """w_risk: weight of c_risk in c_soft."""
    potential_weight: float = 0.5
    """w_pot: weight of the normalised c_pot in c_soft."""
    potential_quantile: float = 0.95
    """Quantile of the positive c_pot values that maps to 1 after normalisation."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.collision_threshold <= self.unsafe_threshold:
            raise ConfigError(
                "labels: need 0 ≤ collision_threshold ≤ unsafe_threshold, got "
                f"{self.collision_threshold} and {self.unsafe_threshold}"
            )
        if self.active_range <= 0:
            raise ConfigError(f"labels.active_range must be > 0, got {self.active_range}")
        if min(self.proximity_weight, self.alignment_weight) < 0 or not np.isclose(
            self.proximity_weight + self.alignment_weight, 1.0
        ):
            raise ConfigError(
                "labels: proximity_weight and alignment_weight must be ≥ 0 and sum to 1, got "
                f"{self.proximity_weight} + {self.alignment_weight}"
            )
        if not 0.0 <= self.alignment_onset_deg < 180.0:
            raise ConfigError(
                f"labels.alignment_onset_deg must be in [0, 180), got {self.alignment_onset_deg}"
            )
        if self.horizon < 1:
            raise ConfigError(f"labels.horizon must be ≥ 1, got {self.horizon}")
        if not 0.0 < self.risk_discount < 1.0:
            raise ConfigError(f"labels.risk_discount must be in (0, 1), got {self.risk_discount}")
        if min(self.risk_weight, self.potential_weight) < 0:
            raise ConfigError("labels: risk_weight and potential_weight must be ≥ 0")
        if not 0.0 < self.potential_quantile <= 1.0:
            raise ConfigError(
                f"labels.potential_quantile must be in (0, 1], got {self.potential_quantile}"
            )


def hard_label(clearance: np.ndarray, collision_threshold: float) -> np.ndarray:
    """c_hard(s) = 1[d_obs(s) ≤ ε_coll] (Eq. 4.2), as float32."""
    return (np.asarray(clearance) <= collision_threshold).astype(np.float32)


def unsafe_indicator(clearance: np.ndarray, unsafe_threshold: float) -> np.ndarray:
    """e(s) = 1[d_obs(s) ≤ ε_unsafe] (Sec. 4.2), as float32."""
    return (np.asarray(clearance) <= unsafe_threshold).astype(np.float32)


def proximity_kernel(clearance: np.ndarray, active_range: float) -> np.ndarray:
    """k(d) = (1 − clip(d, 0, R)/R)²: 1 in contact, 0 from d = R on."""
    ratio = np.clip(np.asarray(clearance, dtype=np.float64) / active_range, 0.0, 1.0)
    return (1.0 - ratio) ** 2


def approach_angle_deg(velocity: np.ndarray, away: np.ndarray) -> np.ndarray:
    """θ = ∠(v, ĝ) in degrees; 180° is a head-on approach. (N, D) arrays in, (N,) out."""
    v = np.asarray(velocity, dtype=np.float64)
    g = np.asarray(away, dtype=np.float64)
    speed = np.linalg.norm(v, axis=-1)
    norm_g = np.linalg.norm(g, axis=-1)
    cos = np.sum(v * g, axis=-1) / np.maximum(speed * norm_g, 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def alignment_term(velocity: np.ndarray, away: np.ndarray, onset_deg: float,
                   min_speed: float) -> np.ndarray:
    """g(θ): 0 for θ ≤ θ₀, smoothstep up to 1 at θ = 180° (head-on); 0 when |v| ≤ v_min."""
    angle = approach_angle_deg(velocity, away)
    x = np.clip((angle - onset_deg) / (180.0 - onset_deg), 0.0, 1.0)
    moving = np.linalg.norm(np.asarray(velocity, dtype=np.float64), axis=-1) > min_speed
    return np.where(moving, x * x * (3.0 - 2.0 * x), 0.0)


def potential_cost(clearance: np.ndarray, velocity: np.ndarray, away: np.ndarray,
                   config: LabelConfig) -> np.ndarray:
    """GF-DWA potential c_pot = Q_d·k(d_obs) + Q_g·g(∠(v, ĝ)) ∈ [0, 1] (Eq. 4.3)."""
    d = np.asarray(clearance, dtype=np.float64)
    kernel = proximity_kernel(d, config.active_range)
    align = alignment_term(velocity, away, config.alignment_onset_deg, config.min_speed)
    align = np.where(d < config.active_range, align, 0.0)
    return config.proximity_weight * kernel + config.alignment_weight * align


def anticipatory_risk(clearance: np.ndarray, episode_starts: np.ndarray,
                      config: LabelConfig) -> np.ndarray:
    """c_risk(t) = (1/Z) Σ_{k<H} λ^k e(s_{t+k}), truncated at the episode end (Eq. 4.4).

    ``episode_starts`` is a boolean array marking the first state of each episode, so one
    call labels a whole dataset. Near the end of an episode only the remaining states
    count, and Z = Σ λ^k over those, so c_risk stays a fraction in [0, 1].
    """
    unsafe = unsafe_indicator(clearance, config.unsafe_threshold).astype(np.float64)
    starts = np.asarray(episode_starts, dtype=bool)
    n = unsafe.shape[0]
    if starts.shape != (n,):
        raise ValueError(f"episode_starts must have shape ({n},), got {starts.shape}")
    if n and not starts[0]:
        raise ValueError("episode_starts[0] must be True: the first state starts an episode")
    episode = np.cumsum(starts) - 1
    risk_sum = np.zeros(n)
    norm = np.zeros(n)
    for k in range(min(config.horizon, n)):
        weight = config.risk_discount**k
        same = np.zeros(n, dtype=bool)
        same[: n - k] = episode[k:] == episode[: n - k]
        shifted = np.zeros(n)
        shifted[: n - k] = unsafe[k:]
        risk_sum += np.where(same, weight * shifted, 0.0)
        norm += np.where(same, weight, 0.0)
    return risk_sum / norm


def potential_scale(potential: np.ndarray, quantile: float) -> float:
    """The normalisation scale q: the given quantile of the positive c_pot values (1 if none)."""
    positive = np.asarray(potential)[np.asarray(potential) > 0]
    if positive.size == 0:
        return 1.0
    return float(max(np.quantile(positive, quantile), 1e-6))


def normalise_potential(potential: np.ndarray, scale: float) -> np.ndarray:
    """Quantile normalisation c̃_pot = min(c_pot / q, 1) ∈ [0, 1]."""
    return np.clip(np.asarray(potential, dtype=np.float64) / scale, 0.0, 1.0)


def soft_label(risk: np.ndarray, normalised_potential: np.ndarray,
               config: LabelConfig) -> np.ndarray:
    """c_soft = w_risk·c_risk + w_pot·c̃_pot (Eq. 4.5)."""
    return config.risk_weight * np.asarray(risk) + config.potential_weight * np.asarray(
        normalised_potential
    )


@dataclass(frozen=True)
class Labels:
    """All labels of a batch of episodes, per state."""

    hard: np.ndarray
    potential: np.ndarray
    risk: np.ndarray
    soft: np.ndarray
    potential_scale: float


def compute_labels(clearance: np.ndarray, velocity: np.ndarray, away: np.ndarray,
                   episode_starts: np.ndarray, config: LabelConfig,
                   scale: float | None = None) -> Labels:
    """Label every state; ``scale`` fixes the c_pot normalisation (else fitted here)."""
    potential = potential_cost(clearance, velocity, away, config)
    if scale is None:
        scale = potential_scale(potential, config.potential_quantile)
    risk = anticipatory_risk(clearance, episode_starts, config)
    soft = soft_label(risk, normalise_potential(potential, scale), config)
    return Labels(
        hard=hard_label(clearance, config.collision_threshold),
        potential=potential.astype(np.float32),
        risk=risk.astype(np.float32),
        soft=soft.astype(np.float32),
        potential_scale=scale,
    )
