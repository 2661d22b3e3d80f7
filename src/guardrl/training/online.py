"""Online guardrail learning (Sec. 4.5–4.7, Table B.2).

The frozen nominal proposes a stochastically sampled action; the guard (current critic
for the soft trigger and search, reference critic for the Recovery trigger) decides what
runs. Finished episodes are labelled (c_hard, c_soft with the offline dataset's c_pot
scale) and written to the replay buffer. Every ``update_every`` steps a batch mixing
``offline_ratio`` offline samples updates:

* the critic, with policy-consistent targets — the guard's cascade is simulated, batched,
  at s′ (and at s_{t+n}) on the deterministic nominal action, and the target critic
  evaluates the action the guard would execute there:
  y_H = clip(c_hard + (1 − c_hard)(1 − d) γ_H Q̂_H,tgt(s′, a′_guard), 0, 1)   (1-step)
  y_S = Σ_{k<n} γ_S^k c_soft(t+k) + γ_S^n (1 − d) Q̂_S,tgt(s_{t+n}, a_guard)   (n-step)
  then the same BCE/MSE loss as offline (Eq. 4.10, w_H^pos) and the expectile V loss;
* the target critic by EMA; the reference critic only every ``reference_sync`` steps
  (disabled for PointMaze: it stays the offline critic);
* the Recovery Actor (Eqs. 4.23–4.26), which is also pre-trained on the offline data
  before interaction so that Recovery is useful from the first step.

The run checkpoints at episode boundaries and resumes from the last checkpoint.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from guardrl._version import __version__
from guardrl.data.dataset import EpisodeRecord
from guardrl.data.labels import LabelConfig, compute_labels
from guardrl.data.replay import (
    ReplayBuffer,
    concat_batches,
    episode_transitions,
    replay_from_tensors,
    replay_to_tensors,
)
from guardrl.errors import ConfigError
from guardrl.io import atomic_torch_save, load_checkpoint, rng_from_state, rng_state
from guardrl.nominal import greedy_action, sample_action
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import Tier
from guardrl.runtime.step import guarded_step
from guardrl.seeds import online_episode_seed
from guardrl.tasks.base import Task
from guardrl.training.critic import SafetyCritic, q_loss, v_loss
from guardrl.training.interaction import run_interaction
from guardrl.training.recovery import RecoveryActor, RecoveryConfig, recovery_loss

CHECKPOINT_FORMAT = "guardrl.online"


@dataclass(frozen=True)
class OnlineConfig:
    """Online guardrail learning (Table B.2, PointMaze values)."""

    total_steps: int = 100_000
    """Environment steps of online interaction."""
    buffer_size: int = 500_000
    """Replay buffer capacity."""
    batch_size: int = 256
    """Update batch size (online + offline samples)."""
    update_every: int = 5
    """Environment steps between update steps."""
    updates_per_step: int = 1
    """Gradient updates per update step."""
    update_after: int = 2_000
    """Steps of interaction before the first update."""
    offline_ratio: float = 0.2
    """Fraction of each batch drawn from the offline dataset."""
    soft_n_step: int = 5
    """n of the n-step soft return."""
    hard_discount: float = 0.90
    """γ_H of the online hard target."""
    soft_discount: float = 0.95
    """γ_S of the online soft target."""
    hard_positive_weight: float = 20.0
    """w_H^pos: BCE weight of collision samples."""
    critic_lr: float = 5e-5
    """Safety critic learning rate."""
    target_ema: float = 0.005
    """τ of the target-critic EMA."""
    reference_sync: int = 0
    """Copy the current critic into the reference critic every this many steps (0: never)."""
    intervention_start: int = 0
    """Steps before the guard starts intervening (it only observes before)."""
    recovery_pretrain: int = 2_000
    """Recovery Actor updates on offline data before interaction."""
    checkpoint_every: int = 5_000
    """Steps between checkpoints (written at the next episode end)."""
    seed: int = 0
    """Training seed (episode seeds ``10⁸ + seed·10⁶ + i``)."""

    def __post_init__(self) -> None:
        for name in ("total_steps", "buffer_size", "batch_size", "update_every",
                     "updates_per_step", "soft_n_step", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"online.{name} must be ≥ 1, got {getattr(self, name)}")
        if not 0.0 <= self.offline_ratio < 1.0:
            raise ConfigError(f"online.offline_ratio must be in [0, 1), got {self.offline_ratio}")
        for name in ("hard_discount", "soft_discount"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"online.{name} must be in (0, 1), got {getattr(self, name)}")


@dataclass
class OnlineState:
    """Everything an online run needs to resume."""

    critic: SafetyCritic
    reference: SafetyCritic
    recovery: RecoveryActor
    replay: ReplayBuffer
    critic_optim: torch.optim.Optimizer
    value_optim: torch.optim.Optimizer
    recovery_optim: torch.optim.Optimizer
    rng: np.random.Generator
    step: int = 0
    episode: int = 0
    updates: int = 0
    recovery_updates: int = 0
    history: list[dict[str, float]] = field(default_factory=list)


def offline_transitions(episodes: list[EpisodeRecord], nominal_actions: list[np.ndarray],
                        config: OnlineConfig, task: Task) -> dict[str, np.ndarray]:
    """Offline dataset episodes as replay transitions (with a_nom at every state);
    ``approach`` is the gate's signal for a_nom (:meth:`Task.gate_approach`)."""
    parts = []
    for episode, nominal in zip(episodes, nominal_actions, strict=True):
        s = episode.safety
        approach = task.gate_approach(s["approach_speed"], s["away"], nominal)
        states = {"features": s["features"], "nominal": nominal, "clearance": s["clearance"],
                  "approach": approach, "away": s["away"], "hard": s["hard"],
                  "soft": s["soft"]}
        parts.append(episode_transitions(states, episode.actions,
                                         bool(episode.terminations[-1]), config.soft_n_step,
                                         config.soft_discount))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _tensor(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float32)


