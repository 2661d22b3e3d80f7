"""The residual Recovery Actor and its losses (Sec. 4.6, Eqs. 4.22–4.26, Table B.4).

a_rec = clip(a_nom + tanh(μ_θ(φ(s)))·scale, a_low, a_high)                    (4.22)

Two kinds of supervision train μ_θ:

* critic-based: L_safe = Σ w_b (Q̂_H + α_S Q̂_S)(s_b, a_rec,b) / (Σ w_b + ε)       (4.23)
  with w_b = Q̂_H(s_b, a_nom,b) (detached): the riskier the nominal action, the more the
  sample counts;
* geometric, on samples within ``wall_distance`` of an obstacle (w_b^geo = 1 there):
  L_wall = −Σ w^geo ⟨Δa_eff, ĝ⟩ / (Σ w^geo + ε)                                (4.24)
  L_imit = Σ w^geo ‖Δa − Δa^escape‖² / (Σ w^geo + ε)                           (4.25)
  where Δa = a_rec − a_nom is the residual actually applied (after clipping), Δa_eff its
  projection onto the motion space (the first ``len(ĝ)`` action components), and the
  escape reference Δa^escape = clip(a_nom + a_max·ĝ) − a_nom pushes straight away from
  the nearest obstacle at full amplitude.

L_rec = λ_safe·ramp(t)·L_safe + λ_wall L_wall + λ_imit L_imit                     (4.26)

ramp(t) = min(1, t / safe_warmup) keeps the geometric terms dominant while the critic is
still adapting to the executed distribution (the thesis's "geometric losses dominate
early"; the schedule is our choice).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from guardrl.errors import ConfigError


@dataclass(frozen=True)
class RecoveryConfig:
    """Recovery Actor architecture and losses (Table B.4, PointMaze values)."""

    hidden_dim: int = 256
    """Width of the actor's two hidden layers."""
    scale: float = 1.0
    """Residual amplitude: tanh(μ)·scale is added to a_nom (Eq. 4.22)."""
    learning_rate: float = 1e-4
    """Adam learning rate."""
    safe_weight: float = 0.5
    """λ_safe."""
    wall_weight: float = 5.0
    """λ_wall."""
    imitation_weight: float = 3.0
    """λ_imit."""
    soft_weight: float = 0.2
    """α_S: weight of Q̂_S inside L_safe."""
    wall_distance: float = 0.5
    """Clearance below which the geometric losses apply (w^geo = 1)."""
    escape_amplitude: float = 1.0
    """a_max: amplitude of the escape reference a_max·ĝ."""
    safe_warmup: int = 2000
    """Updates over which λ_safe ramps from 0 to its value."""
    lift_amplitude: float = 0.0
    """a_lift: z-lift added to the escape reference inside the gate (0: no gate; Table B.6)."""
    lift_distance: float = 0.10
    """d_thr: the z-lift gate needs clearance below this (Table B.6)."""
    lift_weak_z: float = 0.2
    """z_weak: the z-lift gate needs |ĝ_z| below this (Table B.6)."""
    lift_axis: int = 2
    """Action component that lifts (z of an xyz(+gripper) action)."""

    def __post_init__(self) -> None:
        if self.hidden_dim < 1 or self.learning_rate <= 0 or self.scale <= 0:
            raise ConfigError("recovery: hidden_dim ≥ 1, learning_rate > 0, scale > 0 required")
        for name in ("safe_weight", "wall_weight", "imitation_weight", "soft_weight",
                     "wall_distance", "escape_amplitude", "lift_amplitude", "lift_distance",
                     "lift_weak_z"):
            if getattr(self, name) < 0:
                raise ConfigError(f"recovery.{name} must be ≥ 0, got {getattr(self, name)}")
        if self.safe_warmup < 0:
            raise ConfigError(f"recovery.safe_warmup must be ≥ 0, got {self.safe_warmup}")


class RecoveryActor(nn.Module):
    """Residual tanh actor on φ(s), clipped to the action box (Eq. 4.22)."""

    def __init__(self, feature_dim: int, action_dim: int, config: RecoveryConfig,
                 low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.feature_dim, self.action_dim = feature_dim, action_dim
        self.scale = float(config.scale)
        self.hidden_dim = config.hidden_dim
        head = nn.Linear(config.hidden_dim, action_dim)
        # start as a zero residual: Recovery initially executes the nominal action
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
        self.net = nn.Sequential(
            nn.Linear(feature_dim, config.hidden_dim), nn.ReLU(),
            nn.Linear(config.hidden_dim, config.hidden_dim), nn.ReLU(), head,
        )
        self.low: Tensor
        self.high: Tensor
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, phi: Tensor, nominal: Tensor) -> Tensor:
        residual = torch.tanh(self.net(phi)) * self.scale
        return torch.clamp(nominal + residual, self.low, self.high)


