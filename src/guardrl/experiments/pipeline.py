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
import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from guardrl import __version__
from guardrl.baselines.recovery_rl import RecoveryRLConfig
from guardrl.data.collect import CollectConfig, collect
from guardrl.data.dataset import OfflineDataset, load_dataset, save_dataset
from guardrl.errors import ArtifactError, ConfigError
from guardrl.evaluation.rollout import Stopwatch, eval_seeds, evaluate_policy, machine_info
from guardrl.io import atomic_torch_save, atomic_write_json, seed_everything, write_run_record
from guardrl.logger import CSVLogger
from guardrl.nominal.bc import (
    BCConfig,
    box_bounds,
    record_demonstrations,
    save_nominal,
    train_bc,
)
from guardrl.nominal.load import load_frozen_nominal, load_run_nominal
from guardrl.nominal.sac_her import SACHERConfig
from guardrl.runtime.config import GuardConfig
from guardrl.tasks import make_task
from guardrl.training.critic import (
    CriticConfig,
    CriticTrainer,
    SafetyCritic,
    auroc,
    calibration,
    save_critic,
)
from guardrl.training.online import OnlineConfig
from guardrl.training.recovery import RecoveryConfig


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
    """``guardrl train-nominal TASK``: train the nominal (behaviour cloning of the expert,
    or SAC + HER for task success), freeze it, evaluate it."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; the actor goes to ``run_dir/nominal/actor.pt``."""
    bc: BCConfig = field(default_factory=BCConfig)
    """Behaviour-cloning parameters (``kind = bc``)."""
    kind: str = "bc"
    """How the nominal is trained: ``bc`` (PointMaze, Meta-World) or ``sac_her`` (Panda,
    Table B.5)."""
    sac_her: SACHERConfig = field(default_factory=SACHERConfig)
    """SAC + HER parameters (``kind = sac_her``)."""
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


CODE_PATHS = ("src", "benchmarks", "pyproject.toml", "constraints.txt", "Makefile")
"""What a result depends on: a change elsewhere (README, results) does not make it dirty."""

_COMMIT_AT_START: str | None = None


def git_commit() -> str:
    """The git commit the running code came from, read once when the process first asks
    (a stage asks as it starts), with ``+dirty`` if code files differed from it then."""
    global _COMMIT_AT_START
    if _COMMIT_AT_START is None:
        try:
            head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                  check=True, timeout=5).stdout.strip()
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no",
                                    "--", *CODE_PATHS], capture_output=True, text=True,
                                   check=True, timeout=5).stdout
            _COMMIT_AT_START = head + ("+dirty" if dirty.strip() else "")
        except (OSError, subprocess.SubprocessError):
            _COMMIT_AT_START = "unknown"
    return _COMMIT_AT_START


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
    git_commit()  # pin the provenance stamp to the code this run started from
    task = make_task(stage.task)
    clock = Stopwatch()
    seed_everything(stage.collect.seed)
    partial = Path(stage.run_dir) / "collect_partial.pt"
    episodes, scale = collect(task, stage.collect, progress=stage.progress, checkpoint=partial)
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
    partial.unlink(missing_ok=True)
    write_run_record(path, stage, name="collect_config.json")
    composition = OfflineDataset.from_episodes(episodes).composition()
    summary = {"dataset": str(path), "potential_scale": scale,
               "wall_clock_seconds": round(clock.seconds, 2), **composition}
    atomic_write_json(path / "composition.json", summary)
    return summary


NOMINAL_KINDS = ("bc", "sac_her")


def run_train_nominal(stage: NominalStage) -> dict[str, Any]:
    """Train the nominal its stage's ``kind`` names, save it frozen, evaluate it."""
    if stage.kind not in NOMINAL_KINDS:
        raise ConfigError(f"train-nominal kind must be one of {NOMINAL_KINDS}, got "
                          f"{stage.kind!r}")
    if stage.kind == "sac_her":
        return run_train_sac_her(stage)
    git_commit()  # pin the provenance stamp to the code this run started from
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
    return _finish_nominal(stage, out, demo_stats, clock)


def _finish_nominal(stage: NominalStage, out: Path, stats: dict[str, Any],
                    clock: Stopwatch) -> dict[str, Any]:
    """The nominal's ``summary.json``: checkpoint, training stats and time, and its
    evaluation on held-out episodes when ``stage.eval_episodes`` > 0."""
    summary: dict[str, Any] = {"checkpoint": str(out / "actor.pt"), **stats,
                               "train_seconds": round(clock.seconds, 2)}
    if stage.eval_episodes > 0:
        summary["eval"] = evaluate_nominal(stage.task, out / "actor.pt", stage.eval_episodes,
                                           stage.results_dir, stage.progress,
                                           train_seconds=clock.seconds)
    atomic_write_json(out / "summary.json", summary)
    return summary


