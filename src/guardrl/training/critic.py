"""The dual-head safety critic: networks, losses, trainer, checkpoints and metrics.

This module implements thesis Sec. 4.3. Given a safety feature vector ``phi`` (dim F)
and an action ``a`` (dim A), the critic predicts

* a *hard* head: the probability that a hard constraint is violated from here on
  (a discounted reachability probability, trained with a clipped Bellman target,
  Eq. 4.8), and
* a *soft* head: the expected discounted sum of soft costs (Eq. 4.9).

Two independent Q networks (a twin) are combined pessimistically: the hard risk uses the
larger of the two logits (Eq. 4.6) and the soft cost the smaller of the two soft outputs
(Eq. 4.7). A separate state-value network ``V`` is
fitted to the target twin by expectile regression (Eq. 4.11), in the style of implicit
Q-learning, and ``V(s')`` supplies the bootstrap in the Q targets, so no action is ever
sampled at ``s'``. Hyperparameter defaults follow Table B.1.

Everything the guard needs at run time (:class:`SafetyCritic`, :func:`load_critic`) works
without the trainer; the pure loss and target functions take tensors and hold no state so
they can be tested by hand.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from guardrl._version import __version__
from guardrl.errors import ArtifactError, ConfigError, InvalidInputError
from guardrl.io import atomic_torch_save, to_jsonable

__all__ = [
    "CHECKPOINT_FORMAT",
    "TRANSITION_KEYS",
    "CriticConfig",
    "CriticStats",
    "CriticTrainer",
    "QNet",
    "SafetyCritic",
    "TransitionBatch",
    "TwinQ",
    "ValueNet",
    "auroc",
    "calibration",
    "expectile_loss",
    "hard_target",
    "load_critic",
    "q_loss",
    "save_critic",
    "soft_target",
    "v_loss",
]

CHECKPOINT_FORMAT = "guardrl.critic"
"""Value of the ``format`` key that marks a file as a guardrl critic checkpoint."""

TRANSITION_KEYS: tuple[str, ...] = (
    "features",
    "actions",
    "next_features",
    "hard",
    "soft",
    "terminal",
)
"""Keys of the transition arrays the trainer reads (see :class:`TransitionBatch`)."""


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CriticConfig:
    """Architecture and training hyperparameters of the safety critic (Table B.1)."""

    feature_dim: int
    """Dimension F of the safety feature vector phi."""
    action_dim: int
    """Dimension A of the action vector a."""
    hidden_dim: int = 256
    """Width of every hidden layer of the Q and V networks."""
    hidden_layers: int = 2
    """Number of hidden ReLU layers in each network."""
    hard_discount: float = 0.99
    """Discount gamma_H of the hard (reachability) Bellman target, Eq. 4.8; in (0, 1)."""
    soft_discount: float = 0.95
    """Discount gamma_S of the soft-cost Bellman target, Eq. 4.9; in (0, 1)."""
    hard_expectile: float = 0.8
    """Expectile tau_H used to fit V_H to the target hard risk, Eq. 4.11; in (0, 1)."""
    soft_expectile: float = 0.7
    """Expectile tau_S used to fit V_S to the target soft cost, Eq. 4.11; in (0, 1)."""
    soft_weight: float = 1.0
    """Weight beta_S of the soft terms in the Q and V losses, Eqs. 4.10-4.11; >= 0."""
    target_ema: float = 0.005
    """EMA rate tau_ema of the target twin: theta_tgt <- (1 - tau) theta_tgt + tau theta."""
    hard_positive_weight: float = 5.0
    """BCE weight w_H+ of samples with c_hard = 1 in the Q loss, Eq. 4.10; > 0."""
    learning_rate: float = 3e-4
    """Adam learning rate of the Q and V networks; > 0."""
    batch_size: int = 256
    """Minibatch size, sampled uniformly with replacement; >= 1."""
    steps: int = 20000
    """Number of gradient updates :meth:`CriticTrainer.fit` runs by default; >= 1."""
    seed: int = 0
    """Seed of the network initialisation and the default minibatch sampler; >= 0."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first field that is out of range."""
        for name in (
            "feature_dim",
            "action_dim",
            "hidden_dim",
            "hidden_layers",
            "batch_size",
            "steps",
        ):
            _check_int(name, getattr(self, name), minimum=1)
        _check_int("seed", self.seed, minimum=0)
        for name in ("hard_discount", "soft_discount", "hard_expectile", "soft_expectile"):
            _check_float(
                name, getattr(self, name), low=0.0, high=1.0, low_open=True, high_open=True
            )
        _check_float("target_ema", self.target_ema, low=0.0, high=1.0, low_open=True)
        _check_float("soft_weight", self.soft_weight, low=0.0)
        _check_float("hard_positive_weight", self.hard_positive_weight, low=0.0, low_open=True)
        _check_float("learning_rate", self.learning_rate, low=0.0, low_open=True)


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"CriticConfig.{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ConfigError(f"CriticConfig.{name} must be >= {minimum}, got {value}")