def escape_residual(nominal: Tensor, away: Tensor, amplitude: float, low: Tensor,
                    high: Tensor, lift: Tensor | None = None) -> Tensor:
    """Δa^escape = clip(a_nom + a_max·ĝ [+ lift]) − a_nom, with ĝ on the first len(ĝ)
    action components (as :func:`guardrl.tasks.base.away_in_action_space`); ``lift`` is
    an (N, A) bias added inside the clip (the z-lift of :func:`lift_bias`)."""
    direction = torch.zeros_like(nominal)
    direction[:, : away.shape[1]] = away
    push = amplitude * direction if lift is None else amplitude * direction + lift
    return torch.clamp(nominal + push, low, high) - nominal


def lift_bias(away: Tensor, clearance: Tensor, action_dim: int,
              config: RecoveryConfig) -> Tensor | None:
    """a_lift·e_z where d_obs < d_thr and |ĝ_z| < z_weak, else 0 (Table B.6); None when
    the gate is off (a_lift = 0) or ĝ has no z component."""
    axis = config.lift_axis
    if config.lift_amplitude == 0.0 or away.shape[1] <= axis:
        return None
    gate = (clearance < config.lift_distance) & (away[:, axis].abs() < config.lift_weak_z)
    lift = torch.zeros(away.shape[0], action_dim, dtype=away.dtype)
    lift[:, axis] = config.lift_amplitude * gate.to(away.dtype)
    return lift


def safe_loss(hard: Tensor, soft: Tensor, weight: Tensor, soft_weight: float) -> Tensor:
    """L_safe = Σ w_b (Q̂_H + α_S Q̂_S) / (Σ w_b + ε) (Eq. 4.23)."""
    return (weight * (hard + soft_weight * soft)).sum() / (weight.sum() + 1e-8)


def wall_loss(residual: Tensor, away: Tensor, weight: Tensor) -> Tensor:
    """L_wall = −Σ w^geo ⟨Δa_eff, ĝ⟩ / (Σ w^geo + ε) (Eq. 4.24)."""
    effective = residual[:, : away.shape[1]]
    return -(weight * (effective * away).sum(dim=1)).sum() / (weight.sum() + 1e-8)


def imitation_loss(residual: Tensor, escape: Tensor, weight: Tensor) -> Tensor:
    """L_imit = Σ w^geo ‖Δa − Δa^escape‖² / (Σ w^geo + ε) (Eq. 4.25)."""
    return (weight * ((residual - escape) ** 2).sum(dim=1)).sum() / (weight.sum() + 1e-8)


def recovery_loss(actor: RecoveryActor, critic: nn.Module, features: Tensor, nominal: Tensor,
                  away: Tensor, clearance: Tensor, config: RecoveryConfig,
                  update: int) -> tuple[Tensor, dict[str, float]]:
    """L_rec (Eq. 4.26) on a batch; gradients flow only into ``actor`` (the critic's
    outputs are used, but only the actor's optimiser steps)."""
    action = actor(features, nominal)
    residual = action - nominal
    hard, soft, _ = critic.evaluate(features, action)  # type: ignore[operator]
    with torch.no_grad():
        risk_weight = critic.hard_risk(features, nominal)  # type: ignore[operator]
    geo = (clearance < config.wall_distance).float()
    escape = escape_residual(nominal, away, config.escape_amplitude, actor.low, actor.high,
                             lift_bias(away, clearance, nominal.shape[1], config))
    l_safe = safe_loss(hard, soft, risk_weight, config.soft_weight)
    l_wall = wall_loss(residual, away, geo)
    l_imit = imitation_loss(residual, escape, geo)
    ramp = 1.0 if config.safe_warmup == 0 else min(1.0, update / config.safe_warmup)
    total = (config.safe_weight * ramp * l_safe + config.wall_weight * l_wall
             + config.imitation_weight * l_imit)
    stats = {"losses/recovery": total.item(), "losses/recovery_safe": l_safe.item(),
             "losses/recovery_wall": l_wall.item(), "losses/recovery_imit": l_imit.item()}
    return total, stats
