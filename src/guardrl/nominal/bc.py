"""Behaviour-cloned nominal actor (Sec. 4.4).

The expert (a scripted planner + controller from the task adapter) is rolled out with
DART-style execution noise — the executed action is perturbed, the recorded label is
the expert's clean action — so the cloned actor also learns to recover from its own
small errors. The actor is an MLP with a tanh mean and a state-independent log-std:
deterministic (the mean) at evaluation and in critic targets, sampled during online
collection. After training it is frozen; a checkpoint holds config, weights and version
and loads without the trainer.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from guardrl._version import __version__
from guardrl.errors import ArtifactError, ConfigError
from guardrl.io import atomic_torch_save, check_finite, load_checkpoint
from guardrl.seeds import demonstration_seed
from guardrl.tasks.base import Task

CHECKPOINT_FORMAT = "guardrl.nominal.bc"


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning of the task expert (``guardrl train-nominal``)."""

    demo_episodes: int = 300
    """Expert episodes to record."""
    execution_noise: float = 0.1
    """σ of the Gaussian noise added to executed actions in noisy demos (labels stay clean)."""
    noisy_fraction: float = 0.5
    """Fraction of demo episodes run with execution noise."""
    hidden_dim: int = 256
    """Width of the actor's two hidden layers."""
    epochs: int = 30
    """Passes over the demonstrations."""
    batch_size: int = 512
    """Minibatch size."""
    learning_rate: float = 1e-3
    """Adam learning rate."""
    seed: int = 0
    """Seed of demos (episode seeds ``seed·10⁶ + 500000 + i``) and of training."""

    def __post_init__(self) -> None:
        for name in ("demo_episodes", "hidden_dim", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"nominal.{name} must be ≥ 1, got {getattr(self, name)}")
        if not 0.0 <= self.noisy_fraction <= 1.0:
            raise ConfigError(
                f"nominal.noisy_fraction must be in [0, 1], got {self.noisy_fraction}"
            )
        if self.execution_noise < 0 or self.learning_rate <= 0:
            raise ConfigError("nominal.execution_noise must be ≥ 0 and learning_rate > 0")


class BCActor(nn.Module):
    """a = tanh(MLP(x)) scaled to the action box; log-std a free parameter vector."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_dim: int,
                 low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.hidden_dim = obs_dim, action_dim, hidden_dim
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, action_dim),
        )
        self.log_std = nn.Parameter(torch.full((action_dim,), -1.0))
        self.low: Tensor
        self.high: Tensor
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, x: Tensor) -> Tensor:
        unit = torch.tanh(self.net(x))
        return self.low + (unit + 1.0) * 0.5 * (self.high - self.low)


class BCNominal:
    """The frozen nominal: ``obs -> action`` through the task's policy observation."""

    def __init__(self, actor: BCActor, observe: Callable[[Any], np.ndarray]) -> None:
        self.actor = actor.eval()
        for p in self.actor.parameters():
            p.requires_grad_(False)
        self.observe = observe
        self._low = actor.low.detach().numpy()
        self._high = actor.high.detach().numpy()
        self._std = np.exp(actor.log_std.detach().numpy())

    def reset(self) -> None:
        """Stateless; present for the policy protocol."""

    def __call__(self, obs: Any) -> np.ndarray:
        """Deterministic (greedy) action, used at evaluation and in critic targets."""
        x = self.observe(obs)
        check_finite("nominal observation", x, (self.actor.obs_dim,))
        with torch.no_grad():
            return self.actor(torch.as_tensor(x)[None]).numpy()[0]

    def batch(self, observations: list[Any]) -> np.ndarray:
        """Deterministic actions for many observations in one forward pass."""
        x = np.stack([self.observe(obs) for obs in observations]).astype(np.float32)
        check_finite("nominal observations", x, (len(observations), self.actor.obs_dim))
        with torch.no_grad():
            return self.actor(torch.as_tensor(x)).numpy()

    def sample(self, obs: Any, rng: np.random.Generator) -> np.ndarray:
        """Stochastic action for online collection: mean + N(0, σ²), clipped to the box."""
        mean = self(obs)
        return np.clip(mean + self._std * rng.normal(size=mean.shape), self._low,
                       self._high).astype(np.float32)