def run_train_sac_her(stage: NominalStage) -> dict[str, Any]:
    """SAC + HER for task success only (Table B.5), resumable; export the frozen actor."""
    from guardrl.nominal.sac_her import save_sac_her, train_sac_her

    git_commit()  # pin the provenance stamp to the code this run started from
    task = make_task(stage.task)
    make_goal_env = getattr(task, "make_goal_env", None)
    if make_goal_env is None:
        raise ConfigError(f"task {task.name} has no goal-conditioned env for SAC + HER")
    out = Path(stage.run_dir) / "nominal"
    clock = Stopwatch()
    seed_everything(stage.sac_her.seed)
    write_run_record(out, stage)
    model, stats = train_sac_her(make_goal_env, stage.sac_her, out, progress=stage.progress,
                                 log_fn=CSVLogger(out / "metrics.csv"))
    save_sac_her(out / "actor.pt", model, stage.sac_her, task.name)
    return _finish_nominal(stage, out, stats, clock)


def evaluate_nominal(task_name: str, checkpoint: Path, episodes: int,
                     results_dir: Path | None, progress: bool = True,
                     train_seconds: float | None = None) -> dict[str, float]:
    """Evaluate a saved nominal on the held-out seeds; optionally write results/."""
    task = make_task(task_name)
    make_nominal = load_frozen_nominal(task, checkpoint)
    clock = Stopwatch()
    seeds = eval_seeds(episodes)
    summary, per_episode = evaluate_policy(task, make_nominal, seeds, progress=progress)
    if results_dir is not None:
        from guardrl.evaluation.report import write_results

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


def fit_resumable(trainer: CriticTrainer, arrays: dict[str, np.ndarray], seed: int,
                  log_fn: Any, progress: bool, checkpoint: Path) -> None:
    """``trainer.fit`` for ``config.steps`` updates, checkpointed at every log step (500
    updates) to ``checkpoint`` and resumed from it after an interruption."""

    from guardrl.io import rng_from_state, rng_state

    critic, total = trainer.critic, trainer.config.steps
    rng = np.random.default_rng(seed)
    if checkpoint.is_file():
        try:
            payload = torch.load(checkpoint, map_location="cpu", weights_only=True)
            critic.load_state_dict(payload["critic"])
            trainer.q_optimizer.load_state_dict(payload["q_optimizer"])
            trainer.v_optimizer.load_state_dict(payload["v_optimizer"])
            trainer.num_updates = int(payload["updates"])
            rng = rng_from_state(payload["rng"])
        except Exception as exc:  # a damaged checkpoint: say so rather than start over
            raise ArtifactError(f"cannot resume critic training from {checkpoint}: {exc}; "
                                "delete it to start afresh") from exc

    def log_and_checkpoint(step: int, values: dict[str, float]) -> None:
        log_fn(step, values)
        atomic_torch_save(checkpoint, {
            "critic": critic.state_dict(), "updates": trainer.num_updates,
            "q_optimizer": trainer.q_optimizer.state_dict(),
            "v_optimizer": trainer.v_optimizer.state_dict(), "rng": rng_state(rng)})

    remaining = total - trainer.num_updates
    if remaining > 0:
        trainer.fit(arrays, steps=remaining, rng=rng, log_fn=log_and_checkpoint,
                    progress=progress)


def run_train_critic(stage: CriticStage) -> dict[str, Any]:
    """Train the offline critic (and the shuffled-label control), report held-out quality."""
    git_commit()  # pin the provenance stamp to the code this run started from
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
        fit_resumable(CriticTrainer(critic), arrays, stage.critic.seed,
                      CSVLogger(out / f"{name}_metrics.csv"), stage.progress,
                      out / f"{name}_training.pt")
        save_critic(out / f"{name}.pt", critic, extra={"task": task.name, "labels": name,
                                                     "feature_names": list(task.feature_names)})
        (out / f"{name}_training.pt").unlink(missing_ok=True)
        results[name] = critic_quality(critic, test, stage.event_horizon)
    summary = {"checkpoint": str(out / "critic.pt"), "train_transitions": len(train),
               "heldout_transitions": len(test), "event_horizon": stage.event_horizon,
               "wall_clock_seconds": round(clock.seconds, 2), "quality": results}
    atomic_write_json(out / "quality.json", summary)
    if stage.results_dir is not None:
        from guardrl.evaluation.report import write_results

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


# -- the guardrail: online learning and evaluation (Sec. 4.5–4.7, Tables 5.1, 5.3) -----

VARIANTS = {
    "guardrail": {"soft_correction": True, "recovery": True},
    "soft_only": {"soft_correction": True, "recovery": False},
    "recovery_only": {"soft_correction": False, "recovery": True},
    "guardrail_warm": {"soft_correction": True, "recovery": True, "warm_start": True},
}
"""The ablation variants of Table 5.3 (switches of one guard), and the full guard with the
warm start of Sec. 6.3 (:attr:`GuardConfig.warm_start`)."""


