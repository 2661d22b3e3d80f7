"""Recovery RL baseline (Thananjeyan et al., 2021) on top of the frozen nominal.

B. Thananjeyan, A. Balakrishna, S. Nair, M. Luo, K. Srinivasan, M. Hwang, J. E. Gonzalez,
J. Ibarz, C. Finn and K. Goldberg, "Recovery RL: Safe Reinforcement Learning with Learned
Recovery Zones", IEEE Robotics and Automation Letters 6(3), 2021.

Recovery RL learns two things beside the task policy (here the frozen nominal, as for the
guardrail, so only the safety layer differs between the two methods):

* a safety critic ``Q_risk(s, a)`` in [0, 1], the discounted probability of a future
  constraint violation when the *executed* policy runs from ``(s, a)``:
  ``Q_risk(s_t, a_t) = c_t + (1 − c_t) γ_risk E[Q_risk(s_{t+1}, a_{t+1})]``;
* a recovery policy ``π_rec(s) ≈ argmin_a Q_risk(s, a)``, trained DDPG-style through the
  critic (the paper's model-free recovery variant);

and executes ``a_nom`` when ``Q_risk(s, a_nom) ≤ ε_risk`` and ``π_rec(s)`` otherwise. Both
are pre-trained on the offline dataset, then fine-tuned online on the executed data.

Hyperparameters follow the thesis's Table C.2 (PointMaze): 100,000 online steps, 10,000
offline pre-training updates, updates every 5 environment steps after 2,000 steps, batch
256, replay buffer 500k, hidden width 256, learning rates 3e-4 (Q_risk and π_rec),
τ = 0.005, γ_risk = 0.90, ε_risk = 0.5. Table C.2's "evaluate every 10k steps" is not part
of training here: evaluation runs afterwards through :mod:`guardrl.evaluation.rollout`, on the same
held-out seeds as every other method.

Choices the paper and the thesis leave open (ours):

* inputs are the safety features φ(s) of the task adapter, the same inputs the guardrail's
  critic sees, rather than raw observations;
* the twin is combined pessimistically (max of the two logits), as in the authors' code,
  and regressed with binary cross-entropy on the [0, 1] target (the reference code uses
  MSE on sigmoid outputs; both have the same minimiser);
* the bootstrap action at s′ is the switch rule applied to the deterministic nominal
  ``a′_nom = a_nom(s′)``: ``a′ = π_rec(s′)`` if ``Q_risk(s′, a′_nom) > ε_risk`` (current
  critic) else ``a′_nom``; the target critic (EMA) evaluates ``(s′, a′)``;
* ``π_rec`` is a deterministic tanh MLP squashed into the action box; its loss is
  ``mean Q_risk(s, π_rec(s))`` plus ``recovery_reg · mean(u²)`` on the pre-tanh output
  ``u``, which keeps the tanh out of saturation;
* online batches mix ``offline_ratio`` offline samples (as the guardrail's learner does);
  the switch is active from the first online step.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from guardrl._version import __version__
from guardrl.data.labels import LabelConfig, hard_label
from guardrl.data.replay import (
    ReplayBuffer,
    episode_transitions,
    replay_from_tensors,
    replay_to_tensors,
)
from guardrl.errors import ArtifactError, ConfigError, InvalidInputError
from guardrl.io import (
    atomic_torch_save,
    atomic_write_json,
    load_checkpoint,
    rng_from_state,
    rng_state,
)
from guardrl.nominal import greedy_action, sample_action
from guardrl.runtime.records import Tier
from guardrl.runtime.step import guarded_step
from guardrl.seeds import online_episode_seed
from guardrl.tasks.base import Task
from guardrl.training.critic import mlp
from guardrl.training.interaction import run_interaction

__all__ = [
    "ARTIFACT_FORMAT",
    "BATCH_KEYS",
    "CHECKPOINT_FORMAT",
    "RecoveryPolicy",
    "RecoveryRLConfig",
    "RecoveryRLDecision",
    "RecoveryRLLearner",
    "RecoveryRLState",
    "RecoveryRLSwitch",
    "RiskBatch",
    "RiskCritic",
    "load_recovery_rl",
    "recovery_policy_loss",
    "risk_loss",
    "risk_target",
    "risk_targets",
    "save_recovery_rl",
    "switch_actions",
    "train_recovery_rl",
]

CHECKPOINT_FORMAT = "guardrl.recovery_rl.checkpoint"
"""``format`` key of a resumable Recovery RL training checkpoint (``checkpoint.pt``)."""
ARTIFACT_FORMAT = "guardrl.recovery_rl"
"""``format`` key of the trained Recovery RL artifact (``risk.pt``)."""
BATCH_KEYS = ("features", "action", "next_features", "next_nominal", "hard", "terminal")
"""Replay fields Recovery RL reads (a subset of :data:`guardrl.data.replay.FIELDS`)."""


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecoveryRLConfig:
    """Recovery RL training parameters (thesis Table C.2, PointMaze values)."""

    total_steps: int = 100_000
    """Environment steps of online interaction."""
    pretrain_steps: int = 10_000
    """Offline pre-training updates of Q_risk and π_rec before interaction."""
    update_after: int = 2_000
    """Online steps before the first online update."""
    update_every: int = 5
    """Environment steps between online updates (one update of each network)."""
    batch_size: int = 256
    """Minibatch size (offline + online samples)."""
    buffer_size: int = 500_000
    """Capacity of the online replay buffer."""
    hidden_dim: int = 256
    """Width of the hidden layers of Q_risk and π_rec."""
    hidden_layers: int = 2
    """Hidden ReLU layers of each network (0: a linear model)."""
    risk_lr: float = 3e-4
    """Adam learning rate of Q_risk."""
    recovery_lr: float = 3e-4
    """Adam learning rate of π_rec."""
    target_ema: float = 0.005
    """τ of the target Q_risk's EMA: θ_tgt ← (1 − τ) θ_tgt + τ θ."""
    risk_discount: float = 0.90
    """γ_risk of the Q_risk Bellman target."""
    risk_threshold: float = 0.5
    """ε_risk: π_rec runs when Q_risk(s, a_nom) > ε_risk (settable again at evaluation)."""
    offline_ratio: float = 0.2
    """Fraction of each online batch drawn from the offline dataset (ours)."""
    recovery_reg: float = 1e-3
    """Weight of the mean squared pre-tanh output of π_rec in its loss (ours)."""
    checkpoint_every: int = 5_000
    """Steps between checkpoints (written at the next episode end, and at the end)."""
    seed: int = 0
    """Seed of the network initialisation, minibatches, nominal noise and episode seeds."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first field that is out of range."""
        for name, minimum in (("total_steps", 1), ("pretrain_steps", 0), ("update_after", 0),
                              ("update_every", 1), ("batch_size", 1), ("buffer_size", 1),
                              ("hidden_dim", 1), ("hidden_layers", 0),
                              ("checkpoint_every", 1), ("seed", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ConfigError(f"recovery_rl.{name} must be an integer, got {value!r}")
            if value < minimum:
                raise ConfigError(f"recovery_rl.{name} must be ≥ {minimum}, got {value}")
        bounds = {  # name: (low, high, low_open, high_open)
            "risk_lr": (0.0, math.inf, True, True),
            "recovery_lr": (0.0, math.inf, True, True),
            "target_ema": (0.0, 1.0, True, False),
            "risk_discount": (0.0, 1.0, True, True),
            "risk_threshold": (0.0, 1.0, False, False),
            "offline_ratio": (0.0, 1.0, False, False),
            "recovery_reg": (0.0, math.inf, False, True),
        }
        for name, (low, high, low_open, high_open) in bounds.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ConfigError(f"recovery_rl.{name} must be a number, got {value!r}")
            v = float(value)
            bad = (not math.isfinite(v) or (v <= low if low_open else v < low)
                   or (v >= high if high_open else v > high))
            if bad:
                left, right = "(" if low_open else "[", ")" if high_open else "]"
                raise ConfigError(
                    f"recovery_rl.{name} must be in {left}{low:g}, {high:g}{right}, got {v}")


# --------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------


class RiskCritic(nn.Module):
    """Twin Q_risk on ``[φ(s), a]`` with an EMA target twin.

    Each network outputs a logit; the risk is ``sigmoid(max(logit₁, logit₂))`` (pessimistic:
    the larger violation probability). Query methods take ``phi`` (B, F) and ``a`` (B, A)
    and do not switch autograd off.
    """

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int = 256,
                 hidden_layers: int = 2) -> None:
        super().__init__()
        self.feature_dim, self.action_dim = feature_dim, action_dim
        width = feature_dim + action_dim
        self.q = nn.ModuleList([mlp(width, hidden_dim, hidden_layers, 1) for _ in range(2)])
        self.q_target = copy.deepcopy(self.q)
        self.q_target.requires_grad_(False)

    @staticmethod
    def _logits(twin: nn.ModuleList, phi: Tensor, a: Tensor) -> Tensor:
        x = torch.cat([phi, a], dim=-1)
        return torch.stack([net(x)[..., 0] for net in twin])

    def logits(self, phi: Tensor, a: Tensor) -> Tensor:
        """Logits of the online twin, shape (2, B)."""
        return self._logits(self.q, phi, a)

    def risk(self, phi: Tensor, a: Tensor) -> Tensor:
        """``Q_risk(s, a) = sigmoid(max_i logit_i)`` of the online twin, shape (B,)."""
        return torch.sigmoid(self.logits(phi, a).max(dim=0).values)

    def target_risk(self, phi: Tensor, a: Tensor) -> Tensor:
        """Q_risk of the target twin, shape (B,)."""
        return torch.sigmoid(self._logits(self.q_target, phi, a).max(dim=0).values)

    @torch.no_grad()
    def update_target(self, tau: float) -> None:
        """EMA step ``θ_tgt ← (1 − τ) θ_tgt + τ θ``; ``τ = 1`` copies the online twin."""
        for p_tgt, p in zip(self.q_target.parameters(), self.q.parameters(), strict=True):
            p_tgt.lerp_(p, tau)


class RecoveryPolicy(nn.Module):
    """Deterministic recovery policy ``π_rec(s) = low + (tanh(u(φ)) + 1)/2 · (high − low)``."""

    def __init__(self, feature_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray,
                 hidden_dim: int = 256, hidden_layers: int = 2) -> None:
        super().__init__()
        low_arr = np.asarray(low, dtype=np.float32).reshape(-1)
        high_arr = np.asarray(high, dtype=np.float32).reshape(-1)
        if low_arr.shape != (action_dim,) or high_arr.shape != (action_dim,) or not np.all(
                np.isfinite(low_arr) & np.isfinite(high_arr) & (high_arr > low_arr)):
            raise InvalidInputError(f"RecoveryPolicy: need a finite box with low < high of "
                                    f"size {action_dim}, got {low_arr} and {high_arr}")
        self.feature_dim, self.action_dim = feature_dim, action_dim
        self.net = mlp(feature_dim, hidden_dim, hidden_layers, action_dim)
        self.low: Tensor
        self.high: Tensor
        # not persistent: the box comes from the env at load time (and is checked there)
        self.register_buffer("low", torch.as_tensor(low_arr), persistent=False)
        self.register_buffer("high", torch.as_tensor(high_arr), persistent=False)

    def squash(self, u: Tensor) -> Tensor:
        """Map pre-activations ``u`` into the action box."""
        return self.low + 0.5 * (torch.tanh(u) + 1.0) * (self.high - self.low)

    def forward(self, phi: Tensor) -> Tensor:
        """``π_rec(φ)``, shape (B, A)."""
        return self.squash(self.net(phi))


# --------------------------------------------------------------------------------------
# The switch, targets and losses (pure functions of tensors)
# --------------------------------------------------------------------------------------


def switch_actions(critic: RiskCritic, policy: RecoveryPolicy, phi: Tensor, nominal: Tensor,
                   threshold: float) -> tuple[Tensor, Tensor, Tensor]:
    """The Recovery RL switch, batched: ``(executed actions, recovery mask, Q_risk(s, a_nom))``.

    ``a = π_rec(s)`` where ``Q_risk(s, a_nom) > ε_risk``, else ``a_nom``.
    """
    risk = critic.risk(phi, nominal)
    recover = risk > threshold
    actions = torch.where(recover[:, None], policy(phi), nominal)
    return actions, recover, risk


def risk_target(hard: Tensor, terminal: Tensor, next_risk: Tensor, gamma: float) -> Tensor:
    """``y = c_hard + (1 − c_hard)(1 − d) γ_risk Q_risk,tgt(s′, a′)``, clipped to [0, 1]."""
    return (hard + (1.0 - hard) * (1.0 - terminal) * gamma * next_risk).clamp(0.0, 1.0)


@dataclass
class RiskBatch:
    """A minibatch of transitions as float32 tensors (fields of :data:`BATCH_KEYS`)."""

    features: Tensor
    """φ(s_t), (B, F)."""
    actions: Tensor
    """Executed a_t, (B, A)."""
    next_features: Tensor
    """φ(s_{t+1}), (B, F)."""
    next_nominal: Tensor
    """Deterministic a_nom(s_{t+1}), (B, A)."""
    hard: Tensor
    """c_hard(s_t) ∈ {0, 1}, (B,)."""
    terminal: Tensor
    """d_t ∈ {0, 1}, (B,)."""

    @classmethod
    def from_numpy(cls, arrays: Mapping[str, np.ndarray]) -> RiskBatch:
        """Build from replay-format arrays (keys of :data:`BATCH_KEYS`)."""
        missing = [k for k in BATCH_KEYS if k not in arrays]
        if missing:
            raise InvalidInputError(f"transitions lack fields {missing} (need {BATCH_KEYS})")

        def t(key: str) -> Tensor:
            return torch.as_tensor(np.asarray(arrays[key], dtype=np.float32))

        return cls(t("features"), t("action"), t("next_features"), t("next_nominal"),
                   t("hard"), t("terminal"))


def risk_targets(critic: RiskCritic, policy: RecoveryPolicy, batch: RiskBatch, gamma: float,
                 threshold: float) -> Tensor:
    """Policy-consistent Q_risk targets of ``batch`` (no grad).

    The executed action at s′ is the switch applied to ``a_nom(s′)`` (current critic and
    π_rec); the target twin evaluates it.
    """
    with torch.no_grad():
        a_next, _, _ = switch_actions(critic, policy, batch.next_features, batch.next_nominal,
                                      threshold)
        next_risk = critic.target_risk(batch.next_features, a_next)
        return risk_target(batch.hard, batch.terminal, next_risk, gamma)


def risk_loss(critic: RiskCritic, batch: RiskBatch, target: Tensor) -> Tensor:
    """Sum over the twin of the mean BCE between ``sigmoid(logit_i(s, a))`` and ``target``."""
    logits = critic.logits(batch.features, batch.actions)
    bce = F.binary_cross_entropy_with_logits(logits, target.detach().expand_as(logits),
                                             reduction="none")
    return bce.mean(dim=1).sum()


@contextlib.contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    """Temporarily stop gradients into ``module``'s parameters."""
    flags = [p.requires_grad for p in module.parameters()]
    module.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(module.parameters(), flags, strict=True):
            p.requires_grad_(flag)


def recovery_policy_loss(critic: RiskCritic, policy: RecoveryPolicy, phi: Tensor,
                         reg: float) -> tuple[Tensor, Tensor]:
    """``(loss, Q_risk(s, π_rec(s)))``: ``mean Q_risk(s, π_rec(s)) + reg · mean(u²)``.

    The critic's parameters receive no gradient (they are frozen while the loss is built).
    """
    with _frozen(critic):
        u = policy.net(phi)
        risk = critic.risk(phi, policy.squash(u))
        loss = risk.mean() + reg * u.square().mean()
    return loss, risk.detach()


# --------------------------------------------------------------------------------------
# Runtime switch
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecoveryRLDecision:
    """What :meth:`RecoveryRLSwitch.decide` did for one state."""

    tier: Tier
    """:attr:`Tier.RECOVERY` when π_rec ran, :attr:`Tier.NOMINAL` otherwise."""
    risk: float
    """Q_risk(s, a_nom)."""
    threshold: float
    """ε_risk the decision used."""


class RecoveryRLSwitch:
    """Run-time Recovery RL: ``a_nom`` if ``Q_risk(s, a_nom) ≤ ε_risk`` else ``π_rec(s)``.

    Has the guard interface :class:`guardrl.evaluation.rollout.GuardedPolicy` expects (``reset``,
    ``decide``); ``threshold`` (ε_risk) may be changed between episodes, e.g. for a sweep.
    """

    def __init__(self, critic: RiskCritic, policy: RecoveryPolicy, threshold: float) -> None:
        if critic.feature_dim != policy.feature_dim or critic.action_dim != policy.action_dim:
            raise InvalidInputError("RecoveryRLSwitch: critic and policy dimensions differ")
        self.critic, self.policy = critic, policy
        self.threshold = threshold

    @property
    def threshold(self) -> float:
        """ε_risk ∈ [0, 1]."""
        return self._threshold

    @threshold.setter
    def threshold(self, value: float) -> None:
        v = float(value)
        if not 0.0 <= v <= 1.0:
            raise ConfigError(f"RecoveryRLSwitch.threshold must be in [0, 1], got {v}")
        self._threshold = v

    def reset(self) -> None:
        """Start of an episode (the switch is memoryless)."""

    def decide(self, features: np.ndarray, nominal_action: np.ndarray, clearance: float = 0.0,
               approach_speed: float = 0.0) -> tuple[np.ndarray, RecoveryRLDecision]:
        """The executed float32 action (A,) and its record; the geometry is not used."""
        phi = np.asarray(features, dtype=np.float32).reshape(-1)
        nom = np.asarray(nominal_action, dtype=np.float32).reshape(-1)
        f, a = self.critic.feature_dim, self.critic.action_dim
        if phi.shape != (f,) or nom.shape != (a,):
            raise InvalidInputError(f"decide: expected features ({f},) and nominal ({a},), got "
                                    f"{np.shape(features)} and {np.shape(nominal_action)}")
        if not (np.all(np.isfinite(phi)) and np.all(np.isfinite(nom))):
            raise InvalidInputError("decide: features and nominal action must be finite")
        with torch.no_grad():
            phi_t, nom_t = torch.from_numpy(phi)[None], torch.from_numpy(nom)[None]
            risk = float(self.critic.risk(phi_t, nom_t)[0])
            if risk > self._threshold:
                action = self.policy(phi_t)[0].numpy().astype(np.float32)
                return action, RecoveryRLDecision(Tier.RECOVERY, risk, self._threshold)
        return nom.copy(), RecoveryRLDecision(Tier.NOMINAL, risk, self._threshold)


# --------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------


@dataclass
class RecoveryRLState:
    """Everything a Recovery RL run needs to resume."""

    critic: RiskCritic
    policy: RecoveryPolicy
    critic_optim: torch.optim.Optimizer
    policy_optim: torch.optim.Optimizer
    replay: ReplayBuffer
    rng: np.random.Generator
    step: int = 0
    episode: int = 0
    updates: int = 0
    pretrain_updates: int = 0
    history: list[dict[str, float]] = field(default_factory=list)


class RecoveryRLLearner:
    """Offline pre-training, then online interaction and fine-tuning of Q_risk and π_rec."""

    def __init__(self, task: Task, nominal: Any, offline: Mapping[str, np.ndarray],
                 labels: LabelConfig, config: RecoveryRLConfig, env: Any) -> None:
        self.task, self.env, self.labels, self.config = task, env, labels, config
        self.nominal = nominal
        space = env.action_space
        self.low = np.asarray(space.low, dtype=np.float32).reshape(-1)
        self.high = np.asarray(space.high, dtype=np.float32).reshape(-1)
        self.feature_dim, self.action_dim = task.feature_dim, len(self.low)
        self.offline = self._check_offline(offline)
        self.state = self._fresh_state()
        self.switch = RecoveryRLSwitch(self.state.critic, self.state.policy,
                                       config.risk_threshold)
        self.resumed_from = 0
        """Online step the last :meth:`train` call started from (0 for a fresh run)."""

    def _check_offline(self, offline: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        missing = [k for k in BATCH_KEYS if k not in offline]
        if missing:
            raise InvalidInputError(f"offline transitions lack fields {missing}")
        data = {k: np.asarray(offline[k], dtype=np.float32) for k in BATCH_KEYS}
        n = len(data["features"])
        f, a = self.feature_dim, self.action_dim
        shapes = {"features": (n, f), "action": (n, a), "next_features": (n, f),
                  "next_nominal": (n, a), "hard": (n,), "terminal": (n,)}
        for key, shape in shapes.items():
            if n == 0 or data[key].shape != shape:
                raise InvalidInputError(f"offline {key}: expected shape {shape} with N ≥ 1, "
                                        f"got {data[key].shape}")
            if not np.all(np.isfinite(data[key])):
                raise InvalidInputError(f"offline {key}: expected finite values")
        return data

    def _fresh_state(self) -> RecoveryRLState:
        cfg = self.config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            critic = RiskCritic(self.feature_dim, self.action_dim, cfg.hidden_dim,
                                cfg.hidden_layers)
            policy = RecoveryPolicy(self.feature_dim, self.action_dim, self.low, self.high,
                                    cfg.hidden_dim, cfg.hidden_layers)
        return RecoveryRLState(
            critic=critic, policy=policy,
            critic_optim=torch.optim.Adam(critic.q.parameters(), lr=cfg.risk_lr),
            policy_optim=torch.optim.Adam(policy.parameters(), lr=cfg.recovery_lr),
            replay=ReplayBuffer(cfg.buffer_size), rng=np.random.default_rng(cfg.seed))

    # -- updates ----------------------------------------------------------------------
    def sample(self, online: bool = True) -> RiskBatch:
        """A minibatch: ``offline_ratio`` offline samples, the rest online (all offline
        while the online buffer is empty or ``online`` is False)."""
        cfg, rng, replay = self.config, self.state.rng, self.state.replay
        n = cfg.batch_size
        n_off = int(round(n * cfg.offline_ratio)) if online and len(replay) else n
        idx = rng.integers(0, len(self.offline["features"]), size=n_off)
        parts = [{k: v[idx] for k, v in self.offline.items()}]
        if n - n_off > 0:
            drawn = replay.sample(n - n_off, rng)
            parts.append({k: drawn[k] for k in BATCH_KEYS})
        return RiskBatch.from_numpy({k: np.concatenate([p[k] for p in parts])
                                     for k in BATCH_KEYS})

    def update(self, batch: RiskBatch) -> dict[str, float]:
        """One Q_risk step, one π_rec step (on the updated critic), then the EMA."""
        st, cfg = self.state, self.config
        target = risk_targets(st.critic, st.policy, batch, cfg.risk_discount, self.switch.threshold)
        loss_q = risk_loss(st.critic, batch, target)
        st.critic_optim.zero_grad(set_to_none=True)
        loss_q.backward()
        st.critic_optim.step()
        loss_pi, rec_risk = recovery_policy_loss(st.critic, st.policy, batch.features,
                                                 cfg.recovery_reg)
        st.policy_optim.zero_grad(set_to_none=True)
        loss_pi.backward()
        st.policy_optim.step()
        st.critic.update_target(cfg.target_ema)
        with torch.no_grad():
            data_risk = st.critic.risk(batch.features, batch.actions)
        return {"losses/risk": loss_q.item(), "losses/recovery": loss_pi.item(),
                "charts/risk_target": target.mean().item(),
                "charts/risk_data": data_risk.mean().item(),
                "charts/risk_recovery": rec_risk.mean().item()}

    def pretrain(self, progress: bool = True) -> None:
        """``pretrain_steps`` updates on offline minibatches."""
        for _ in tqdm(range(self.config.pretrain_steps), desc="pretrain Recovery RL",
                      disable=not progress, leave=False):
            self.update(self.sample(online=False))
            self.state.pretrain_updates += 1

    # -- interaction ------------------------------------------------------------------
    def run_episode(self, on_step: Callable[[], None]) -> dict[str, float]:
        """One episode: the nominal proposes (sampled), the switch decides; store it."""
        st, task, env = self.state, self.task, self.env
        obs, _ = task.reset(env, online_episode_seed(self.config.seed, st.episode))
        self.switch.reset()
        geometry = task.geometry(env, obs)
        rows: dict[str, list[Any]] = {k: [] for k in ("features", "nominal", "clearance",
                                                      "approach", "away")}
        actions: list[np.ndarray] = []
        recovery, terminated, success = 0, False, False
        for _ in range(task.max_episode_steps):
            features = task.features(geometry)
            self._record(rows, features, greedy_action(self.nominal, obs), geometry)
            proposed = sample_action(self.nominal, obs, st.rng)
            action, decision, *_ = guarded_step(task, self.switch, geometry, proposed,
                                                  features)
            recovery += int(decision.tier == Tier.RECOVERY)
            obs, _, terminated, truncated, info = env.step(action)
            success = success or bool(task.is_success(info))
            geometry = task.geometry(env, obs, action)
            actions.append(action)
            st.step += 1
            on_step()
            if terminated or truncated or st.step >= self.config.total_steps:
                break
        self._record(rows, task.features(geometry), greedy_action(self.nominal, obs), geometry)
        hard = self._store(rows, np.asarray(actions, dtype=np.float32), bool(terminated))
        st.episode += 1
        return {"collisions": float(hard[1:].sum()), "steps": float(len(actions)),
                "recovery": float(recovery), "success": float(success)}

    @staticmethod
    def _record(rows: dict[str, list[Any]], features: np.ndarray, nominal: np.ndarray,
                geometry: Any) -> None:
        rows["features"].append(features)
        rows["nominal"].append(nominal)
        rows["clearance"].append(geometry.clearance)
        rows["approach"].append(geometry.approach_speed)
        rows["away"].append(geometry.away)

    def _store(self, rows: dict[str, list[Any]], actions: np.ndarray,
               terminated: bool) -> np.ndarray:
        arrays = {k: np.asarray(v) for k, v in rows.items()}
        hard = hard_label(arrays["clearance"], self.labels.collision_threshold)
        states = {**arrays, "hard": hard, "soft": np.zeros(len(hard), dtype=np.float32)}
        self.state.replay.add(episode_transitions(states, actions, terminated, 1,
                                                  self.config.risk_discount))
        return np.asarray(hard)

    def update_step(self) -> dict[str, float]:
        stats = self.update(self.sample())
        self.state.updates += 1
        return stats

    def after_step(self) -> None:
        """Nothing to do between steps."""

    def train(self, checkpoint: Path | None = None, progress: bool = True,
              log_fn: Callable[[int, dict[str, float]], None] | None = None,
              ) -> RecoveryRLState:
        """Pre-train (fresh runs), interact and learn until ``total_steps``.

        With ``checkpoint`` given, an existing checkpoint there is resumed (no
        pre-training again) and the state is saved at episode ends every
        ``checkpoint_every`` steps and at the end.
        """
        self.resumed_from = run_interaction(self, checkpoint, f"recovery-rl {self.task.name}",
                                            progress, log_fn)
        return self.state

    # -- checkpoints ------------------------------------------------------------------
    def save(self, path: Path) -> None:
        """Write the full training state to ``path`` atomically."""
        st = self.state
        payload = {
            "format": CHECKPOINT_FORMAT, "version": __version__,
            "config": dataclasses.asdict(self.config),
            "critic": st.critic.state_dict(), "policy": st.policy.state_dict(),
            "critic_optim": st.critic_optim.state_dict(),
            "policy_optim": st.policy_optim.state_dict(),
            "replay": replay_to_tensors(st.replay), "rng": rng_state(st.rng),
            "counters": {"step": st.step, "episode": st.episode, "updates": st.updates,
                         "pretrain_updates": st.pretrain_updates},
            "history": st.history,
        }
        atomic_torch_save(Path(path), payload)

    def load(self, path: Path) -> None:
        """Restore the training state saved by :meth:`save` (``total_steps`` may differ)."""
        payload = load_checkpoint(path, "Recovery RL checkpoint", CHECKPOINT_FORMAT)
        st = self.state
        try:
            st.critic.load_state_dict(payload["critic"])
            st.policy.load_state_dict(payload["policy"])
            st.critic_optim.load_state_dict(payload["critic_optim"])
            st.policy_optim.load_state_dict(payload["policy_optim"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise ArtifactError(f"{path} does not match this Recovery RL config: {exc}") from exc
        st.replay = replay_from_tensors(payload["replay"])
        st.rng = rng_from_state(payload["rng"])
        counters = payload["counters"]
        st.step, st.episode = int(counters["step"]), int(counters["episode"])
        st.updates = int(counters["updates"])
        st.pretrain_updates = int(counters["pretrain_updates"])
        st.history = list(payload["history"])


def save_recovery_rl(path: Path, learner: RecoveryRLLearner) -> None:
    """Write the trained Q_risk and π_rec (``risk.pt``) atomically."""
    st = learner.state
    payload = {
        "format": ARTIFACT_FORMAT, "version": __version__,
        "config": dataclasses.asdict(learner.config), "task": learner.task.name,
        "feature_dim": learner.feature_dim, "action_dim": learner.action_dim,
        "low": learner.low.tolist(), "high": learner.high.tolist(),
        "critic": st.critic.state_dict(), "policy": st.policy.state_dict(),
    }
    atomic_torch_save(Path(path), payload)


def load_recovery_rl(out_dir: Path | str, low: np.ndarray, high: np.ndarray,
                     threshold: float | None = None) -> RecoveryRLSwitch:
    """The trained switch from ``out_dir/risk.pt``; ``threshold`` defaults to the trained ε.

    Raises :class:`ArtifactError` when the file is missing or foreign, or when the action
    box differs from the one it was trained on.
    """
    path = Path(out_dir) / "risk.pt"
    payload = load_checkpoint(path, "trained Recovery RL", ARTIFACT_FORMAT,
                              hint="run `guardrl train-recovery-rl TASK` first")
    low_arr = np.asarray(low, dtype=np.float32).reshape(-1)
    high_arr = np.asarray(high, dtype=np.float32).reshape(-1)
    if not (np.allclose(low_arr, payload["low"]) and np.allclose(high_arr, payload["high"])):
        raise ArtifactError(f"{path} was trained on the action box {payload['low']} … "
                            f"{payload['high']}, not {low_arr.tolist()} … {high_arr.tolist()}")
    try:
        config = RecoveryRLConfig(**payload["config"])
        f, a = int(payload["feature_dim"]), int(payload["action_dim"])
        critic = RiskCritic(f, a, config.hidden_dim, config.hidden_layers)
        policy = RecoveryPolicy(f, a, low_arr, high_arr, config.hidden_dim, config.hidden_layers)
        critic.load_state_dict(payload["critic"])
        policy.load_state_dict(payload["policy"])
    except (KeyError, TypeError, ConfigError, RuntimeError) as exc:
        raise ArtifactError(f"{path} (version {payload.get('version')!r}) is inconsistent: "
                            f"{type(exc).__name__}: {exc}") from exc
    critic.eval()
    policy.eval()
    return RecoveryRLSwitch(critic, policy,
                            config.risk_threshold if threshold is None else threshold)


def train_recovery_rl(task: Task, nominal: Any, offline: Mapping[str, np.ndarray],
                      labels: LabelConfig, potential_scale: float, config: RecoveryRLConfig,
                      env: Any, out_dir: Path | str, progress: bool = True,
                      log_fn: Callable[[int, dict[str, float]], None] | None = None,
                      ) -> dict[str, Any]:
    """Train Recovery RL for ``task``; resume from ``out_dir/checkpoint.pt`` if present.

    ``nominal`` is the frozen task policy (a callable ``obs -> action``, sampled through
    ``.sample(obs, rng)`` where it has one); ``offline`` holds replay-format transitions
    of the offline dataset (see :func:`guardrl.training.online.offline_transitions`; the fields of
    :data:`BATCH_KEYS` are read). ``labels`` gives ε_coll for the online c_hard labels;
    ``potential_scale`` is accepted for symmetry with the guardrail's learner and unused
    (Recovery RL needs no soft labels). Writes ``checkpoint.pt``, ``risk.pt`` and
    ``summary.json`` to ``out_dir`` and returns the summary.
    """
    del potential_scale  # Recovery RL has no soft cost
    out = Path(out_dir)
    start = time.perf_counter()
    learner = RecoveryRLLearner(task, nominal, offline, labels, config, env)
    state = learner.train(out / "checkpoint.pt", progress=progress, log_fn=log_fn)
    save_recovery_rl(out / "risk.pt", learner)
    history = state.history[-50:]
    steps = max(sum(h["steps"] for h in history), 1.0)
    summary = {"run": str(out), "steps": state.step, "episodes": state.episode,
               "updates": state.updates, "pretrain_updates": state.pretrain_updates,
               "resumed_from_step": learner.resumed_from,
               "wall_clock_seconds": round(time.perf_counter() - start, 2),
               "last50_collision_rate": float(np.mean([h["collisions"] > 0 for h in history])),
               "last50_success_rate": float(np.mean([h["success"] for h in history])),
               "last50_recovery_per_step": float(sum(h["recovery"] for h in history) / steps)}
    atomic_write_json(out / "summary.json", summary)
    return summary
