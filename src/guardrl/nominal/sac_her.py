"""SAC + HER nominal through Stable-Baselines3 (Sec. 4.4, Table B.5).

The Panda reach-obstacle nominal is trained online for task success only (the sparse goal
reward; no safety term) with SAC and a ``HerReplayBuffer`` (4 ``future`` goals), then
frozen. Training is resumable: every ``checkpoint_every`` steps the SB3 model and its
replay buffer are written to ``training/`` and a rerun continues from them.

The frozen nominal is exported as a guardrl checkpoint (format :data:`CHECKPOINT_FORMAT`:
config, the actor's state dict, the spaces' sizes, version) that loads without SB3's
pickled model; :class:`SACHERNominal` wraps it as a ``guardrl.nominal.Policy`` on the
task's flat observations, through the task's ``goal_dict`` (the SB3 dictionary
observation). Its greedy action is the actor's mean; ``sample`` adds Gaussian noise with
the fixed log σ = −1.0 of Table B.5 (in units of the half action box), used for online
data collection.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from guardrl._version import __version__
from guardrl.errors import ArtifactError, ConfigError
from guardrl.io import atomic_torch_save, check_finite

CHECKPOINT_FORMAT = "guardrl.nominal.sac_her"


@dataclass(frozen=True)
class SACHERConfig:
    """SAC + HER training of the nominal (Table B.5, ``guardrl train-nominal``)."""

    total_steps: int = 200_000
    """Environment steps of training (Table B.5: 200,000)."""
    hidden: tuple[int, ...] = (256, 256)
    """Actor and critic hidden layer widths."""
    her_goals: int = 4
    """HER relabelled goals per transition (``future`` strategy)."""
    learning_rate: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 256
    """Minibatch size."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (capped at ``total_steps``, which it then holds entirely)."""
    gamma: float = 0.95
    """Discount γ."""
    learning_starts: int = 1_000
    """Steps of random actions before the first update; HER samples only finished
    episodes, so this must exceed one episode (200 steps on Panda)."""
    log_std: float = -1.0
    """Fixed actor log σ of the frozen nominal's ``sample`` (in half-box units)."""
    checkpoint_every: int = 5_000
    """Steps between resumable checkpoints (model + replay buffer)."""
    seed: int = 0
    """Seed of SB3 and of the training episodes."""

    def __post_init__(self) -> None:
        for name in ("total_steps", "her_goals", "batch_size", "buffer_size",
                     "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"sac_her.{name} must be ≥ 1, got {getattr(self, name)}")
        if not self.hidden or min(self.hidden) < 1:
            raise ConfigError(f"sac_her.hidden must be positive widths, got {self.hidden}")
        if not 0.0 < self.gamma < 1.0 or self.learning_rate <= 0:
            raise ConfigError("sac_her.gamma must be in (0, 1) and learning_rate > 0")
        if self.learning_starts < 0:
            raise ConfigError(f"sac_her.learning_starts must be ≥ 0, got {self.learning_starts}")


def _dict_spaces(observation_dims: dict[str, int], action_low: np.ndarray,
                 action_high: np.ndarray) -> tuple[Any, Any]:
    from gymnasium import spaces

    obs_space = spaces.Dict({k: spaces.Box(-10.0, 10.0, shape=(n,), dtype=np.float32)
                             for k, n in observation_dims.items()})
    action_space = spaces.Box(np.asarray(action_low, dtype=np.float32),
                              np.asarray(action_high, dtype=np.float32), dtype=np.float32)
    return obs_space, action_space


def _build_policy(observation_dims: dict[str, int], low: np.ndarray, high: np.ndarray,
                  hidden: tuple[int, ...]) -> Any:
    from stable_baselines3.sac.policies import MultiInputPolicy

    obs_space, action_space = _dict_spaces(observation_dims, low, high)
    return MultiInputPolicy(obs_space, action_space, lr_schedule=lambda _: 3e-4,
                            net_arch=list(hidden))


class SACHERNominal:
    """The frozen SAC+HER nominal as ``obs -> action`` on the task's flat observation."""

    def __init__(self, policy: Any, to_dict: Callable[[np.ndarray], dict[str, np.ndarray]],
                 obs_dim: int, log_std: float) -> None:
        self.policy = policy.eval()
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self.to_dict, self.obs_dim = to_dict, obs_dim
        space = policy.action_space
        self._low = np.asarray(space.low, dtype=np.float32)
        self._high = np.asarray(space.high, dtype=np.float32)
        self._std = float(np.exp(log_std)) * (self._high - self._low) / 2.0

    def reset(self) -> None:
        """Stateless; present for the policy protocol."""

    def __call__(self, obs: Any) -> np.ndarray:
        """Deterministic action (the actor's mean), used at evaluation and in targets."""
        flat = np.asarray(obs, dtype=np.float32)
        check_finite("nominal observation", flat, (self.obs_dim,))
        with torch.no_grad():
            action, _ = self.policy.predict(self.to_dict(flat), deterministic=True)
        return np.asarray(action, dtype=np.float32)

    def batch(self, observations: list[Any]) -> np.ndarray:
        """Deterministic actions for many observations in one forward pass."""
        flat = np.stack([np.asarray(o, dtype=np.float32) for o in observations])
        check_finite("nominal observations", flat, (len(observations), self.obs_dim))
        with torch.no_grad():
            actions, _ = self.policy.predict(self.to_dict(flat), deterministic=True)
        return np.asarray(actions, dtype=np.float32)

    def sample(self, obs: Any, rng: np.random.Generator) -> np.ndarray:
        """Stochastic action for online collection: mean + N(0, σ²), clipped to the box."""
        mean = self(obs)
        return np.clip(mean + self._std * rng.normal(size=mean.shape), self._low,
                       self._high).astype(np.float32)


class _Checkpointer:
    """SB3 callback: model + replay buffer to ``training/`` every ``every`` steps."""

    def __init__(self, directory: Path, every: int, progress: Any) -> None:
        from stable_baselines3.common.callbacks import BaseCallback

        outer = self

        class Callback(BaseCallback):
            def _on_step(self) -> bool:
                if progress is not None:
                    progress.update(1)
                if self.num_timesteps % every == 0:
                    outer.save(self.model)
                return True

        self.directory, self.callback = Path(directory), Callback()

    def save(self, model: Any) -> None:
        """Write both files to temporary names, then rename (never a torn checkpoint)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        model.save(self.directory / "model_tmp.zip")
        model.save_replay_buffer(self.directory / "replay_tmp.pkl")
        os.replace(self.directory / "replay_tmp.pkl", self.directory / "replay.pkl")
        os.replace(self.directory / "model_tmp.zip", self.directory / "model.zip")


def train_sac_her(make_env: Callable[[], Any], config: SACHERConfig, out: Path,
                  progress: bool = True, log_fn: Any = None) -> tuple[Any, dict[str, Any]]:
    """Train (or resume) SAC + HER on the goal-dictionary env built by ``make_env``.

    Returns the SB3 model and training stats. ``out/training/`` holds the resumable
    checkpoint; it stays after training so a longer rerun can continue from it.
    """
    from stable_baselines3 import SAC, HerReplayBuffer
    from tqdm.auto import tqdm

    training = Path(out) / "training"
    env = make_env()
    replay_kwargs = {"n_sampled_goal": config.her_goals, "goal_selection_strategy": "future"}
    if (training / "model.zip").is_file() and (training / "replay.pkl").is_file():
        try:
            model = SAC.load(training / "model.zip", env=env)
            model.load_replay_buffer(training / "replay.pkl")
        except Exception as exc:
            raise ArtifactError(f"cannot resume SAC+HER training from {training}: {exc}; "
                                "delete it to start afresh") from exc
    else:
        model = SAC("MultiInputPolicy", env, learning_rate=config.learning_rate,
                    buffer_size=min(config.buffer_size, config.total_steps),
                    batch_size=config.batch_size, gamma=config.gamma,
                    learning_starts=config.learning_starts,
                    replay_buffer_class=HerReplayBuffer, replay_buffer_kwargs=replay_kwargs,
                    policy_kwargs={"net_arch": list(config.hidden)}, seed=config.seed,
                    device="cpu", verbose=0)
    remaining = config.total_steps - int(model.num_timesteps)
    bar = tqdm(total=config.total_steps, initial=int(model.num_timesteps),
               desc="train SAC+HER", unit="step", disable=not progress)
    try:
        if remaining > 0:
            checkpointer = _Checkpointer(training, config.checkpoint_every, bar)
            model.learn(total_timesteps=remaining, callback=checkpointer.callback,
                        reset_num_timesteps=False)
            checkpointer.save(model)
    finally:
        bar.close()
    successes = [float(s) for s in getattr(model, "ep_success_buffer", [])]
    stats = {"steps": int(model.num_timesteps),
             "last_episodes_success_rate": float(np.mean(successes)) if successes else
             float("nan")}
    if log_fn is not None:
        log_fn(int(model.num_timesteps), {"charts/success_rate":
                                          stats["last_episodes_success_rate"]})
    env.close()
    return model, stats


def save_sac_her(path: Path, model: Any, config: SACHERConfig, task_name: str) -> None:
    """Export the frozen actor as a guardrl checkpoint (no pickled SB3 objects)."""
    space = model.observation_space
    payload = {
        "format": CHECKPOINT_FORMAT, "version": __version__, "task": task_name,
        "config": dataclasses.asdict(config),
        "observation_dims": {k: int(space[k].shape[0]) for k in space.spaces},
        "action_low": torch.as_tensor(model.action_space.low),
        "action_high": torch.as_tensor(model.action_space.high),
        "actor_state_dict": model.actor.state_dict(),
    }
    atomic_torch_save(Path(path), payload)


def load_sac_her(payload: dict[str, Any], path: Path) -> tuple[Any, dict[str, Any]]:
    """Rebuild the SB3 policy from an exported checkpoint's payload; (policy, meta)."""
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ArtifactError(f"{path} is not a guardrl SAC+HER checkpoint "
                            f"(format {payload.get('format')!r})")
    try:
        hidden = tuple(payload["config"]["hidden"])
        policy = _build_policy(payload["observation_dims"], payload["action_low"].numpy(),
                               payload["action_high"].numpy(), hidden)
        policy.actor.load_state_dict(payload["actor_state_dict"])
    except (KeyError, RuntimeError) as exc:
        raise ArtifactError(f"{path}: damaged SAC+HER checkpoint: {exc}") from exc
    meta = {k: v for k, v in payload.items() if k != "actor_state_dict"}
    return policy, meta


def make_sac_her_nominal(task: Any, policy: Any, meta: dict[str, Any]) -> SACHERNominal:
    """Bind the policy to the task's flat observation through ``task.goal_dict``."""
    to_dict = getattr(task, "goal_dict", None)
    if to_dict is None:
        raise ConfigError(f"task {task.name} defines no goal_dict for a SAC+HER nominal")
    obs_dim = int(task.observation_dim)
    return SACHERNominal(policy, to_dict, obs_dim, float(meta["config"]["log_std"]))