@dataclass(frozen=True)
class OnlineStage:
    """``guardrl train-guard TASK``: online guardrail learning from the offline critic."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; reads dataset/, nominal/, critic/; writes ``online/seed<seed>/``."""
    online: OnlineConfig
    """Online learning parameters (Table B.2)."""
    guard: GuardConfig
    """Guard cascade parameters (Table B.3)."""
    recovery: RecoveryConfig
    """Recovery Actor parameters (Table B.4)."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class EvaluateStage:
    """``guardrl evaluate TASK``: Nominal and each guard variant on identical held-out seeds."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with nominal/ and online/seed<k>/ for each training seed."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Online-training seeds to evaluate (mean and std over them)."""
    episodes: int = 100
    """Held-out evaluation episodes per training seed (the same seeds for every method)."""
    methods: tuple[str, ...] = ("nominal", "guardrail", "soft_only", "recovery_only")
    """Rows to evaluate: nominal and any of the guard variants."""
    results_dir: Path | None = None
    """Where to write ``<task>/<protocol>.json`` + ``.md`` + figures (None: run folder only)."""
    protocol: str = "guardrail"
    """Name of the results file (``guardrail``, ``narrow_wall``, ``perturbed``, …)."""
    perturb: bool = False
    """Velocity-perturbation stress test (Sec. 5.1.2.2): forced pushes toward the nearest
    wall, with 10-step post-perturbation survival reported as ``survival_10``."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        unknown = [m for m in self.methods if m not in ("nominal", "dwa", *VARIANTS)
                   and not _is_recovery_rl(m)]
        if unknown:
            raise ConfigError(f"unknown methods {sorted(unknown)}; choose from nominal, dwa, "
                              f"{', '.join(VARIANTS)}, recovery_rl, recovery_rl_eps<x>")
        if self.episodes < 1 or not self.training_seeds:
            raise ConfigError("evaluate needs episodes ≥ 1 and at least one training seed")


def _is_recovery_rl(method: str) -> bool:
    if method == "recovery_rl":
        return True
    if method.startswith("recovery_rl_eps"):
        try:
            return 0.0 <= float(method.removeprefix("recovery_rl_eps")) <= 1.0
        except ValueError:
            return False
    return False


def nominal_actions(policy: Any, episodes: list[Any]) -> list[np.ndarray]:
    """a_nom at every stored state of each episode (one batched forward per episode)."""
    out = []
    for episode in episodes:
        obs = episode.observations
        n = len(episode.safety["clearance"])
        rows = [{k: v[i] for k, v in obs.items()} if isinstance(obs, dict) else obs[i]
                for i in range(n)]
        out.append(np.asarray(policy.batch(rows), dtype=np.float32))
    return out


def online_dir(run_dir: Path, seed: int) -> Path:
    return Path(run_dir) / "online" / f"seed{seed}"


def run_train_guard(stage: OnlineStage) -> dict[str, Any]:
    """Online guardrail learning; resumes from ``online/seed<k>/checkpoint.pt`` if present."""
    from guardrl.data.dataset import load_episodes
    from guardrl.data.labels import LabelConfig
    from guardrl.training.critic import load_critic
    from guardrl.training.online import OnlineLearner, offline_transitions

    task = make_task(stage.task)
    run_dir = Path(stage.run_dir)
    out = online_dir(run_dir, stage.online.seed)
    clock = Stopwatch()
    seed_everything(stage.online.seed)
    episodes, meta = load_episodes(run_dir / "dataset")
    make_nominal = load_run_nominal(task, run_dir)
    critic, _ = load_critic(run_dir / "critic" / "critic.pt")
    env = task.make_env()
    try:
        nominal = make_nominal(env)
        offline = offline_transitions(episodes, nominal_actions(nominal, episodes), stage.online,
                                      task)
        labels = LabelConfig(**meta["metadata"]["labels"])
        learner = OnlineLearner(task, nominal, critic, offline, labels,
                                float(meta["metadata"]["potential_scale"]), stage.online,
                                stage.guard, stage.recovery, env)
        write_run_record(out, stage)
        state = learner.train(out / "checkpoint.pt", progress=stage.progress,
                              log_fn=CSVLogger(out / "metrics.csv"))
    finally:
        env.close()
    save_guard_artifacts(out, state.critic, state.recovery, stage)
    history = state.history[-50:]
    summary = {"run": str(out), "steps": state.step, "episodes": state.episode,
               "updates": state.updates, "wall_clock_seconds": round(clock.seconds, 2),
               "last50_collision_rate": float(np.mean([h["collisions"] > 0 for h in history])),
               "last50_success_rate": float(np.mean([h["success"] for h in history]))}
    atomic_write_json(out / "summary.json", summary)
    return summary


def save_guard_artifacts(out: Path, critic: SafetyCritic, recovery: Any,
                         stage: OnlineStage) -> None:
    """The trained guard: online critic, Recovery Actor, the configs that built them."""

    save_critic(out / "critic.pt", critic, extra={"task": stage.task, "labels": "online"})
    atomic_torch_save(out / "recovery.pt", {
        "format": "guardrl.recovery", "version": __version__,
        "config": dataclasses.asdict(stage.recovery), "feature_dim": recovery.feature_dim,
        "action_dim": recovery.action_dim, "state_dict": recovery.state_dict()})
    atomic_write_json(out / "guard.json", {"guard": stage.guard, "recovery": stage.recovery})


