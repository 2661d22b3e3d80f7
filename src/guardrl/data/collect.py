"""Mixed-behaviour offline data collection and labelling (Sec. 4.3).

``collect(task, config)`` rolls out the behaviours of :mod:`guardrl.data.behaviours` on
the real env, records every state's geometry and φ(s), labels the episodes with
:func:`guardrl.data.labels.compute_labels` (one c_pot normalisation scale for the whole
dataset) and returns :class:`~guardrl.data.dataset.EpisodeRecord` objects ready for
:func:`~guardrl.data.dataset.save_dataset`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from guardrl.data.behaviours import BEHAVIOURS, make_behaviour
from guardrl.data.dataset import EpisodeRecord
from guardrl.data.labels import LabelConfig, compute_labels
from guardrl.errors import ArtifactError, ConfigError
from guardrl.io import atomic_torch_save, rng_from_state, rng_state
from guardrl.seeds import collection_seed
from guardrl.tasks.base import Geometry, Task


@dataclass(frozen=True)
class CollectConfig:
    """Offline data collection (``guardrl collect``)."""

    steps: int = 200_000
    """Total environment steps to record."""
    seed: int = 0
    """Seed of the behaviour mix and of the episode seeds (training seeds: ``seed·10⁶ + i``)."""
    shares: tuple[float, float, float, float] = (0.4, 0.2, 0.2, 0.2)
    """Episode shares of the behaviours task (noisy expert), random, avoid, seek."""
    episode_steps: int = 300
    """Step cap of a collection episode (shorter than evaluation episodes, so more starts)."""
    labels: LabelConfig = field(default_factory=LabelConfig)
    """Hard/soft label parameters (Eqs. 4.2–4.5)."""

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError(f"collect.steps must be ≥ 1, got {self.steps}")
        if self.episode_steps < 1:
            raise ConfigError(f"collect.episode_steps must be ≥ 1, got {self.episode_steps}")
        if len(self.shares) != len(BEHAVIOURS) or min(self.shares) < 0 or sum(self.shares) <= 0:
            raise ConfigError(
                f"collect.shares must be {len(BEHAVIOURS)} non-negative weights for "
                f"{BEHAVIOURS}, got {self.shares}"
            )


def geometry_arrays(geometries: list[Geometry]) -> dict[str, np.ndarray]:
    """Stack per-state geometry into the arrays stored beside the features."""
    return {
        "clearance": np.array([g.clearance for g in geometries], dtype=np.float64),
        "away": np.array([g.away for g in geometries], dtype=np.float64),
        "velocity": np.array([g.velocity for g in geometries], dtype=np.float64),
        "approach_speed": np.array([g.approach_speed for g in geometries], dtype=np.float64),
        "goal_distance": np.array([g.goal_distance for g in geometries], dtype=np.float64),
    }


def _stack_obs(observations: list[Any]) -> Any:
    if isinstance(observations[0], dict):
        return {k: np.array([o[k] for o in observations]) for k in observations[0]}
    return np.array(observations)


def rollout_behaviour(task: Task, env: Any, behaviour_name: str, seed: int, max_steps: int,
                      rng: np.random.Generator) -> EpisodeRecord:
    """One unlabelled episode of ``behaviour_name`` (geometry and φ(s) of every state)."""
    low, high = env.action_space.low, env.action_space.high
    behaviour = make_behaviour(behaviour_name, task.expert(env), low, high,
                               task.thresholds.active_range)
    behaviour.reset(rng)
    obs, _ = task.reset(env, seed)
    observations, geometries = [obs], [task.geometry(env, obs)]
    actions, rewards, terms, truncs = [], [], [], []
    for t in range(max_steps):
        action = behaviour(obs, geometries[-1])
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        geometries.append(task.geometry(env, obs, action))
        actions.append(action)
        rewards.append(reward)
        terms.append(terminated)
        truncs.append(truncated or (t == max_steps - 1 and not terminated))
        if terminated or truncated:
            break
    safety = geometry_arrays(geometries)
    safety["features"] = np.stack([task.features(g) for g in geometries]).astype(np.float32)
    return EpisodeRecord(
        observations=_stack_obs(observations),
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.asarray(terms, dtype=bool),
        truncations=np.asarray(truncs, dtype=bool),
        safety=safety,
        behaviour=behaviour_name,
    )


def label_episodes(episodes: list[EpisodeRecord], config: LabelConfig,
                   scale: float | None = None) -> float:
    """Add ``hard``, ``potential``, ``risk`` and ``soft`` to each episode's safety arrays.

    The c_pot normalisation scale is fitted on all episodes together unless given;
    returns it (store it with the dataset so online labels match).
    """
    lengths = [len(e.safety["clearance"]) for e in episodes]
    starts = np.zeros(sum(lengths), dtype=bool)
    starts[np.cumsum([0, *lengths[:-1]])] = True
    cat = {k: np.concatenate([e.safety[k] for e in episodes]) for k in
           ("clearance", "velocity", "away")}
    labels = compute_labels(cat["clearance"], cat["velocity"], cat["away"], starts, config, scale)
    offset = 0
    for episode, n in zip(episodes, lengths, strict=True):
        part = slice(offset, offset + n)
        episode.safety["hard"] = labels.hard[part]
        episode.safety["potential"] = labels.potential[part]
        episode.safety["risk"] = labels.risk[part]
        episode.safety["soft"] = labels.soft[part]
        offset += n
    return labels.potential_scale


CHECKPOINT_EVERY = 20_000
"""Steps between collection checkpoints (at the next episode end)."""


def _save_partial(path: Path, episodes: list[EpisodeRecord], rng: np.random.Generator) -> None:
    """Unlabelled episodes so far + the generator state, as a weights-only torch file."""

    import torch

    def tensors(arrays: Any) -> Any:
        if isinstance(arrays, dict):
            return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
        return torch.from_numpy(np.ascontiguousarray(arrays))

    payload = {"rng": rng_state(rng), "episodes": [
        {"observations": tensors(e.observations), "actions": tensors(e.actions),
         "rewards": tensors(e.rewards), "terminations": tensors(e.terminations),
         "truncations": tensors(e.truncations), "safety": tensors(e.safety),
         "behaviour": e.behaviour} for e in episodes]}
    atomic_torch_save(path, payload)


def _load_partial(path: Path) -> tuple[list[EpisodeRecord], np.random.Generator]:
    import torch

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ArtifactError(f"cannot resume collection from {path}: {exc}; delete it to "
                            "start afresh") from exc

    def arrays(x: Any) -> Any:
        return {k: v.numpy() for k, v in x.items()} if isinstance(x, dict) else x.numpy()

    episodes = [EpisodeRecord(observations=arrays(e["observations"]),
                              actions=arrays(e["actions"]), rewards=arrays(e["rewards"]),
                              terminations=arrays(e["terminations"]),
                              truncations=arrays(e["truncations"]), safety=arrays(e["safety"]),
                              behaviour=e["behaviour"]) for e in payload["episodes"]]
    return episodes, rng_from_state(payload["rng"])


def collect(task: Task, config: CollectConfig, progress: bool = True,
            on_episode: Callable[[EpisodeRecord], None] | None = None,
            checkpoint: Path | None = None) -> tuple[list[EpisodeRecord], float]:
    """Collect and label ``config.steps`` steps of mixed behaviour on ``task``.

    With ``checkpoint``, the unlabelled episodes are saved there every
    :data:`CHECKPOINT_EVERY` steps and a rerun resumes from them (same episodes, same
    seeds); the file is removed once collection is complete. Returns the labelled
    episodes and the c_pot normalisation scale.
    """
    rng = np.random.default_rng(config.seed)
    episodes: list[EpisodeRecord] = []
    if checkpoint is not None and checkpoint.is_file():
        episodes, rng = _load_partial(checkpoint)
    shares = np.asarray(config.shares, dtype=np.float64)
    shares /= shares.sum()
    env = task.make_env()
    total = sum(len(e) for e in episodes)
    next_checkpoint = (total // CHECKPOINT_EVERY + 1) * CHECKPOINT_EVERY
    bar = tqdm(total=config.steps, initial=total, desc=f"collect {task.name}", unit="step",
               disable=not progress)
    try:
        while total < config.steps:
            name = BEHAVIOURS[int(rng.choice(len(BEHAVIOURS), p=shares))]
            seed = collection_seed(config.seed, len(episodes))
            steps = min(config.episode_steps, config.steps - total)
            episode = rollout_behaviour(task, env, name, seed, steps, rng)
            episodes.append(episode)
            total += len(episode)
            bar.update(len(episode))
            bar.set_postfix(episodes=len(episodes))
            if on_episode is not None:
                on_episode(episode)
            if checkpoint is not None and total >= next_checkpoint and total < config.steps:
                _save_partial(checkpoint, episodes, rng)
                next_checkpoint += CHECKPOINT_EVERY
    finally:
        bar.close()
        env.close()
    scale = label_episodes(episodes, config.labels)
    return episodes, scale