def _check_float(
    name: str,
    value: object,
    low: float,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"CriticConfig.{name} must be a number, got {value!r}")
    v = float(value)
    too_low = v <= low if low_open else v < low
    too_high = v >= high if high_open else v > high
    if not math.isfinite(v) or too_low or too_high:
        left = "(" if low_open else "["
        right = ")" if high_open or math.isinf(high) else "]"
        raise ConfigError(f"CriticConfig.{name} must be in {left}{low:g}, {high:g}{right}, got {v}")


# --------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------


def mlp(in_dim: int, hidden_dim: int, hidden_layers: int, out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(hidden_layers):
        layers += [nn.Linear(width, hidden_dim), nn.ReLU()]
        width = hidden_dim
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class QNet(nn.Module):
    """One Q network: MLP on ``[phi, a]`` with a hard logit and a softplus soft output."""

    def __init__(
        self, feature_dim: int, action_dim: int, hidden_dim: int, hidden_layers: int
    ) -> None:
        super().__init__()
        self.net = mlp(feature_dim + action_dim, hidden_dim, hidden_layers, 2)

    @property
    def head(self) -> nn.Linear:
        """The last linear layer (outputs: hard logit, raw soft value)."""
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        return last

    def forward(self, phi: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """Return ``(q_H logit, q_S = softplus(raw))``, each of shape (B,)."""
        out = self.net(torch.cat([phi, a], dim=-1))
        return out[..., 0], F.softplus(out[..., 1])


class TwinQ(nn.Module):
    """Two independent :class:`QNet` s; outputs are stacked along a leading axis of size 2."""

    def __init__(
        self, feature_dim: int, action_dim: int, hidden_dim: int, hidden_layers: int
    ) -> None:
        super().__init__()
        self.q1 = QNet(feature_dim, action_dim, hidden_dim, hidden_layers)
        self.q2 = QNet(feature_dim, action_dim, hidden_dim, hidden_layers)

    def forward(self, phi: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """Return ``(hard_logits, soft_values)``, each of shape (2, B)."""
        h1, s1 = self.q1(phi, a)
        h2, s2 = self.q2(phi, a)
        return torch.stack([h1, h2]), torch.stack([s1, s2])


class ValueNet(nn.Module):
    """State-value MLP on ``phi``: ``V_H = sigmoid(out0)``, ``V_S = softplus(out1)``."""

    def __init__(self, feature_dim: int, hidden_dim: int, hidden_layers: int) -> None:
        super().__init__()
        self.net = mlp(feature_dim, hidden_dim, hidden_layers, 2)

    def forward(self, phi: Tensor) -> tuple[Tensor, Tensor]:
        """Return ``(V_H, V_S)``, each of shape (B,)."""
        out = self.net(phi)
        return torch.sigmoid(out[..., 0]), F.softplus(out[..., 1])


def _combine(hard_logits: Tensor, soft_values: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Pessimistic twin combination (Eqs. 4.6-4.7) and the hard-head disagreement."""
    hard_risk = torch.sigmoid(hard_logits.max(dim=0).values)
    soft_cost = soft_values.min(dim=0).values
    probs = torch.sigmoid(hard_logits)
    disagreement = (probs[0] - probs[1]).abs()
    return hard_risk, soft_cost, disagreement


class SafetyCritic(nn.Module):
    """Dual-head safety critic: twin Q, its EMA target and the value network (Sec. 4.3).

    All query methods take float tensors ``phi`` of shape (B, F) and ``a`` of shape (B, A)
    and return tensors of shape (B,). They do not switch off autograd; wrap calls in
    :func:`torch.no_grad` at run time.
    """

    def __init__(self, config: CriticConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(c.seed)
            self.q = TwinQ(c.feature_dim, c.action_dim, c.hidden_dim, c.hidden_layers)
            self.v = ValueNet(c.feature_dim, c.hidden_dim, c.hidden_layers)
        self.q_target = copy.deepcopy(self.q)
        self.q_target.requires_grad_(False)

    @property
    def device(self) -> torch.device:
        """Device the parameters live on."""
        return next(self.parameters()).device

    def _check(self, phi: Tensor, a: Tensor | None = None) -> None:
        f = self.config.feature_dim
        if phi.ndim != 2 or phi.shape[1] != f:
            raise InvalidInputError(f"phi: expected shape (B, {f}), got {tuple(phi.shape)}")
        if a is not None:
            n = self.config.action_dim
            if a.ndim != 2 or a.shape[1] != n or a.shape[0] != phi.shape[0]:
                raise InvalidInputError(
                    f"a: expected shape ({phi.shape[0]}, {n}), got {tuple(a.shape)}"
                )

    def evaluate(self, phi: Tensor, a: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Return ``(Q̂_H, Q̂_S, û_H)`` from one pass of the online twin.

        ``Q̂_H = sigmoid(max_i q_Hi)`` (Eq. 4.6), ``Q̂_S = min_i q_Si`` (Eq. 4.7) and
        ``û_H = |sigmoid(q_H1) - sigmoid(q_H2)|``, the twin disagreement on the hard head.
        """
        self._check(phi, a)
        return _combine(*self.q(phi, a))

    def hard_risk(self, phi: Tensor, a: Tensor) -> Tensor:
        """Pessimistic hard risk ``Q̂_H = sigmoid(max(q_H1, q_H2))`` (Eq. 4.6)."""
        return self.evaluate(phi, a)[0]

    def soft_cost(self, phi: Tensor, a: Tensor) -> Tensor:
        """Soft cost ``Q̂_S = min(q_S1, q_S2)`` (Eq. 4.7)."""
        return self.evaluate(phi, a)[1]

    def hard_disagreement(self, phi: Tensor, a: Tensor) -> Tensor:
        """Twin disagreement ``û_H = |sigmoid(q_H1) - sigmoid(q_H2)|``."""
        return self.evaluate(phi, a)[2]

    def target_values(self, phi: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """Return ``(Q̂_H, Q̂_S)`` of the EMA target twin (Eqs. 4.6-4.7 on theta_tgt)."""
        self._check(phi, a)
        hard_risk, soft_cost, _ = _combine(*self.q_target(phi, a))
        return hard_risk, soft_cost

    def target_hard_risk(self, phi: Tensor, a: Tensor) -> Tensor:
        """Hard risk of the target twin, ``sigmoid(max_i q_Hi^tgt)`` (Eq. 4.6)."""
        return self.target_values(phi, a)[0]

    def target_soft_cost(self, phi: Tensor, a: Tensor) -> Tensor:
        """Soft cost of the target twin, ``min_i q_Si^tgt`` (Eq. 4.7)."""
        return self.target_values(phi, a)[1]

    def value(self, phi: Tensor) -> tuple[Tensor, Tensor]:
        """Return ``(V_H(phi), V_S(phi))`` of the value network."""
        self._check(phi)
        v_hard, v_soft = self.v(phi)
        return v_hard, v_soft

    @torch.no_grad()
    def update_target(self, tau: float | None = None) -> None:
        """EMA update of the target twin: ``theta_tgt <- (1 - tau) theta_tgt + tau theta``.

        ``tau`` defaults to ``config.target_ema``; ``tau = 1`` copies the online twin.
        """
        t = self.config.target_ema if tau is None else float(tau)
        if not 0.0 <= t <= 1.0:
            raise ConfigError(f"update_target: tau must be in [0, 1], got {t}")
        for p_tgt, p in zip(self.q_target.parameters(), self.q.parameters(), strict=True):
            p_tgt.lerp_(p, t)


# --------------------------------------------------------------------------------------
# Pure losses and targets
# --------------------------------------------------------------------------------------


def expectile_loss(u: Tensor, tau: float) -> Tensor:
    """Asymmetric squared loss ``L²_tau(u) = mean(|tau - 1[u < 0]| · u²)``.

    Used in Eq. 4.11 with ``u = target - V``; for ``tau > 0.5`` under-estimates are
    penalised more, so ``V`` tracks an upper expectile of the target.
    """
    weight = torch.abs(tau - (u < 0).to(u.dtype))
    return (weight * u.square()).mean()


def hard_target(c_hard: Tensor, terminal: Tensor, next_v_hard: Tensor, gamma: float) -> Tensor:
    """Hard (reachability) target, Eq. 4.8.

    ``y_H = clip(c_H + (1 - c_H)(1 - d) · gamma_H · V_H(s'), 0, 1)``: a violation now gives
    1, a terminal step without violation gives ``c_H``, otherwise the discounted risk of
    the next state.
    """
    y = c_hard + (1.0 - c_hard) * (1.0 - terminal) * gamma * next_v_hard
    return y.clamp(0.0, 1.0)


def soft_target(c_soft: Tensor, terminal: Tensor, next_v_soft: Tensor, gamma: float) -> Tensor:
    """Soft-cost target, Eq. 4.9: ``y_S = c_S + (1 - d) · gamma_S · V_S(s')``."""
    return c_soft + (1.0 - terminal) * gamma * next_v_soft


def _stack2(x: Tensor | Sequence[Tensor], name: str) -> Tensor:
    t = x if isinstance(x, Tensor) else torch.stack(list(x))
    if t.ndim != 2 or t.shape[0] != 2:
        raise InvalidInputError(f"{name}: expected shape (2, B), got {tuple(t.shape)}")
    return t


def q_loss(
    hard_logits: Tensor | Sequence[Tensor],
    soft_values: Tensor | Sequence[Tensor],
    y_hard: Tensor,
    y_soft: Tensor,
    soft_weight: float,
    positive_weight: float,
    c_hard: Tensor,
) -> Tensor:
    """Twin Q loss, Eq. 4.10.

    ``L_Q = sum_{i=1,2} [ mean_b w_b · BCE(q_Hi, y_H) + beta_S · mean_b (q_Si - y_S)² ]``
    with ``w_b = w_H+`` where ``c_hard = 1`` and 1 elsewhere. ``hard_logits`` and
    ``soft_values`` have shape (2, B) or are a pair of (B,) tensors; ``y_hard`` may be a
    soft label in [0, 1].
    """
    logits = _stack2(hard_logits, "hard_logits")
    soft = _stack2(soft_values, "soft_values")
    weight = torch.where(c_hard > 0.5, positive_weight, 1.0).to(logits.dtype)
    bce = F.binary_cross_entropy_with_logits(
        logits, y_hard.expand_as(logits), weight=weight.expand_as(logits), reduction="none"
    )
    mse = (soft - y_soft).square()
    return bce.mean(dim=1).sum() + soft_weight * mse.mean(dim=1).sum()


def v_loss(
    target_hard_risk: Tensor,
    v_hard: Tensor,
    target_soft_cost: Tensor,
    v_soft: Tensor,
    tau_h: float,
    tau_s: float,
    soft_weight: float,
) -> Tensor:
    """Value loss, Eq. 4.11: ``L_V = L²_tauH(Q̂_H^tgt - V_H) + beta_S · L²_tauS(Q̂_S^tgt - V_S)``."""
    return expectile_loss(target_hard_risk - v_hard, tau_h) + soft_weight * expectile_loss(
        target_soft_cost - v_soft, tau_s
    )


# --------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------


def _get(arrays: Mapping[str, Any] | object, key: str) -> Any:
    if isinstance(arrays, Mapping):
        if key not in arrays:
            raise InvalidInputError(
                f"transition arrays: missing key {key!r} (need {', '.join(TRANSITION_KEYS)})"
            )
        return arrays[key]
    if not hasattr(arrays, key):
        raise InvalidInputError(f"transition arrays: missing attribute {key!r}")
    return getattr(arrays, key)


@dataclass
class TransitionBatch:
    """A minibatch of transitions as float32 tensors.

    ``features``/``next_features`` are phi(s_t)/phi(s_{t+1}) (B, F), ``actions`` a_t (B, A),
    ``hard`` c_hard(s_t), ``soft`` c_soft(t) and ``terminal`` d_t, each (B,).
    """

    features: Tensor
    """phi(s_t), shape (B, F)."""
    actions: Tensor
    """a_t, shape (B, A)."""
    next_features: Tensor
    """phi(s_{t+1}), shape (B, F)."""
    hard: Tensor
    """Hard violation indicator c_hard(s_t) in {0, 1}, shape (B,)."""
    soft: Tensor
    """Soft cost c_soft(t) >= 0, shape (B,)."""
    terminal: Tensor
    """Termination flag d_t in {0, 1}, shape (B,)."""

    def __post_init__(self) -> None:
        b = self.features.shape[0] if self.features.ndim == 2 else -1
        for name, ndim in (
            ("features", 2),
            ("actions", 2),
            ("next_features", 2),
            ("hard", 1),
            ("soft", 1),
            ("terminal", 1),
        ):
            t = getattr(self, name)
            if t.ndim != ndim or t.shape[0] != b:
                want = "(B, ·)" if ndim == 2 else "(B,)"
                raise InvalidInputError(
                    f"TransitionBatch.{name}: expected shape {want} with B = {b}, "
                    f"got {tuple(t.shape)}"
                )
        if self.next_features.shape != self.features.shape:
            raise InvalidInputError(
                f"TransitionBatch.next_features: expected shape {tuple(self.features.shape)}, "
                f"got {tuple(self.next_features.shape)}"
            )

    def __len__(self) -> int:
        return int(self.features.shape[0])

    @classmethod
    def from_numpy(
        cls,
        arrays: Mapping[str, Any] | object,
        indices: np.ndarray | Sequence[int] | None = None,
        device: torch.device | str | None = None,
    ) -> TransitionBatch:
        """Build a batch from a mapping (or object with attributes) of numpy arrays.

        ``indices`` selects rows (all rows when ``None``); values are cast to float32.
        """
        tensors: dict[str, Tensor] = {}
        for key in TRANSITION_KEYS:
            arr = np.asarray(_get(arrays, key))
            if indices is not None:
                arr = arr[np.asarray(indices)]
            tensors[key] = torch.as_tensor(np.asarray(arr, dtype=np.float32), device=device)
        return cls(**tensors)

    def take(self, indices: Tensor) -> TransitionBatch:
        """Rows ``indices`` of every field (indices on the same device as the data)."""
        return TransitionBatch(**{k: getattr(self, k)[indices] for k in TRANSITION_KEYS})

    def to(self, device: torch.device | str) -> TransitionBatch:
        """Copy of the batch on ``device``."""
        return TransitionBatch(**{k: getattr(self, k).to(device) for k in TRANSITION_KEYS})


def _validate_arrays(arrays: Mapping[str, Any] | object, config: CriticConfig) -> int:
    """Check shapes, dtypes and finiteness of transition arrays; return their length N."""
    feats = np.asarray(_get(arrays, "features"))
    if feats.ndim != 2 or feats.shape[1] != config.feature_dim:
        raise InvalidInputError(
            f"features: expected shape (N, {config.feature_dim}), got {feats.shape}"
        )
    n = feats.shape[0]
    if n == 0:
        raise InvalidInputError("features: expected at least one transition, got N = 0")
    shapes: dict[str, tuple[int, ...]] = {
        "features": (n, config.feature_dim),
        "actions": (n, config.action_dim),
        "next_features": (n, config.feature_dim),
        "hard": (n,),
        "soft": (n,),
        "terminal": (n,),
    }
    for key, shape in shapes.items():
        arr = np.asarray(_get(arrays, key))
        if arr.shape != shape:
            raise InvalidInputError(f"{key}: expected shape {shape}, got {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise InvalidInputError(f"{key}: expected a numeric array, got dtype {arr.dtype}")
        arr = arr.astype(np.float64, copy=False)
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[:3].tolist()
            raise InvalidInputError(f"{key}: expected finite values, got NaN/inf at {bad}")
        if key in ("hard", "terminal") and (arr.min() < 0.0 or arr.max() > 1.0):
            raise InvalidInputError(
                f"{key}: expected values in [0, 1], got range [{arr.min()}, {arr.max()}]"
            )
        if key == "soft" and arr.min() < 0.0:
            raise InvalidInputError(f"soft: expected non-negative costs, got min {arr.min()}")
    return n


# --------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CriticStats:
    """Scalars from one :meth:`CriticTrainer.update`."""

    q_loss: float
    """Twin Q loss L_Q (Eq. 4.10) before the step."""
    v_loss: float
    """Value loss L_V (Eq. 4.11) before the step."""
    hard_risk_mean: float
    """Batch mean of the online hard risk Q̂_H(s, a) (Eq. 4.6)."""
    soft_cost_mean: float
    """Batch mean of the online soft cost Q̂_S(s, a) (Eq. 4.7)."""
    hard_target_mean: float
    """Batch mean of the hard target y_H (Eq. 4.8)."""
    soft_target_mean: float
    """Batch mean of the soft target y_S (Eq. 4.9)."""

    def as_log(self) -> dict[str, float]:
        """Flat metric dict: losses under ``losses/``, batch means under ``charts/``."""
        return {
            "losses/q_loss": self.q_loss,
            "losses/v_loss": self.v_loss,
            "charts/hard_risk_mean": self.hard_risk_mean,
            "charts/soft_cost_mean": self.soft_cost_mean,
            "charts/hard_target_mean": self.hard_target_mean,
            "charts/soft_target_mean": self.soft_target_mean,
        }


class CriticTrainer:
    """Offline trainer of a :class:`SafetyCritic` (Sec. 4.3, Eqs. 4.8-4.11).

    Holds one Adam optimiser for the twin Q and one for V (learning rate from the config).
    ``config`` defaults to ``critic.config``; its architecture fields must match the
    critic's.
    """

    def __init__(self, critic: SafetyCritic, config: CriticConfig | None = None) -> None:
        cfg = critic.config if config is None else config
        for name in ("feature_dim", "action_dim", "hidden_dim", "hidden_layers"):
            if getattr(cfg, name) != getattr(critic.config, name):
                raise ConfigError(
                    f"CriticTrainer: config.{name} = {getattr(cfg, name)} does not match the "
                    f"critic's {getattr(critic.config, name)}"
                )
        self.critic = critic
        self.config = cfg
        self.q_optimizer = torch.optim.Adam(critic.q.parameters(), lr=cfg.learning_rate)
        self.v_optimizer = torch.optim.Adam(critic.v.parameters(), lr=cfg.learning_rate)
        self.num_updates = 0

    @torch.no_grad()
    def compute_targets(self, batch: TransitionBatch) -> tuple[Tensor, Tensor]:
        """Targets ``(y_H, y_S)`` of Eqs. 4.8-4.9 from the current ``V(s')``, without grad."""
        next_v_hard, next_v_soft = self.critic.value(batch.next_features)
        cfg = self.config
        y_hard = hard_target(batch.hard, batch.terminal, next_v_hard, cfg.hard_discount)
        y_soft = soft_target(batch.soft, batch.terminal, next_v_soft, cfg.soft_discount)
        return y_hard, y_soft

    def compute_q_loss(
        self, batch: TransitionBatch, y_hard: Tensor, y_soft: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Return ``(L_Q, Q̂_H, Q̂_S)`` for the online twin (Eq. 4.10); grads reach only q."""
        self.critic._check(batch.features, batch.actions)
        hard_logits, soft_values = self.critic.q(batch.features, batch.actions)
        loss = q_loss(
            hard_logits,
            soft_values,
            y_hard.detach(),
            y_soft.detach(),
            self.config.soft_weight,
            self.config.hard_positive_weight,
            batch.hard,
        )
        hard_risk, soft_cost, _ = _combine(hard_logits.detach(), soft_values.detach())
        return loss, hard_risk, soft_cost

    def compute_v_loss(self, batch: TransitionBatch) -> Tensor:
        """Return ``L_V`` (Eq. 4.11) against the target twin at (s, a); grads reach only v."""
        with torch.no_grad():
            tgt_hard, tgt_soft = self.critic.target_values(batch.features, batch.actions)
        v_hard, v_soft = self.critic.value(batch.features)
        cfg = self.config
        return v_loss(
            tgt_hard,
            v_hard,
            tgt_soft,
            v_soft,
            cfg.hard_expectile,
            cfg.soft_expectile,
            cfg.soft_weight,
        )

    def update(self, batch: TransitionBatch) -> CriticStats:
        """One update: targets, a Q step, a V step, then the EMA target update."""
        device = self.critic.device
        if batch.features.device != device:
            batch = batch.to(device)
        y_hard, y_soft = self.compute_targets(batch)

        loss_q, hard_risk, soft_cost = self.compute_q_loss(batch, y_hard, y_soft)
        self.q_optimizer.zero_grad(set_to_none=True)
        loss_q.backward()
        self.q_optimizer.step()

        loss_v = self.compute_v_loss(batch)
        self.v_optimizer.zero_grad(set_to_none=True)
        loss_v.backward()
        self.v_optimizer.step()

        self.critic.update_target(self.config.target_ema)
        self.num_updates += 1
        values = torch.stack(
            [
                loss_q.detach(),
                loss_v.detach(),
                hard_risk.mean(),
                soft_cost.mean(),
                y_hard.mean(),
                y_soft.mean(),
            ]
        ).tolist()
        return CriticStats(*values)

    def fit(
        self,
        arrays: Mapping[str, np.ndarray] | object,
        steps: int | None = None,
        rng: np.random.Generator | None = None,
        log_fn: Callable[[int, dict[str, float]], None] | None = None,
        log_every: int = 500,
        progress: bool = True,
    ) -> list[CriticStats]:
        """Run ``steps`` updates on uniform minibatches drawn with replacement.

        ``arrays`` holds ``features`` (N, F), ``actions`` (N, A), ``next_features`` (N, F),
        ``hard``, ``soft`` and ``terminal`` (N,), all finite (else
        :class:`InvalidInputError` naming the key). ``steps`` defaults to ``config.steps``
        and ``rng`` to ``np.random.default_rng(config.seed)``. Every ``log_every`` updates,
        and after the last one, the stats are appended to the returned list and passed to
        ``log_fn(step, stats.as_log())``, where ``step`` counts
        all updates this trainer has made (so successive ``fit`` calls continue the count).
        """
        cfg = self.config
        n_steps = cfg.steps if steps is None else steps
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 0:
            raise ConfigError(f"fit: steps must be an integer >= 0, got {n_steps!r}")
        if isinstance(log_every, bool) or not isinstance(log_every, int) or log_every < 1:
            raise ConfigError(f"fit: log_every must be an integer >= 1, got {log_every!r}")
        n = _validate_arrays(arrays, cfg)
        gen = np.random.default_rng(cfg.seed) if rng is None else rng
        data = TransitionBatch.from_numpy(arrays, device=self.critic.device)

        logged: list[CriticStats] = []
        bar = tqdm(
            range(1, n_steps + 1),
            desc="critic",
            disable=not progress,
            dynamic_ncols=True,
            leave=False,
        )
        for step in bar:
            idx = torch.as_tensor(
                gen.integers(0, n, size=cfg.batch_size), device=data.features.device
            )
            stats = self.update(data.take(idx))
            if step % 10 == 0 or step == n_steps:
                bar.set_postfix(q=f"{stats.q_loss:.4f}", v=f"{stats.v_loss:.4f}", refresh=False)
            if step % log_every == 0 or step == n_steps:
                logged.append(stats)
                if log_fn is not None:
                    log_fn(self.num_updates, stats.as_log())
        bar.close()
        return logged


# --------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------


def save_critic(
    path: Path | str, critic: SafetyCritic, extra: dict[str, Any] | None = None
) -> None:
    """Write ``critic`` (config, q, v, q_target weights) and ``extra`` to ``path`` atomically.

    ``extra`` is stored as plain JSON-like values (numpy values become lists/scalars) so the
    file loads with ``torch.load(weights_only=True)``.
    """
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": __version__,
        "config": dataclasses.asdict(critic.config),
        "q": _cpu_state(critic.q),
        "v": _cpu_state(critic.v),
        "q_target": _cpu_state(critic.q_target),
        "extra": to_jsonable(extra) if extra is not None else None,
    }
    atomic_torch_save(Path(path), payload)


def _cpu_state(module: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def load_critic(
    path: Path | str, map_location: torch.device | str = "cpu"
) -> tuple[SafetyCritic, dict[str, Any]]:
    """Load a checkpoint written by :func:`save_critic`; return ``(critic, extra)``.

    Raises :class:`ArtifactError` when the file is missing, truncated or unreadable, or
    not a guardrl critic checkpoint. ``extra`` is ``{}`` when none was saved.
    """
    path = Path(path)
    if not path.exists():
        raise ArtifactError(f"no critic checkpoint at {path}; run `guardrl train-critic` first")
    if not path.is_file():
        raise ArtifactError(f"critic checkpoint {path} is not a file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file
        raise ArtifactError(
            f"critic checkpoint {path} is truncated or not a torch file "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
            "re-run `guardrl train-critic`"
        ) from exc
    if not isinstance(payload, dict):
        raise ArtifactError(
            f"{path} is not a guardrl critic checkpoint: found a {type(payload).__name__}, "
            "expected a dict"
        )
    found = payload.get("format")
    if found != CHECKPOINT_FORMAT:
        what = "no 'format' key" if "format" not in payload else f"format {found!r}"
        keys = ", ".join(sorted(map(str, payload))[:8])
        raise ArtifactError(
            f"{path} is not a guardrl critic checkpoint: found {what} (keys: {keys}), "
            f"expected format {CHECKPOINT_FORMAT!r}"
        )
    try:
        config = CriticConfig(**payload["config"])
        critic = SafetyCritic(config)
        critic.q.load_state_dict(payload["q"])
        critic.v.load_state_dict(payload["v"])
        critic.q_target.load_state_dict(payload["q_target"])
    except (KeyError, TypeError, ConfigError, RuntimeError) as exc:
        raise ArtifactError(
            f"critic checkpoint {path} (version {payload.get('version')!r}) is inconsistent: "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    critic.to(map_location)
    extra = payload.get("extra")
    return critic, dict(extra) if isinstance(extra, dict) else {}


# --------------------------------------------------------------------------------------
# Evaluation metrics
# --------------------------------------------------------------------------------------


def _as_1d(name: str, x: np.ndarray | Sequence[float]) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise InvalidInputError(f"{name}: expected a 1-D array, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise InvalidInputError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name}: expected finite values, got NaN/inf")
    return arr


def _rankdata(x: np.ndarray) -> np.ndarray:
    """1-based ranks with ties given their average rank."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    avg = np.cumsum(counts) - (counts - 1) / 2.0
    return avg[inverse]


def auroc(scores: np.ndarray | Sequence[float], labels: np.ndarray | Sequence[float]) -> float:
    """Area under the ROC curve via the Mann-Whitney U statistic, ties counted as 1/2.

    ``labels`` must be binary (0/1 or bool) and hold both classes, else
    :class:`InvalidInputError`.
    """
    s = _as_1d("scores", scores)
    y = _as_1d("labels", labels)
    if s.shape != y.shape:
        raise InvalidInputError(f"labels: expected shape {s.shape} to match scores, got {y.shape}")
    if not np.all((y == 0) | (y == 1)):
        raise InvalidInputError("labels: expected binary values 0/1")
    n_pos = int(y.sum())
    n_neg = y.size - n_pos
    if n_pos == 0 or n_neg == 0:
        raise InvalidInputError(
            f"labels: AUROC needs both classes, got {n_pos} positive and {n_neg} negative"
        )
    ranks = _rankdata(s)
    u = ranks[y == 1].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def calibration(
    probs: np.ndarray | Sequence[float], labels: np.ndarray | Sequence[float], n_bins: int = 10
) -> dict[str, Any]:
    """Reliability table on ``n_bins`` equal-width bins of [0, 1] and the ECE.

    Returns ``bin_edges`` (n_bins + 1), per-bin ``counts``, ``mean_predicted`` and
    ``observed`` frequency (NaN for empty bins), and
    ``ece = sum_b (n_b / N) |mean_predicted_b - observed_b|``. The last bin includes 1.
    """
    p = _as_1d("probs", probs)
    y = _as_1d("labels", labels)
    if p.shape != y.shape:
        raise InvalidInputError(f"labels: expected shape {p.shape} to match probs, got {y.shape}")
    if p.size == 0:
        raise InvalidInputError("probs: expected at least one value, got none")
    if p.min() < 0.0 or p.max() > 1.0:
        raise InvalidInputError(f"probs: expected values in [0, 1], got [{p.min()}, {p.max()}]")
    if y.min() < 0.0 or y.max() > 1.0:
        raise InvalidInputError(f"labels: expected values in [0, 1], got [{y.min()}, {y.max()}]")
    if isinstance(n_bins, bool) or not isinstance(n_bins, int) or n_bins < 1:
        raise InvalidInputError(f"n_bins: expected an integer >= 1, got {n_bins!r}")
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    idx = np.clip(np.floor(p * n_bins).astype(np.int64), 0, n_bins - 1)
    counts = np.bincount(idx, minlength=n_bins)
    sum_p = np.bincount(idx, weights=p, minlength=n_bins)
    sum_y = np.bincount(idx, weights=y, minlength=n_bins)
    nonempty = counts > 0
    mean_p = np.full(n_bins, np.nan)
    obs = np.full(n_bins, np.nan)
    mean_p[nonempty] = sum_p[nonempty] / counts[nonempty]
    obs[nonempty] = sum_y[nonempty] / counts[nonempty]
    ece = float(np.sum(counts[nonempty] / p.size * np.abs(mean_p[nonempty] - obs[nonempty])))
    return {
        "bin_edges": edges.tolist(),
        "counts": counts.astype(int).tolist(),
        "mean_predicted": mean_p.tolist(),
        "observed": obs.tolist(),
        "ece": ece,
        "n": int(p.size),
    }