def load_guard(task_name: str, out: Path, reference_critic: Path, variant: str,
               low: np.ndarray, high: np.ndarray,
               deploy: dict[str, dict[str, Any]] | None = None) -> Any:
    """Rebuild a trained guard (one of :data:`VARIANTS`) from ``online/seed<k>/``.

    ``deploy`` overrides fields of the trained configs at deployment, as
    ``{"guard": {GuardConfig field: value}, "recovery": {RecoveryConfig field: value}}``
    (thresholds, the Recovery residual scale); None deploys the guard as trained."""
    import json

    from guardrl.runtime.config import GuardConfig
    from guardrl.runtime.guard import Guardrail
    from guardrl.training.critic import load_critic
    from guardrl.training.recovery import RecoveryActor, RecoveryConfig

    out = Path(out)
    if not (out / "guard.json").is_file():
        raise ArtifactError(f"no trained guard in {out}; run `guardrl train-guard "
                            f"{task_name}` first")
    configs = json.loads((out / "guard.json").read_text())
    deploy = deploy or {}
    unknown = set(deploy) - {"guard", "recovery"}
    if unknown:
        raise ConfigError(f"deploy overrides take 'guard' and 'recovery', got {sorted(unknown)}")
    guard_config = GuardConfig(**{**configs["guard"], **deploy.get("guard", {}),
                                  **VARIANTS[variant]})
    recovery_config = RecoveryConfig(**{**configs["recovery"], **deploy.get("recovery", {})})
    critic, _ = load_critic(out / "critic.pt")
    reference, _ = load_critic(reference_critic)
    payload = torch.load(out / "recovery.pt", map_location="cpu", weights_only=True)
    recovery = RecoveryActor(payload["feature_dim"], payload["action_dim"], recovery_config,
                             low, high)
    recovery.load_state_dict(payload["state_dict"])
    return Guardrail(critic, guard_config, low, high, recovery=recovery, reference=reference)


def method_policy(task: Any, env: Any, method: str, run_dir: Path, training_seed: int,
                  make_nominal: Any, deploy: dict[str, dict[str, Any]] | None = None) -> Any:
    """The policy of one results row for ``env``: ``nominal``, ``dwa``, a guard variant of
    :data:`VARIANTS` or ``recovery_rl[_eps<x>]``, from the trained artifacts in ``run_dir``;
    ``make_nominal`` is the frozen nominal's factory (:func:`load_run_nominal`); ``deploy``
    overrides the trained guard's configs (:func:`load_guard`)."""
    from guardrl.evaluation.rollout import GuardedPolicy

    run_dir = Path(run_dir)
    low, high = box_bounds(env)
    nominal = make_nominal(env)
    if method == "nominal":
        return nominal
    if method == "dwa":
        from guardrl.baselines.dwa import DWAConfig, DWAPolicy
        from guardrl.tasks.pointmaze import PointMazeTask

        if not isinstance(task, PointMazeTask):
            raise ConfigError(f"the DWA baseline is for PointMaze, not {task.name}")
        return DWAPolicy(task, env, nominal, DWAConfig(), seed=training_seed)
    if _is_recovery_rl(method):
        from guardrl.baselines.recovery_rl import load_recovery_rl

        eps = None if method == "recovery_rl" else float(method.removeprefix("recovery_rl_eps"))
        switch = load_recovery_rl(run_dir / "recovery_rl" / f"seed{training_seed}",
                                  low, high, threshold=eps)
        return GuardedPolicy(task, env, nominal, switch)
    if method not in VARIANTS:
        raise ConfigError(f"unknown method {method!r}")
    guard = load_guard(task.name, online_dir(run_dir, training_seed),
                       run_dir / "critic" / "critic.pt", method, low, high, deploy)
    return GuardedPolicy(task, env, nominal, guard)