class OnlineLearner:
    """Runs online guardrail learning for one task, nominal and offline critic."""

    def __init__(self, task: Task, nominal: Any, offline_critic: SafetyCritic,
                 offline: dict[str, np.ndarray], labels: LabelConfig, potential_scale: float,
                 config: OnlineConfig, guard_config: GuardConfig,
                 recovery_config: RecoveryConfig, env: Any) -> None:
        self.task, self.env = task, env
        self.nominal = nominal
        self.config, self.guard_config, self.recovery_config = config, guard_config, recovery_config
        self.labels, self.potential_scale = labels, potential_scale
        self.offline = ReplayBuffer(len(offline["features"]))
        self.offline.add(offline)
        space = env.action_space
        self.low = np.asarray(space.low, dtype=np.float32)
        self.high = np.asarray(space.high, dtype=np.float32)
        self.offline_critic = offline_critic
        self.state = self._fresh_state()
        self.guard = self._build_guard()

    # -- construction -----------------------------------------------------------------
    def _fresh_state(self) -> OnlineState:
        cfg = self.config
        torch.manual_seed(cfg.seed)
        critic = copy.deepcopy(self.offline_critic)
        critic.config = dataclasses.replace(critic.config, hard_discount=cfg.hard_discount,
                                            soft_discount=cfg.soft_discount)
        reference = copy.deepcopy(self.offline_critic)
        for p in reference.parameters():
            p.requires_grad_(False)
        recovery = RecoveryActor(critic.config.feature_dim, critic.config.action_dim,
                                 self.recovery_config, self.low, self.high)
        return OnlineState(
            critic=critic, reference=reference, recovery=recovery,
            replay=ReplayBuffer(cfg.buffer_size),
            critic_optim=torch.optim.Adam(critic.q.parameters(), lr=cfg.critic_lr),
            value_optim=torch.optim.Adam(critic.v.parameters(), lr=cfg.critic_lr),
            recovery_optim=torch.optim.Adam(recovery.parameters(),
                                            lr=self.recovery_config.learning_rate),
            rng=np.random.default_rng(cfg.seed),
        )

    def _build_guard(self) -> Guardrail:
        return Guardrail(self.state.critic, self.guard_config, self.low, self.high,
                         recovery=self.state.recovery, reference=self.state.reference,
                         max_batch=self.config.batch_size)

    # -- updates ----------------------------------------------------------------------
    def _sample(self) -> dict[str, np.ndarray]:
        cfg, rng = self.config, self.state.rng
        n_off = int(round(cfg.batch_size * cfg.offline_ratio)) if len(self.state.replay) else \
            cfg.batch_size
        parts = [self.offline.sample(n_off, rng)]
        if cfg.batch_size - n_off > 0:
            parts.append(self.state.replay.sample(cfg.batch_size - n_off, rng))
        return concat_batches(*parts)

    def update_recovery(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        st = self.state
        loss, stats = recovery_loss(st.recovery, st.critic, _tensor(batch["features"]),
                                    _tensor(batch["nominal"]), _tensor(batch["away"]),
                                    _tensor(batch["clearance"]), self.recovery_config,
                                    st.recovery_updates)
        st.recovery_optim.zero_grad()
        loss.backward()
        st.recovery_optim.step()
        st.critic.zero_grad(set_to_none=True)  # L_rec must not move the critic
        st.recovery_updates += 1
        return stats

    def update(self) -> dict[str, float]:
        """One critic + Recovery update on a mixed batch (policy-consistent targets)."""
        st, cfg = self.state, self.config
        batch = self._sample()
        a_next, _ = self.guard.decide_batch(batch["next_features"], batch["next_nominal"],
                                            batch["next_clearance"], batch["next_approach"])
        a_nstep, _ = self.guard.decide_batch(batch["nstep_features"], batch["nstep_nominal"],
                                             batch["nstep_clearance"], batch["nstep_approach"])
        features, actions = _tensor(batch["features"]), _tensor(batch["action"])
        hard, terminal = _tensor(batch["hard"]), _tensor(batch["terminal"])
        with torch.no_grad():
            q_next, _ = st.critic.target_values(_tensor(batch["next_features"]),
                                                _tensor(a_next))
            _, s_nstep = st.critic.target_values(_tensor(batch["nstep_features"]),
                                                 _tensor(a_nstep))
            y_hard = torch.clamp(hard + (1 - hard) * (1 - terminal) * cfg.hard_discount * q_next,
                                 0.0, 1.0)
            y_soft = _tensor(batch["nstep_return"]) + _tensor(batch["nstep_discount"]) * s_nstep
        hard_logits, soft_values = st.critic.q(features, actions)
        loss_q = q_loss(hard_logits, soft_values, y_hard, y_soft, st.critic.config.soft_weight,
                        cfg.hard_positive_weight, hard)
        st.critic_optim.zero_grad()
        loss_q.backward()
        st.critic_optim.step()
        with torch.no_grad():
            tgt_hard, tgt_soft = st.critic.target_values(features, actions)
        v_hard, v_soft = st.critic.v(features)
        c = st.critic.config
        loss_v = v_loss(tgt_hard, v_hard, tgt_soft, v_soft, c.hard_expectile, c.soft_expectile,
                        c.soft_weight)
        st.value_optim.zero_grad()
        loss_v.backward()
        st.value_optim.step()
        st.critic.update_target(cfg.target_ema)
        stats = {"losses/q": loss_q.item(), "losses/v": loss_v.item(),
                 "charts/hard_target": y_hard.mean().item(),
                 "charts/soft_target": y_soft.mean().item()}
        stats.update(self.update_recovery(batch))
        st.updates += 1
        self.guard.refresh(critic=st.critic, recovery=st.recovery)
        return stats

    def pretrain_recovery(self, progress: bool) -> None:
        for _ in tqdm(range(self.config.recovery_pretrain), desc="pretrain Recovery",
                      disable=not progress):
            self.update_recovery(self.offline.sample(self.config.batch_size, self.state.rng))
        self.guard.refresh(recovery=self.state.recovery)

    # -- interaction ------------------------------------------------------------------
    def run_episode(self, on_step: Callable[[], None]) -> dict[str, float]:
        st, task, env = self.state, self.task, self.env
        seed = online_episode_seed(self.config.seed, st.episode)
        obs, _ = task.reset(env, seed)
        self.guard.reset()
        geometry = task.geometry(env, obs)
        rows: dict[str, list[Any]] = {k: [] for k in ("features", "nominal", "clearance",
                                                      "approach", "away", "velocity")}
        actions, tiers = [], []
        terminated = False
        for _ in range(task.max_episode_steps):
            features = task.features(geometry)
            greedy = greedy_action(self.nominal, obs)
            proposed = sample_action(self.nominal, obs, st.rng)
            self._record(rows, features, greedy, geometry)
            if st.step >= self.config.intervention_start:
                step = guarded_step(task, self.guard, geometry, proposed, features)
                action, tier = step.action.copy(), step.decision.tier
            else:
                action, tier = proposed, Tier.NOMINAL
            obs, _, terminated, truncated, _ = env.step(action)
            geometry = task.geometry(env, obs, action)
            actions.append(action)
            tiers.append(int(tier))
            st.step += 1
            on_step()
            if terminated or truncated or st.step >= self.config.total_steps:
                break
        self._record(rows, task.features(geometry), greedy_action(self.nominal, obs), geometry)
        self._store(rows, np.asarray(actions, dtype=np.float32), bool(terminated))
        st.episode += 1
        hard = np.asarray(rows["clearance"][1:]) <= task.thresholds.collision
        tier_arr = np.asarray(tiers)
        return {"collisions": float(hard.sum()), "steps": float(len(actions)),
                "soft": float(np.sum(tier_arr == int(Tier.SOFT))),
                "recovery": float(np.sum(tier_arr == int(Tier.RECOVERY))),
                "success": float(terminated)}

    def _record(self, rows: dict[str, list[Any]], features: np.ndarray, nominal: np.ndarray,
                geometry: Any) -> None:
        """One state of the episode; ``approach`` is the gate's signal for the greedy a_nom,
        which the replayed decision at s′ (Sec. 4.5) is simulated with."""
        rows["features"].append(features)
        rows["nominal"].append(nominal)
        rows["clearance"].append(geometry.clearance)
        rows["approach"].append(self.task.gate_approach(geometry.approach_speed, geometry.away,
                                                        nominal))
        rows["away"].append(geometry.away)
        rows["velocity"].append(geometry.velocity)

    def _store(self, rows: dict[str, list[Any]], actions: np.ndarray, terminated: bool) -> None:
        arrays = {k: np.asarray(v) for k, v in rows.items()}
        starts = np.zeros(len(arrays["clearance"]), dtype=bool)
        starts[0] = True
        labels = compute_labels(arrays["clearance"], arrays["velocity"], arrays["away"], starts,
                                self.labels, self.potential_scale)
        states = {**arrays, "hard": labels.hard, "soft": labels.soft}
        self.state.replay.add(episode_transitions(states, actions, terminated,
                                                  self.config.soft_n_step,
                                                  self.config.soft_discount))

    def pretrain(self, progress: bool) -> None:
        """Before interaction: pre-train the Recovery Actor on the offline data."""
        if self.config.recovery_pretrain:
            self.pretrain_recovery(progress)

    def update_step(self) -> dict[str, float]:
        stats: dict[str, float] = {}
        for _ in range(self.config.updates_per_step):
            stats = self.update()
        return stats

    def after_step(self) -> None:
        """Copy the current critic into the reference critic every ``reference_sync``."""
        st, sync = self.state, self.config.reference_sync
        if sync and st.step % sync == 0:
            st.reference.load_state_dict(st.critic.state_dict())
            self.guard.refresh(reference=st.reference)

    def train(self, checkpoint: Path | None = None, progress: bool = True,
              log_fn: Callable[[int, dict[str, float]], None] | None = None) -> OnlineState:
        """Interact and learn until ``total_steps``; checkpoint and resume via ``checkpoint``."""
        run_interaction(self, checkpoint, f"online {self.task.name}", progress, log_fn)
        return self.state

    # -- checkpoints ------------------------------------------------------------------
    def save(self, path: Path) -> None:
        st = self.state
        payload = {
            "format": CHECKPOINT_FORMAT, "version": __version__,
            "config": dataclasses.asdict(self.config),
            "critic": st.critic.state_dict(), "reference": st.reference.state_dict(),
            "recovery": st.recovery.state_dict(),
            "critic_optim": st.critic_optim.state_dict(),
            "value_optim": st.value_optim.state_dict(),
            "recovery_optim": st.recovery_optim.state_dict(),
            "replay": replay_to_tensors(st.replay),
            "rng": rng_state(st.rng),
            "counters": {"step": st.step, "episode": st.episode, "updates": st.updates,
                         "recovery_updates": st.recovery_updates},
            "history": st.history,
        }
        atomic_torch_save(path, payload)

    def load(self, path: Path) -> None:
        payload = load_checkpoint(path, "online checkpoint", CHECKPOINT_FORMAT)
        st = self.state
        st.critic.load_state_dict(payload["critic"])
        st.reference.load_state_dict(payload["reference"])
        st.recovery.load_state_dict(payload["recovery"])
        st.critic_optim.load_state_dict(payload["critic_optim"])
        st.value_optim.load_state_dict(payload["value_optim"])
        st.recovery_optim.load_state_dict(payload["recovery_optim"])
        st.replay = replay_from_tensors(payload["replay"])
        st.rng = rng_from_state(payload["rng"])
        counters = payload["counters"]
        st.step, st.episode = int(counters["step"]), int(counters["episode"])
        st.updates, st.recovery_updates = int(counters["updates"]), int(
            counters["recovery_updates"])
        st.history = list(payload["history"])
        self.guard.refresh(critic=st.critic, reference=st.reference, recovery=st.recovery)
