"""The pipeline stages behind the CLI: collect, train-nominal, train-critic.

Each stage has one frozen config dataclass (its fields are the CLI flags), reads its
inputs from the task's run folder, writes its artifacts there atomically together with
the resolved config and the command, and returns a summary dict the CLI prints.

Run folder layout (``run_dir``, default ``runs/<task>``)::

    dataset/            Minari dataset + guardrl.json   (collect)
    nominal/actor.pt    frozen BC actor                 (train-nominal)
    critic/critic.pt    offline safety critic           (train-critic)
    critic/shuffled.pt  the same critic on shuffled labels (sanity floor)

Results that the README quotes go to ``results/<task>/<protocol>.json`` + ``.md``.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from guardrl import __version__
from guardrl.critic import (
    CriticConfig,
    CriticTrainer,
    SafetyCritic,
    auroc,
    calibration,
    save_critic,
)
from guardrl.data.collect import CollectConfig, collect
from guardrl.data.dataset import OfflineDataset, load_dataset, save_dataset
from guardrl.errors import ConfigError
from guardrl.evaluate import Stopwatch, eval_seeds, evaluate_policy, machine_info
from guardrl.io import atomic_write_json, seed_everything, write_run_record
from guardrl.logger import CSVLogger
from guardrl.nominal.bc import (
    BCConfig,
    box_bounds,
    load_nominal,
    make_nominal,
    record_demonstrations,
    save_nominal,
    train_bc,
)
from guardrl.tasks import make_task


@dataclass(frozen=True)
class CollectStage:
    """``guardrl collect TASK``: mixed-behaviour offline data with hard/soft labels."""

    task: str
    """Task name (``guardrl tasks`` lists them)."""
    run_dir: Path
    """Run folder; the dataset goes to ``run_dir/dataset``."""
    collect: CollectConfig = field(default_factory=CollectConfig)
    """Collection and label parameters."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class NominalStage:
    """``guardrl train-nominal TASK``: behaviour-clone the expert, freeze, evaluate."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; the actor goes to ``run_dir/nominal/actor.pt``."""
    bc: BCConfig = field(default_factory=BCConfig)
    """Behaviour-cloning parameters."""
    eval_episodes: int = 100
    """Held-out evaluation episodes (0 skips evaluation)."""
    results_dir: Path | None = None
    """Where to write ``<task>/nominal.json`` + ``.md`` (None: only the run folder)."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class CriticStage:
    """``guardrl train-critic TASK``: offline IQL-style critic, then held-out quality."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; reads ``run_dir/dataset``, writes ``run_dir/critic/``."""
    critic: CriticConfig
    """Critic architecture and training parameters (Table B.1)."""
    holdout_fraction: float = 0.2
    """Fraction of episodes held out for the quality report."""
    event_horizon: int = 5
    """K: the quality event is 'a hard frame among s_t … s_{t+K}'."""
    shuffled_control: bool = True
    """Also train on shuffled labels, as a sanity floor for the quality figures."""
    results_dir: Path | None = None
    """Where to write ``<task>/critic_quality.json`` + ``.md`` (None: only the run folder)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ConfigError(
                f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}"
            )
        if self.event_horizon < 0:
            raise ConfigError(f"event_horizon must be ≥ 0, got {self.event_horizon}")


def git_commit() -> str:
    """The current git commit (``+dirty`` if tracked files differ), or 'unknown'."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True, timeout=5).stdout
        return head + ("+dirty" if dirty.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _result_header(seconds: float, **extra: Any) -> dict[str, Any]:
    return {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "git_commit": git_commit(),
        "guardrl_version": __version__,
        "wall_clock_seconds": round(seconds, 2),
        "machine": machine_info(),
        **extra,
    }


def run_collect(stage: CollectStage) -> dict[str, Any]:
    """Collect, label and store the offline dataset; return its composition."""
    task = make_task(stage.task)
    clock = Stopwatch()
    seed_everything(stage.collect.seed)
    episodes, scale = collect(task, stage.collect, progress=stage.progress)
    env = task.make_env()
    try:
        path = save_dataset(
            Path(stage.run_dir) / "dataset", episodes, env_id=task.env_id,
            env_kwargs=task.env_kwargs, observation_space=env.observation_space,
            action_space=env.action_space,
            metadata={"task": task.name, "feature_names": list(task.feature_names),
                      "labels": dataclasses.asdict(stage.collect.labels),
                      "potential_scale": scale, "seed": stage.collect.seed},
        )
    finally:
        env.close()
    write_run_record(path, stage, name="collect_config.json")
    composition = OfflineDataset.from_episodes(episodes).composition()
    summary = {"dataset": str(path), "potential_scale": scale,
               "wall_clock_seconds": round(clock.seconds, 2), **composition}
    atomic_write_json(path / "composition.json", summary)
    return summary


def run_train_nominal(stage: NominalStage) -> dict[str, Any]:
    """Record expert demos, clone them, save the frozen actor, evaluate it."""
    task = make_task(stage.task)
    out = Path(stage.run_dir) / "nominal"
    clock = Stopwatch()
    seed_everything(stage.bc.seed)
    obs, actions, demo_stats = record_demonstrations(task, stage.bc, progress=stage.progress)
    env = task.make_env()
    low, high = box_bounds(env)
    env.close()
    actor = train_bc(obs, actions, low, high, stage.bc, progress=stage.progress,
                     log_fn=CSVLogger(out / "metrics.csv"))
    save_nominal(out / "actor.pt", actor, stage.bc, task.name)
    write_run_record(out, stage)
    summary: dict[str, Any] = {"checkpoint": str(out / "actor.pt"), **demo_stats,
                               "train_seconds": round(clock.seconds, 2)}
    if stage.eval_episodes > 0:
        summary["eval"] = evaluate_nominal(stage.task, out / "actor.pt", stage.eval_episodes,
                                           stage.results_dir, stage.progress,
                                           train_seconds=clock.seconds)
    atomic_write_json(out / "summary.json", summary)
    return summary


def evaluate_nominal(task_name: str, checkpoint: Path, episodes: int,
                     results_dir: Path | None, progress: bool = True,
                     train_seconds: float | None = None) -> dict[str, float]:
    """Evaluate a saved nominal on the held-out seeds; optionally write results/."""
    task = make_task(task_name)
    actor, _ = load_nominal(checkpoint)
    clock = Stopwatch()
    seeds = eval_seeds(episodes)
    summary, per_episode = evaluate_policy(task, lambda env: make_nominal(task, env, actor),
                                           seeds, progress=progress)
    if results_dir is not None:
        from guardrl.report import write_results

        write_results(Path(results_dir) / task_name / "nominal.json", {
            **_result_header(clock.seconds, train_seconds=train_seconds),
            "task": task_name, "protocol": "nominal", "seeds": [seeds[0], seeds[-1]],
            "episodes": episodes, "methods": {"nominal": summary},
            "per_episode": {"nominal": [dataclasses.asdict(e) for e in per_episode]},
        })
    return summary


def future_hard(hard: np.ndarray, episode: np.ndarray, horizon: int) -> np.ndarray:
    """E_K(t) = 1 if any of c_hard(s_t … s_{t+K}) is 1 within the same episode."""
    event = hard.astype(bool).copy()
    n = len(hard)
    for k in range(1, horizon + 1):
        same = episode[k:] == episode[: n - k]
        event[: n - k] |= same & hard[k:].astype(bool)
    return event.astype(np.float32)


def discounted_hit(hard: np.ndarray, episode: np.ndarray, gamma: float) -> np.ndarray:
    """Monte-Carlo counterpart of Q_H: γ^k for the first hard frame s_{t+k} (k ≥ 0) of the
    same episode, 0 if none is recorded (episode ends censor it, so this is a lower bound)."""
    out = np.zeros(len(hard), dtype=np.float64)
    running = 0.0
    for i in range(len(hard) - 1, -1, -1):
        if i == len(hard) - 1 or episode[i + 1] != episode[i]:
            running = 0.0
        running = 1.0 if hard[i] > 0 else gamma * running
        out[i] = running
    return out


def critic_quality(critic: SafetyCritic, data: OfflineDataset, horizon: int,
                   ) -> dict[str, Any]:
    """AUROC and calibration of Q_H on ``data``.

    * ``auroc``: Q_H as a score for the event E_K (see :func:`future_hard`);
      ``auroc_from_safe`` restricts to states not yet in collision (c_hard(s_t) = 0): can
      the critic see a collision coming, rather than recognise one that has happened.
    * ``ece``: calibration of Q_H against E_K (Q_H is not a K-step probability, so this
      measures how far the two differ rather than a defect);
      ``ece_discounted``: against the Monte-Carlo discounted hit γ_H^k of the behaviour
      data (:func:`discounted_hit`), the quantity Eq. 4.8 bootstraps.
    """
    with torch.no_grad():
        risk = critic.hard_risk(torch.as_tensor(data.features),
                                torch.as_tensor(data.actions)).numpy()
    event = future_hard(data.hard, data.episode, horizon)
    safe = data.hard == 0
    result: dict[str, Any] = {
        "transitions": len(data),
        "event_rate": float(event.mean()),
        "auroc": auroc(risk, event),
        "auroc_from_safe": auroc(risk[safe], event[safe]) if 0 < event[safe].mean() < 1
        else float("nan"),
        "mean_hard_risk": float(risk.mean()),
    }
    cal = calibration(risk, event, n_bins=10)
    result["ece"] = float(cal["ece"])
    result["calibration"] = {k: cal[k] for k in ("bin_edges", "counts", "mean_predicted",
                                                "observed")}
    hit = discounted_hit(data.hard, data.episode, critic.config.hard_discount)
    edges = np.linspace(0.0, 1.0, 11)
    bins = np.clip(np.digitize(risk, edges[1:-1]), 0, 9)
    gaps = [abs(risk[bins == b].mean() - hit[bins == b].mean()) * np.mean(bins == b)
            for b in range(10) if np.any(bins == b)]
    result["ece_discounted"] = float(np.sum(gaps))
    result["mean_discounted_hit"] = float(hit.mean())
    return result


def run_train_critic(stage: CriticStage) -> dict[str, Any]:
    """Train the offline critic (and the shuffled-label control), report held-out quality."""
    task = make_task(stage.task)
    if stage.critic.feature_dim != task.feature_dim:
        raise ConfigError(
            f"critic.feature_dim is {stage.critic.feature_dim} but task {task.name} has "
            f"{task.feature_dim} features {task.feature_names}"
        )
    out = Path(stage.run_dir) / "critic"
    data = load_dataset(Path(stage.run_dir) / "dataset")
    rng = seed_everything(stage.critic.seed)
    train, test = data.split_by_episode(1.0 - stage.holdout_fraction, rng)
    clock = Stopwatch()
    write_run_record(out, stage)
    results: dict[str, Any] = {}
    variants = [("critic", train.critic_arrays())]
    if stage.shuffled_control:
        arrays = dict(train.critic_arrays())
        perm = np.random.default_rng(stage.critic.seed + 1).permutation(len(train))
        arrays["hard"], arrays["soft"] = arrays["hard"][perm], arrays["soft"][perm]
        variants.append(("shuffled", arrays))
    for name, arrays in variants:
        critic = SafetyCritic(stage.critic)
        trainer = CriticTrainer(critic)
        trainer.fit(arrays, rng=np.random.default_rng(stage.critic.seed),
                    log_fn=CSVLogger(out / f"{name}_metrics.csv"), progress=stage.progress)
        save_critic(out / f"{name}.pt", critic, extra={"task": task.name, "labels": name,
                                                     "feature_names": list(task.feature_names)})
        results[name] = critic_quality(critic, test, stage.event_horizon)
    summary = {"checkpoint": str(out / "critic.pt"), "train_transitions": len(train),
               "heldout_transitions": len(test), "event_horizon": stage.event_horizon,
               "wall_clock_seconds": round(clock.seconds, 2), "quality": results}
    atomic_write_json(out / "quality.json", summary)
    if stage.results_dir is not None:
        from guardrl.report import write_results

        write_results(Path(stage.results_dir) / task.name / "critic_quality.json", {
            **_result_header(clock.seconds), "task": task.name, "protocol": "critic_quality",
            **summary,
        })
    return summary


__all__ = [
    "CollectStage",
    "CriticStage",
    "NominalStage",
    "evaluate_nominal",
    "run_collect",
    "run_train_critic",
    "run_train_nominal",
]