def run_evaluate(stage: EvaluateStage) -> dict[str, Any]:
    """Nominal and guard variants on the same held-out seeds, per training seed."""
    git_commit()  # pin the provenance stamp to the code this run started from
    from guardrl.evaluation.rollout import summarize_over_seeds

    task = make_task(stage.task)
    run_dir = Path(stage.run_dir)
    clock = Stopwatch()
    make_nominal = load_run_nominal(task, run_dir)
    env = task.make_env()
    low, high = box_bounds(env)
    env.close()
    seeds = eval_seeds(stage.episodes)
    per_seed: dict[str, list[dict[str, float]]] = {m: [] for m in stage.methods}
    per_episode: dict[str, list[Any]] = {m: [] for m in stage.methods}
    traces: dict[str, list[list[dict[str, Any]]]] = {}
    for training_seed in stage.training_seeds:
        for method in stage.methods:
            if method == "nominal" and per_seed["nominal"]:
                per_seed["nominal"].append(per_seed["nominal"][0])  # deterministic: same row
                continue

            def make_policy(env: Any, method: str = method,
                            training_seed: int = training_seed) -> Any:
                return method_policy(task, env, method, run_dir, training_seed, make_nominal)

            perturbed: list[Any] = []

            def build(env: Any, inner: Any = make_policy, keep: list[Any] = perturbed) -> Any:
                if not stage.perturb:
                    return inner(env)
                from guardrl.evaluation.perturb import PerturbationConfig, PerturbedPolicy

                # the same schedule seed for every method and training seed: same pushes
                keep.append(PerturbedPolicy(task, env, inner(env), PerturbationConfig(), seed=0))
                return keep[-1]

            first = training_seed == stage.training_seeds[0]
            method_traces: list[list[dict[str, Any]]] | None = [] if first else None
            summary, episodes = evaluate_policy(task, build, seeds,
                                                progress=stage.progress, traces=method_traces)
            if stage.perturb:
                summary["survival_10"] = float(perturbed[-1].survival())
            if method_traces is not None:
                traces[method] = method_traces
            per_seed[method].append(summary)
            per_episode[method].append([dataclasses.asdict(e) for e in episodes])
    methods = {m: summarize_over_seeds(rows) for m, rows in per_seed.items()}
    result = {**_result_header(clock.seconds), "task": task.name, "protocol": stage.protocol,
              "training_seeds": list(stage.training_seeds), "episodes": stage.episodes,
              "seeds": [seeds[0], seeds[-1]], "methods": methods,
              "per_seed": per_seed, "per_episode": per_episode}
    out = Path(stage.results_dir) / task.name if stage.results_dir else run_dir / "evaluation"
    from guardrl.evaluation.report import write_results

    write_results(out / f"{stage.protocol}.json", result)
    figures: list[str] = []
    if "nominal" in traces and "guardrail" in traces and hasattr(task, "walls"):
        from guardrl.evaluation.report import render_maze_figures, select_representative

        walls_env = task.make_env()
        walls = task.walls(walls_env)
        walls_env.close()
        index = select_representative(per_episode["nominal"][0], per_episode["guardrail"][0])
        figure_data = {
            "task": task.name, "training_seed": stage.training_seeds[0],
            "walls": {"centers": walls.centers, "half_sizes": walls.half_sizes},
            "representative": {"episode_seed": seeds[index],
                               **{m: traces[m][index] for m in ("nominal", "guardrail")}},
            "collisions": {m: _collision_points(t) for m, t in traces.items()},
        }
        atomic_write_json(out / f"{stage.protocol}_figure_data.json", figure_data)
        figures = render_maze_figures(figure_data, out, prefix=stage.protocol)
    elif "nominal" in traces and "guardrail" in traces and hasattr(task, "layout_of"):
        from guardrl.evaluation.report_panda import panda_figure_data, render_panda_figures

        figure_data = panda_figure_data(task, seeds, traces, stage.training_seeds[0])
        atomic_write_json(out / f"{stage.protocol}_figure_data.json", figure_data)
        figures = render_panda_figures(figure_data, out, prefix=stage.protocol)
    return {"results": str(out / f"{stage.protocol}.json"), "figures": figures,
            "methods": methods,
            "wall_clock_seconds": round(clock.seconds, 2)}


def _collision_points(traces: list[list[dict[str, Any]]]) -> list[list[float]]:
    """Positions of every hard frame (the state after a step flagged ``hard_next``)."""
    points = []
    for trace in traces:
        for step, nxt in zip(trace[:-1], trace[1:], strict=True):
            if step.get("hard_next"):
                points.append(nxt["position"])
    return points


@dataclass(frozen=True)
class LatencyStage:
    """``guardrl bench-latency TASK``: per-decision wall time of a trained guard, one thread."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with a trained guard in ``online/seed<training_seed>/``."""
    training_seed: int = 0
    """Which trained guard to time."""
    states: int = 3000
    """Guard inputs recorded from a guarded evaluation (held-out seeds) to decide on."""
    reference_states: int = 300
    """States of the forced soft path also decided by the torch-autograd reference path."""
    batch_sizes: tuple[int, ...] = (1, 16, 64, 256)
    """Numbers N of environments decided in one ``decide_batch`` call (throughput)."""
    results_dir: Path | None = None
    """Where results go: ``<task>/latency.json`` + ``.md`` (None: print only)."""
    json: bool = False
    """Write ``latency.json`` + ``.md`` at the top of ``results_dir`` instead (the figure the
    README quotes for the real-time budget)."""

    def __post_init__(self) -> None:
        if self.states < 1 or self.reference_states < 0:
            raise ConfigError(f"states must be >= 1 and reference_states >= 0, got "
                              f"{self.states} and {self.reference_states}")
        if not self.batch_sizes or min(self.batch_sizes) < 1:
            raise ConfigError(f"batch_sizes must be >= 1, got {self.batch_sizes}")