def box_bounds(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """The env's Box action bounds (raises for a non-Box action space)."""
    import gymnasium as gym

    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise ConfigError(f"expected a Box action space, got {space}")
    return space.low, space.high


def record_demonstrations(task: Task, config: BCConfig, progress: bool = True,
                          ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Roll out the expert; return (policy observations, clean expert actions, stats)."""
    rng = np.random.default_rng(config.seed)
    env = task.make_env()
    expert = task.expert(env)
    low, high = box_bounds(env)
    observe = getattr(task, "policy_observation", None)
    if observe is None:
        raise ConfigError(f"task {task.name} defines no policy_observation for a BC nominal")
    xs, ys = [], []
    successes = 0
    try:
        for i in tqdm(range(config.demo_episodes), desc=f"demos {task.name}",
                      disable=not progress):
            noisy = rng.random() < config.noisy_fraction
            obs, _ = task.reset(env, demonstration_seed(config.seed, i))
            expert.reset()
            for _ in range(task.max_episode_steps):
                label = expert(obs)
                xs.append(observe(env, obs))
                ys.append(label)
                action = label
                if noisy:
                    noise = rng.normal(0.0, config.execution_noise, size=label.shape)
                    action = np.clip(label + noise * (high - low) / 2, low, high)
                obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
                if terminated or truncated:
                    break
            successes += task.is_success(info)
    finally:
        env.close()
    stats = {"demo_success_rate": successes / config.demo_episodes, "samples": float(len(xs))}
    return np.asarray(xs, dtype=np.float32), np.asarray(ys, dtype=np.float32), stats


def train_bc(observations: np.ndarray, actions: np.ndarray, low: np.ndarray, high: np.ndarray,
             config: BCConfig, progress: bool = True,
             log_fn: Callable[[int, dict[str, float]], None] | None = None) -> BCActor:
    """Fit the actor's mean by MSE and its log-std by Gaussian NLL on the residuals."""
    check_finite("demonstration observations", observations)
    check_finite("demonstration actions", actions)
    torch.manual_seed(config.seed)
    actor = BCActor(observations.shape[1], actions.shape[1], config.hidden_dim, low, high)
    optimiser = torch.optim.Adam(actor.parameters(), lr=config.learning_rate)
    x_all, y_all = torch.as_tensor(observations), torch.as_tensor(actions)
    rng = np.random.default_rng(config.seed)
    n, step = len(x_all), 0
    bar = tqdm(range(config.epochs), desc="train BC", disable=not progress)
    for _epoch in bar:
        order = torch.as_tensor(rng.permutation(n))
        for start in range(0, n, config.batch_size):
            idx = order[start:start + config.batch_size]
            mean = actor(x_all[idx])
            mse = ((mean - y_all[idx]) ** 2).mean()
            var = torch.exp(2.0 * actor.log_std)
            nll = (((mean.detach() - y_all[idx]) ** 2) / (2 * var) + actor.log_std).mean()
            optimiser.zero_grad()
            (mse + 1e-2 * nll).backward()
            optimiser.step()
            step += 1
        bar.set_postfix(mse=mse.item())
        if log_fn is not None:
            log_fn(step, {"losses/bc_mse": mse.item(), "losses/bc_nll": nll.item()})
    return actor.eval()


def save_nominal(path: Path, actor: BCActor, config: BCConfig, task_name: str) -> None:
    """Write the actor checkpoint atomically: format, version, config, task, weights."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": __version__,
        "task": task_name,
        "config": dataclasses.asdict(config),
        "obs_dim": actor.obs_dim,
        "action_dim": actor.action_dim,
        "hidden_dim": actor.hidden_dim,
        "state_dict": actor.state_dict(),
    }
    atomic_torch_save(Path(path), payload)


def load_nominal(path: Path) -> tuple[BCActor, dict[str, Any]]:
    """Load an actor checkpoint; raises :class:`ArtifactError` naming what is wrong."""

    return actor_from_payload(read_nominal_checkpoint(path), path)


def actor_from_payload(payload: dict[str, Any], path: Path) -> tuple[BCActor, dict[str, Any]]:
    """The frozen actor and metadata of a read checkpoint ``payload`` (from ``path``)."""
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ArtifactError(f"{path} is not a guardrl BC nominal checkpoint "
                            f"(format {payload.get('format')!r})")
    state = payload["state_dict"]
    actor = BCActor(payload["obs_dim"], payload["action_dim"], payload["hidden_dim"],
                    state["low"].numpy(), state["high"].numpy())
    actor.load_state_dict(state)
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    return actor.eval(), meta


def read_nominal_checkpoint(path: Path) -> dict[str, Any]:
    """A nominal checkpoint's payload (any nominal format; weights-only load)."""
    return load_checkpoint(path, "nominal checkpoint",
                           hint="run `guardrl train-nominal TASK` first")


def make_nominal(task: Task, env: Any, actor: BCActor) -> BCNominal:
    """Bind ``actor`` to ``env`` so it is a plain ``obs -> action`` policy."""
    observe = task.policy_observation  # type: ignore[attr-defined]
    return BCNominal(actor, lambda obs: observe(env, obs))