def run_bench_latency(stage: LatencyStage) -> dict[str, Any]:
    """Time the guard per forced path, as deployed, against the reference path, with warm
    start and batched, on states recorded from a real guarded evaluation (one thread)."""
    git_commit()  # pin the provenance stamp to the code this run started from
    import os

    from threadpoolctl import threadpool_limits

    from guardrl.evaluation import latency
    from guardrl.runtime.guard import Guardrail
    from guardrl.runtime.reference import ReferenceGuard

    torch.set_num_threads(1)
    clock = Stopwatch()
    task = make_task(stage.task)
    run_dir = Path(stage.run_dir)
    env = task.make_env()
    low, high = box_bounds(env)
    trained = load_guard(task.name, online_dir(run_dir, stage.training_seed),
                         run_dir / "critic" / "critic.pt", "guardrail", low, high)
    try:
        nominal = load_run_nominal(task, run_dir)(env)
        with threadpool_limits(limits=1):
            states = latency.record_states(task, env, nominal, trained, eval_seeds(200),
                                           stage.states)
    finally:
        env.close()
    sources = trained.sources()

    def forced(path: str, **changes: Any) -> Guardrail:
        config = dataclasses.replace(latency.forced_config(trained.config, path), **changes)
        return Guardrail(sources["critic"], config, low, high, recovery=sources["recovery"],
                         reference=sources["reference"])

    paths: dict[str, Any] = {}
    with threadpool_limits(limits=1):
        deployed, deployed_tiers, _ = latency.time_path(trained, states, reset_each=False)
        for path in latency.PATHS:
            seconds, tiers, _ = latency.time_path(forced(path), states)
            paths[path] = {**latency.summarize_us(seconds), "tiers": tiers}
        fast = forced("soft")
        fast_s, _, fast_actions = latency.time_path(fast, states, limit=stage.reference_states)
        ref = ReferenceGuard(sources["critic"], fast.config, low, high,
                             recovery=sources["recovery"], reference=sources["reference"])
        ref_s, ref_actions = latency.time_reference(ref, states, stage.reference_states)
        warm = {}
        for flag in (False, True):
            seconds, tiers, _ = latency.time_path(forced("soft", warm_start=flag), states,
                                                  reset_each=False)
            warm["on" if flag else "off"] = {**latency.summarize_us(seconds), "tiers": tiers}
        batched = [latency.time_batched(trained, states, n) for n in stage.batch_sizes]
    deployed_summary = {"all": latency.summarize_us(deployed), "tiers": deployed_tiers}
    fast_med = latency.summarize_us(fast_s)["median_us"]
    ref_sum = latency.summarize_us(ref_s)
    result = {
        **_result_header(clock.seconds), "task": task.name, "protocol": "latency",
        "threads": {"torch": torch.get_num_threads(),
                    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
                    "blas": "limited to 1 thread (threadpoolctl)"},
        "guard": {k: getattr(trained.config, k) for k in ("candidates", "refine",
                                                         "projection_steps")},
        "states": len(states), "episodes": int(states.episode_starts.size),
        "paths_us": paths, "deployed": deployed_summary,
        "reference": {"states": len(ref_s), "reference_us": ref_sum,
                      "fast_us": latency.summarize_us(fast_s),
                      "speedup_median": ref_sum["median_us"] / fast_med,
                      "max_action_difference": float(np.max(np.abs(fast_actions - ref_actions)))
                      if len(ref_s) else None},
        "warm_start_soft_us": warm, "batched": batched,
    }
    if stage.results_dir is not None:
        from guardrl.evaluation.report import write_results

        where = Path(stage.results_dir) if stage.json else Path(stage.results_dir) / task.name
        write_results(where / "latency.json", result)
    return result


@dataclass(frozen=True)
class ReproduceStage:
    """``guardrl reproduce TASK``: every stage from data collection to figures, resumable.

    Stages whose artifacts already exist are skipped; an interrupted online run resumes
    from its checkpoint. Budgets default to the presets (the thesis's values).
    """

    task: str
    """Task name."""
    run_dir: Path
    """Run folder for every stage's artifacts."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Online-training seeds."""
    online_steps: int = 100_000
    """Online interaction steps per training seed (Table B.2: 100,000)."""
    nominal_steps: int | None = None
    """SAC + HER training steps of an RL-trained nominal (None: the preset's, Table B.5)."""
    episodes: int = 100
    """Held-out evaluation episodes per training seed."""
    recovery_rl_steps: int | None = None
    """Online steps of the Recovery RL baseline where reproduce trains it (Meta-World;
    None: the preset's)."""
    results_dir: Path = Path("results")
    """Where the results JSON, tables and figures go."""
    progress: bool = True
    """Show progress bars."""


ONLINE_STEPS_PER_SECOND = 100.0
"""Online-learning throughput measured on the 2-core reference machine (PointMaze: 30,000
steps in 214–323 s per seed, results/pointmaze-*/reproduce.json)."""


SAC_HER_STEPS_PER_SECOND = 55.0
"""SAC + HER nominal training throughput on the reference machine (Panda: 40,000 steps of
SAC + HER in 583 s, results/panda-reach-obstacle/nominal.json, and in 911 s at commit
6f23124 with other jobs on both cores)."""


def expected_seconds(stage: ReproduceStage) -> float:
    """A rough wall-time estimate from throughputs measured on the reference machine."""
    from guardrl.experiments import presets

    online = len(stage.training_seeds) * stage.online_steps / ONLINE_STEPS_PER_SECOND
    evaluation = 4 * len(stage.training_seeds) * stage.episodes * 0.15
    nominal = presets.nominal_stage(stage.task)
    training = 0.0  # an RL-trained nominal dominates the offline stages
    if nominal.kind == "sac_her":
        training = (stage.nominal_steps or nominal.sac_her.total_steps) / SAC_HER_STEPS_PER_SECOND
    return 40 + 40 + 450 + training + online + evaluation


STAGE_LEDGER = "reproduce_stages.json"
"""Per run folder: the wall time (and commit) of the invocation that last ran each stage of
``guardrl reproduce``, so a resumed reproduction still reports what every stage cost."""


def read_stage_ledger(run_dir: Path) -> dict[str, dict[str, Any]]:
    """The run folder's :data:`STAGE_LEDGER` ({} if there is none yet)."""
    path = Path(run_dir) / STAGE_LEDGER
    if not path.is_file():
        return {}
    try:
        ledger = json.loads(path.read_text())
        if not isinstance(ledger, dict) or not all(
                isinstance(e, dict) and isinstance(e.get("seconds"), (int, float))
                for e in ledger.values()):
            raise ValueError("expected {stage: {\"seconds\": number, ...}}")
    except ValueError as exc:
        raise ConfigError(f"{path}: unreadable stage ledger ({exc}); it only records stage "
                          f"wall times, so delete it to start a new one") from exc
    return ledger


def run_reproduce(stage: ReproduceStage, say: Any = None) -> dict[str, Any]:
    """Run (or resume) the whole pipeline for ``stage.task``; ``say`` prints progress."""
    from guardrl.experiments import presets

    say = say or (lambda _msg: None)
    run_dir, task = Path(stage.run_dir), stage.task
    clock = Stopwatch()
    timings: dict[str, float] = {}
    ledger = read_stage_ledger(run_dir)

    def timed(name: str, fn: Any, arg: Any) -> Any:
        start = Stopwatch()
        say(f"[{clock.seconds / 60:5.1f} min] {name} ...")
        out = fn(arg)
        timings[name] = round(start.seconds, 1)
        ledger[name] = {"seconds": timings[name], "git_commit": git_commit()}
        atomic_write_json(run_dir / STAGE_LEDGER, ledger)
        return out

    if not (run_dir / "dataset" / "guardrl.json").is_file():
        timed("collect", run_collect,
              dataclasses.replace(presets.collect_stage(task), run_dir=run_dir,
                                  progress=stage.progress))
    if not (run_dir / "nominal" / "actor.pt").is_file():
        nominal = presets.nominal_stage(task)
        if stage.nominal_steps is not None:
            nominal = dataclasses.replace(nominal, sac_her=dataclasses.replace(
                nominal.sac_her, total_steps=stage.nominal_steps))
        timed("train-nominal", run_train_nominal,
              dataclasses.replace(nominal, run_dir=run_dir, results_dir=stage.results_dir,
                                  progress=stage.progress))
    if not (run_dir / "critic" / "critic.pt").is_file():
        timed("train-critic", run_train_critic,
              dataclasses.replace(presets.critic_stage(task), run_dir=run_dir,
                                  results_dir=stage.results_dir, progress=stage.progress))
    base = presets.online_stage(task)
    for seed in stage.training_seeds:
        summary_path = online_dir(run_dir, seed) / "summary.json"
        if summary_path.is_file() and json.loads(summary_path.read_text())["steps"] >= \
                stage.online_steps:
            continue
        timed(f"train-guard seed {seed}", run_train_guard, dataclasses.replace(
            base, run_dir=run_dir, progress=stage.progress,
            online=dataclasses.replace(base.online, total_steps=stage.online_steps, seed=seed)))
    if task == presets.METAWORLD:  # calibration, Recovery RL, paired + official protocols
        from guardrl.experiments.paired import reproduce_protocols

        evaluation = reproduce_protocols(task, run_dir, stage.results_dir,
                                         stage.training_seeds[0], stage.recovery_rl_steps,
                                         stage.progress, timed)
    else:
        evaluation = timed("evaluate", run_evaluate, dataclasses.replace(
            presets.evaluate_stage(task), run_dir=run_dir, training_seeds=stage.training_seeds,
            episodes=stage.episodes, results_dir=stage.results_dir, progress=stage.progress))
    timed("bench-latency", run_bench_latency, dataclasses.replace(
        presets.latency_stage(task), run_dir=run_dir, training_seed=stage.training_seeds[0],
        results_dir=stage.results_dir))
    # the whole reproduction's wall time, not the evaluate stage's (which evaluation carries)
    recorded = {name: entry["seconds"] for name, entry in ledger.items()}
    summary = {"task": task, "stage_seconds": timings, **evaluation,
               "evaluate_wall_clock_seconds": evaluation.get("wall_clock_seconds"),
               "recorded_stage_seconds": recorded,
               "recorded_total_seconds": round(sum(recorded.values()), 1),
               "wall_clock_seconds": round(clock.seconds, 1)}
    atomic_write_json(Path(stage.results_dir) / task / "reproduce.json",
                      {**_result_header(clock.seconds), **summary})
    return summary


ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
"""Small committed artifacts for ``guardrl demo`` (the repository's ``artifacts/``)."""

DEMO_FILES = ("nominal/actor.pt", "critic/critic.pt", "online/seed{seed}/critic.pt",
              "online/seed{seed}/recovery.pt", "online/seed{seed}/guard.json")


def export_demo(task: str, run_dir: Path, training_seed: int, out: Path = ARTIFACTS) -> Path:
    """Copy the files a trained guard needs into ``out/<task>/`` with a manifest."""
    import hashlib
    import shutil

    src, dst = Path(run_dir), Path(out) / task
    files = {}
    for pattern in DEMO_FILES:
        rel = pattern.format(seed=training_seed)
        source = src / rel
        if not source.is_file():
            raise ArtifactError(f"missing {source}; run `guardrl reproduce {task}` first")
        target = dst / rel.replace(f"seed{training_seed}", "seed0")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
        files[str(target.relative_to(dst))] = hashlib.sha256(target.read_bytes()).hexdigest()
    records = {name: (src / name / "command.txt").read_text().strip()
               for name in ("dataset", "nominal", "critic")
               if (src / name / "command.txt").exists()}
    seed_dir = online_dir(src, training_seed)
    if (seed_dir / "command.txt").exists():
        records["online"] = (seed_dir / "command.txt").read_text().strip()
    atomic_write_json(dst / "MANIFEST.json", {
        "task": task, "source_run": str(src), "training_seed": training_seed,
        "git_commit": git_commit(), "guardrl_version": __version__,
        "commands": records, "sha256": files,
        "note": "made by `guardrl export-demo`; every file is an output of the commands above",
    })
    return dst


# -- baselines (Table C.1, C.2) ----------------------------------------------------------


@dataclass(frozen=True)
class RecoveryRLStage:
    """``guardrl train-recovery-rl TASK``: the Recovery RL baseline (Table C.2), resumable."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; reads dataset/ and nominal/, writes ``recovery_rl/seed<seed>/``."""
    recovery_rl: RecoveryRLConfig = field(default_factory=RecoveryRLConfig)
    """Recovery RL parameters (Table C.2)."""
    progress: bool = True
    """Show progress bars."""


def run_train_recovery_rl(stage: RecoveryRLStage) -> dict[str, Any]:
    """Offline pretraining then online training of Q_risk and π_rec on the same data."""
    from guardrl.baselines.recovery_rl import train_recovery_rl
    from guardrl.data.dataset import load_episodes
    from guardrl.data.labels import LabelConfig

    task = make_task(stage.task)
    run_dir = Path(stage.run_dir)
    out = run_dir / "recovery_rl" / f"seed{stage.recovery_rl.seed}"
    seed_everything(stage.recovery_rl.seed)
    episodes, meta = load_episodes(run_dir / "dataset")
    make_nominal = load_run_nominal(task, run_dir)
    env = task.make_env()
    try:
        nominal = make_nominal(env)
        # the n-step soft fields of the replay format are unused by Recovery RL
        from guardrl.training.online import offline_transitions

        offline = offline_transitions(episodes, nominal_actions(nominal, episodes),
                                      OnlineConfig(), task)
        write_run_record(out, stage)
        return train_recovery_rl(task, nominal, offline,
                                 LabelConfig(**meta["metadata"]["labels"]),
                                 float(meta["metadata"]["potential_scale"]), stage.recovery_rl,
                                 env, out, progress=stage.progress,
                                 log_fn=CSVLogger(out / "metrics.csv"))
    finally:
        env.close()


# -- robustness (Issue 8: fault injection, compromised nominals) -------------------------


@dataclass(frozen=True)
class RobustnessStage:
    """``guardrl robustness TASK``: Nominal vs Guardrail under sensor/actuator faults and
    compromised nominals (collision-seeking, random, 20% of episodes hijacked)."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with nominal/, critic/ and online/seed<training_seed>/."""
    results_dir: Path = Path("results")
    """Where ``<task>/robustness.json`` + ``.md`` + ``.png`` go."""
    training_seed: int = 0
    """Which trained guard to test."""
    episodes: int = 100
    """Held-out episodes per condition (the same seeds for every condition and method)."""
    progress: bool = True
    """Show progress bars."""


def run_robustness_stage(stage: RobustnessStage) -> dict[str, Any]:
    """Run every fault condition and write the results, table and figure."""
    from guardrl.evaluation.faults import (
        RobustnessLevels,
        robustness_figure,
        robustness_markdown,
        run_robustness,
    )
    from guardrl.io import atomic_write_bytes

    git_commit()
    clock = Stopwatch()
    result = run_robustness(stage.task, Path(stage.run_dir), stage.training_seed,
                            stage.episodes, RobustnessLevels(), stage.progress)
    result = {**_result_header(clock.seconds), **result}
    out = Path(stage.results_dir) / stage.task
    atomic_write_json(out / "robustness.json", result)
    atomic_write_bytes(out / "robustness.md", robustness_markdown(result).encode())
    figure = robustness_figure(result, out / "robustness.png")
    return {"results": str(out / "robustness.json"), "figure": str(figure),
            "wall_clock_seconds": round(clock.seconds, 1)}
