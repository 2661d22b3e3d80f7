"""The pipeline stages behind the CLI: collect, train-nominal, train-critic, critic-quality,
train-guard, evaluate, bench-latency, train-recovery-rl.

Each stage takes its frozen config dataclass (:mod:`guardrl.experiments.stages`), reads its
inputs from the task's run folder (:mod:`guardrl.experiments.artifacts`), writes its
artifacts there atomically together with the resolved config and the command, and returns
a summary dict the CLI prints. Results go to ``results/<task>/<protocol>.json`` + ``.md``.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from guardrl.data.collect import collect
from guardrl.data.dataset import OfflineDataset, load_dataset, save_dataset
from guardrl.errors import ConfigError
from guardrl.evaluation.critic_quality import critic_quality
from guardrl.evaluation.rollout import Stopwatch, evaluate_policy
from guardrl.evaluation.tiers import record_decisions, tier_funnel
from guardrl.experiments.artifacts import (
    TRIGGERS_FILE,
    load_guard,
    method_policy,
    online_dir,
    save_guard_artifacts,
)
from guardrl.experiments.provenance import git_commit, result_header
from guardrl.experiments.stages import (
    CalibrateTriggersStage,
    CollectStage,
    CounterfactualStage,
    CriticQualityStage,
    CriticStage,
    EvaluateStage,
    LatencyStage,
    NominalStage,
    OnlineStage,
    RecoveryRLStage,
    TiersStage,
    split_method,
)
from guardrl.io import atomic_write_json, seed_everything, write_run_record
from guardrl.logger import CSVLogger
from guardrl.nominal.bc import (
    box_bounds,
    record_demonstrations,
    save_nominal,
    train_bc,
)
from guardrl.nominal.load import nominal_factory, run_nominal_factory
from guardrl.seeds import eval_seeds, selection_seeds
from guardrl.tasks import make_task
from guardrl.tasks.base import Task
from guardrl.training.calibration import calibrate_triggers
from guardrl.training.critic import (
    CriticTrainer,
    SafetyCritic,
    save_critic,
)
from guardrl.training.online import OnlineConfig
from guardrl.training.trainer import fit_resumable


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
    make_nominal = nominal_factory(task, checkpoint)
    clock = Stopwatch()
    seeds = eval_seeds(episodes)
    summary, per_episode = evaluate_policy(task, make_nominal, seeds, progress=progress)
    if results_dir is not None:
        from guardrl.evaluation.aggregate import INTERVAL, summarize_with_cis
        from guardrl.evaluation.report import write_results

        write_results(Path(results_dir) / task_name / "nominal.json", {
            **result_header(clock.seconds, train_seconds=train_seconds),
            "task": task_name, "protocol": "nominal", "seeds": [seeds[0], seeds[-1]],
            "episodes": episodes,
            "methods": {"nominal": summarize_with_cis([summary], [per_episode])},
            "interval": INTERVAL,
            "per_episode": {"nominal": [dataclasses.asdict(e) for e in per_episode]},
        })
    return summary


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
    train, test = critic_split(stage)
    clock = Stopwatch()
    write_run_record(out, stage)
    critics: dict[str, SafetyCritic] = {}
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
        critics[name] = critic
    return report_critic_quality(stage, critics, (train, test), clock)


def critic_split(stage: CriticStage) -> tuple[OfflineDataset, OfflineDataset]:
    """``(train, held-out)``: ``run_dir/dataset`` split by episode, ``holdout_fraction`` of
    the episodes held out, seeded by ``stage.critic.seed`` (same seed, same episodes)."""
    data = load_dataset(Path(stage.run_dir) / "dataset")
    rng = seed_everything(stage.critic.seed)
    return data.split_by_episode(1.0 - stage.holdout_fraction, rng)


def report_critic_quality(stage: CriticStage, critics: dict[str, SafetyCritic],
                          split: tuple[OfflineDataset, OfflineDataset] | None = None,
                          clock: Stopwatch | None = None) -> dict[str, Any]:
    """The held-out quality report of ``critics`` (``{"critic": ..., "shuffled": ...}``):
    :func:`critic_quality` of each on the held-out part of :func:`critic_split` (or of
    ``split`` when the caller already has it), written to ``run_dir/critic/quality.json``
    and, with ``stage.results_dir``, to ``<results>/<task>/critic_quality.json`` + ``.md``.
    ``wall_clock_seconds`` counts from ``clock`` (default: now). Returns the summary."""
    clock = clock or Stopwatch()
    train, test = split if split is not None else critic_split(stage)
    out = Path(stage.run_dir) / "critic"
    results = {name: critic_quality(critic, test, stage.event_horizon)
               for name, critic in critics.items()}
    summary = {"checkpoint": str(out / "critic.pt"), "train_transitions": len(train),
               "heldout_transitions": len(test), "event_horizon": stage.event_horizon,
               "wall_clock_seconds": round(clock.seconds, 2), "quality": results}
    atomic_write_json(out / "quality.json", summary)
    if stage.results_dir is not None:
        from guardrl.evaluation.report import write_results

        write_results(Path(stage.results_dir) / stage.task / "critic_quality.json", {
            **result_header(clock.seconds), "task": stage.task, "protocol": "critic_quality",
            **summary,
        })
    return summary


def run_critic_quality(stage: CriticQualityStage) -> dict[str, Any]:
    """Re-report the held-out quality of the critic in ``run_dir/critic`` without
    retraining it: the same split (the checkpoint's seed; holdout fraction, event horizon
    and shuffled control as recorded in ``critic/config.json``), the same two files."""
    import json

    from guardrl.errors import ArtifactError
    from guardrl.training.critic import load_critic

    git_commit()  # pin the provenance stamp to the code this report started from
    clock = Stopwatch()
    task = make_task(stage.task)
    run_dir = Path(stage.run_dir)
    out = run_dir / "critic"
    critic, extra = load_critic(out / "critic.pt")  # ArtifactError naming the path if missing
    if extra.get("task", task.name) != task.name:
        raise ArtifactError(f"critic checkpoint {out / 'critic.pt'} was trained for task "
                            f"{extra['task']!r}, not {task.name!r}")
    recorded: dict[str, Any] = {}
    if (out / "config.json").is_file():
        try:
            recorded = json.loads((out / "config.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"{out / 'config.json'} is unreadable or truncated: "
                                f"{exc}") from exc
    trained = CriticStage(task=task.name, run_dir=run_dir, critic=critic.config,
                          results_dir=stage.results_dir, progress=False)
    trained = dataclasses.replace(trained, **{
        k: recorded[k] for k in ("holdout_fraction", "event_horizon", "shuffled_control")
        if k in recorded})
    if not (run_dir / "dataset").exists():  # fail before anything is written
        raise ArtifactError(f"no dataset at {run_dir / 'dataset'}; the held-out split is "
                            "drawn from the dataset the critic was trained on")
    critics = {"critic": critic}
    if trained.shuffled_control and (out / "shuffled.pt").is_file():
        critics["shuffled"] = load_critic(out / "shuffled.pt")[0]
    return report_critic_quality(trained, critics, clock=clock)




# -- the guardrail: online learning and evaluation (Sec. 4.5–4.7, Tables 5.1, 5.3) -----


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
    make_nominal = run_nominal_factory(task, run_dir)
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


def run_evaluate(stage: EvaluateStage) -> dict[str, Any]:
    """Nominal and guard variants on the same held-out seeds, per training seed."""
    git_commit()  # pin the provenance stamp to the code this run started from
    from guardrl.evaluation.aggregate import INTERVAL, summarize_with_cis

    task = make_task(stage.task)
    run_dir = Path(stage.run_dir)
    clock = Stopwatch()
    # --nominal: that model (an SB3 zip or a guardrl checkpoint) is every row's nominal
    make_nominal = (run_nominal_factory(task, run_dir) if stage.nominal is None else
                    nominal_factory(task, Path(stage.nominal), stage.nominal_algo))
    name = stage.protocol if stage.nominal is None else \
        f"{stage.protocol}_{Path(stage.nominal).stem}"  # never over the run's own results
    env = task.make_env()
    low, high = box_bounds(env)
    env.close()
    seeds = (eval_seeds if stage.pool == "evaluation" else selection_seeds)(stage.episodes)
    if stage.pool == "selection":  # never over a held-out result
        name = f"{name}_selection"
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
    # mean, <metric>_std over seeds, <metric>_ci over seeds × episodes (the nominal's
    # repeated rows are one evaluation: its per_episode holds one seed)
    methods = {m: summarize_with_cis(rows, per_episode[m]) for m, rows in per_seed.items()}
    result = {**result_header(clock.seconds), "task": task.name, "protocol": stage.protocol,
              "training_seeds": list(stage.training_seeds), "episodes": stage.episodes,
              "seeds": [seeds[0], seeds[-1]], "pool": stage.pool,
              "nominal": make_nominal.source,
              "methods": methods, "interval": INTERVAL, "per_seed": per_seed,
              "per_episode": per_episode}
    out = Path(stage.results_dir) / task.name if stage.results_dir else run_dir / "evaluation"
    from guardrl.evaluation.report import write_results

    write_results(out / f"{name}.json", result)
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
        atomic_write_json(out / f"{name}_figure_data.json", figure_data)
        figures = render_maze_figures(figure_data, out, prefix=name)
    elif "nominal" in traces and "guardrail" in traces and hasattr(task, "layout_of"):
        from guardrl.evaluation.report_panda import panda_figure_data, render_panda_figures

        figure_data = panda_figure_data(task, seeds, traces, stage.training_seeds[0])
        atomic_write_json(out / f"{name}_figure_data.json", figure_data)
        figures = render_panda_figures(figure_data, out, prefix=name)
    return {"results": str(out / f"{name}.json"), "figures": figures,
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


def latency_inputs(task: Task, run_dir: Path, training_seed: int,
                   n_states: int) -> tuple[Any, Any, np.ndarray, np.ndarray]:
    """``(trained guard, recorded states, action low, action high)`` of a latency
    benchmark: the run's Full guard of ``training_seed`` and the guard inputs of
    ``n_states`` decisions of guarded held-out episodes behind the run's nominal (one
    thread)."""
    from threadpoolctl import threadpool_limits

    from guardrl.evaluation import latency

    env = task.make_env()
    low, high = box_bounds(env)
    trained = load_guard(task.name, online_dir(run_dir, training_seed),
                         run_dir / "critic" / "critic.pt", "guardrail", low, high)
    try:
        nominal = run_nominal_factory(task, run_dir)(env)
        with threadpool_limits(limits=1):
            states = latency.record_states(task, env, nominal, trained, eval_seeds(200),
                                           n_states)
    finally:
        env.close()
    return trained, states, low, high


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
    trained, states, low, high = latency_inputs(task, Path(stage.run_dir), stage.training_seed,
                                                stage.states)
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
        boundary = latency.boundary_units(fast, states, stage.reference_states)
        warm = {}
        for flag in (False, True):
            seconds, tiers, _ = latency.time_path(forced("soft", warm_start=flag), states,
                                                  reset_each=False)
            warm["on" if flag else "off"] = {**latency.summarize_us(seconds), "tiers": tiers}
        batched = [latency.time_batched(trained, states, n) for n in stage.batch_sizes]
    cold: dict[str, Any] = {}
    if stage.cold_start:
        with tempfile.TemporaryDirectory() as tmp:
            from guardrl.runtime.bundle import export_bundle

            bundle = export_bundle(Path(tmp) / "guard.guardrl", trained, task)
            cold = latency.cold_start(bundle, states)
    deployed_summary = {"all": latency.summarize_us(deployed), "tiers": deployed_tiers}
    fast_med = latency.summarize_us(fast_s)["median_us"]
    ref_sum = latency.summarize_us(ref_s)
    result = {
        **result_header(clock.seconds), "task": task.name, "protocol": "latency",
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
                      **latency.action_agreement(fast_actions, ref_actions)},
        "boundary_units": boundary,
        "warm_start_soft_us": warm, "batched": batched,
        "cold_start_us": {p: c["first_us"] for p, c in cold.items()},
        "load_seconds": float(np.median([c["load_seconds"] for c in cold.values()]))
        if cold else None,
        "cold_start": cold,
        "max_deployed_us": float(np.max(deployed)) * 1e6,
    }
    if stage.results_dir is not None:
        from guardrl.evaluation.report import write_results

        where = Path(stage.results_dir) if stage.json else Path(stage.results_dir) / task.name
        write_results(where / "latency.json", result)
    return result


# -- baselines (Table C.1, C.2) ----------------------------------------------------------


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
    make_nominal = run_nominal_factory(task, run_dir)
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






def _open_guarded_run(task_name: str, run_dir: Path) -> tuple[Any, Path, Any, Any, Any]:
    """``(task, run_dir, env, frozen nominal bound to env, action box)`` of a trained run
    (the caller closes ``env``)."""
    task = make_task(task_name)
    run_dir = Path(run_dir)
    make_nominal = run_nominal_factory(task, run_dir)
    env = task.make_env()
    try:
        return task, run_dir, env, make_nominal(env), box_bounds(env)
    except BaseException:
        env.close()
        raise


def run_calibrate_triggers(stage: CalibrateTriggersStage) -> dict[str, Any]:
    """Roll each trained guard out (as trained) on selection-pool episodes and write the
    calibrated thresholds to ``online/seed<k>/triggers.json``
    (:func:`guardrl.training.calibration.calibrate_triggers`)."""
    git_commit()
    task, run_dir, env, nominal, (low, high) = _open_guarded_run(stage.task, stage.run_dir)
    seeds = selection_seeds(stage.episodes)
    out: dict[str, Any] = {}
    try:
        for training_seed in stage.training_seeds:
            clock = Stopwatch()
            folder = online_dir(run_dir, training_seed)
            guard = load_guard(task.name, folder, run_dir / "critic" / "critic.pt", "guardrail",
                               low, high, calibrated=False)
            records, episodes = record_decisions(task, env, nominal, guard, seeds,
                                                 progress=stage.progress)
            calibration = calibrate_triggers(records, guard.config)
            entry = {**result_header(clock.seconds), "task": task.name,
                     "training_seed": training_seed, "seeds": [seeds[0], seeds[-1]],
                     "episodes": stage.episodes,
                     "trained": {k: getattr(guard.config, k) for k in calibration["guard"]},
                     **calibration,
                     "funnel_as_trained": tier_funnel(records, guard.config.recovery_exit)}
            atomic_write_json(folder / TRIGGERS_FILE, entry)
            out[f"seed{training_seed}"] = {"triggers": str(folder / TRIGGERS_FILE),
                                           "guard": calibration["guard"]}
    finally:
        env.close()
    return out


def run_tiers(stage: TiersStage) -> dict[str, Any]:
    """The tier funnel of each method and training seed on held-out episodes
    (:func:`guardrl.evaluation.tiers.tier_funnel`), written to ``<task>/tiers.json``."""
    git_commit()
    clock = Stopwatch()
    task, run_dir, env, nominal, (low, high) = _open_guarded_run(stage.task, stage.run_dir)
    seeds = eval_seeds(stage.episodes)
    methods: dict[str, Any] = {}
    try:
        for method in stage.methods:
            variant, calibrated, deploy = split_method(method)
            per_seed = {}
            for training_seed in stage.training_seeds:
                guard = load_guard(task.name, online_dir(run_dir, training_seed),
                                   run_dir / "critic" / "critic.pt", variant, low, high,
                                   deploy, calibrated=calibrated)
                records, episodes = record_decisions(task, env, nominal, guard, seeds,
                                                     progress=stage.progress)
                funnel = tier_funnel(records, guard.config.recovery_exit)
                funnel["episodes"] = {k: float(np.mean([e[k] for e in episodes]))
                                      for k in ("task_success", "collisions", "steps",
                                                "soft_accepted", "recovery_steps")}
                funnel["thresholds"] = {k: getattr(guard.config, k) for k in
                                        ("hard_high", "hard_low", "soft_threshold",
                                         "soft_loss_weight", "action_weight")}
                per_seed[f"seed{training_seed}"] = funnel
            methods[method] = per_seed
    finally:
        env.close()
    result = {**result_header(clock.seconds), "task": task.name, "protocol": "tiers",
              "training_seeds": list(stage.training_seeds), "episodes": stage.episodes,
              "seeds": [seeds[0], seeds[-1]], "methods": methods}
    where = (Path(stage.results_dir) / task.name if stage.results_dir is not None
             else run_dir / "evaluation")
    atomic_write_json(where / "tiers.json", result)
    return {"results": str(where / "tiers.json"),
            "methods": {m: {s: v["tiers"] for s, v in d.items()} for m, d in methods.items()}}


def run_counterfactual(stage: CounterfactualStage) -> dict[str, Any]:
    """Per-intervention counterfactuals of each trained guard on held-out episodes
    (:mod:`guardrl.evaluation.counterfactual`), pooled over training seeds, written to
    ``<task>/counterfactual.json`` with the figure ``counterfactual.png`` (for a method other
    than ``guardrail``: ``counterfactual_<method>.json`` / ``.png``)."""
    from guardrl.evaluation.counterfactual import (
        counterfactual_points,
        point_table,
        render_counterfactual_figure,
        summarize_points,
    )
    from guardrl.evaluation.rollout import GuardedPolicy

    git_commit()
    clock = Stopwatch()
    task, run_dir, env, nominal, (low, high) = _open_guarded_run(stage.task, stage.run_dir)
    seeds = eval_seeds(stage.episodes)
    variant, calibrated, deploy = split_method(stage.method)
    points: list[Any] = []
    per_seed: dict[str, Any] = {}
    eligible: dict[str, int] = {}
    checks = {"replay_mismatches": 0, "dropped": 0}
    triggers: dict[str, bool] = {}
    try:
        for training_seed in stage.training_seeds:
            folder = online_dir(run_dir, training_seed)
            guard = load_guard(task.name, folder, run_dir / "critic" / "critic.pt", variant,
                               low, high, deploy, calibrated=calibrated)
            triggers[f"seed{training_seed}"] = calibrated and (folder / TRIGGERS_FILE).is_file()
            policy = GuardedPolicy(task, env, nominal, guard)
            found, seen, stats = counterfactual_points(
                task, env, policy, seeds, stage.per_tier, stage.horizon,
                np.random.default_rng([stage.seed, training_seed]), progress=stage.progress,
                training_seed=training_seed, unguarded=stage.unguarded)
            points.extend(found)
            for name, count in seen.items():
                eligible[name] = eligible.get(name, 0) + count
            checks["replay_mismatches"] += stats.replay_mismatches
            checks["dropped"] += stats.dropped
            summary = summarize_points(found, stage.bootstrap,
                                       np.random.default_rng([stage.seed, training_seed, 1]))
            per_seed[f"seed{training_seed}"] = {
                name: {**{k: row[k] for k in ("n", "p_hit_executed", "p_hit_nominal", "effect",
                                              "effect_ci", "clearance_gain",
                                              "p_recovery_executed", "p_recovery_nominal",
                                              "recovery_effect", "recovery_effect_ci")},
                       "eligible": seen[name]}
                for name, row in summary.items()}
    finally:
        env.close()
    tiers = summarize_points(points, stage.bootstrap, np.random.default_rng(stage.seed))
    for name, row in tiers.items():
        row["eligible"] = eligible.get(name, 0)
    checks["branch_a_reproduces"] = int(sum(p.reproduces for p in points))
    checks["points"] = len(points)
    where = (Path(stage.results_dir) / task.name if stage.results_dir is not None
             else run_dir / "evaluation")
    result = {**result_header(clock.seconds), "task": task.name, "protocol": "counterfactual",
              "method": stage.method, "calibrated": triggers,
              "training_seeds": list(stage.training_seeds), "episodes": stage.episodes,
              "seeds": [seeds[0], seeds[-1]], "horizon": stage.horizon,
              "per_tier": stage.per_tier, "unguarded": stage.unguarded,
              "bootstrap": stage.bootstrap,
              "sampling_seed": stage.seed, "tiers": tiers, "per_seed": per_seed,
              "checks": checks, "points": point_table(points)}
    name = "counterfactual" if stage.method == "guardrail" else f"counterfactual_{stage.method}"
    atomic_write_json(where / f"{name}.json", result)
    figure = render_counterfactual_figure(
        tiers, where / f"{name}.png", horizon=stage.horizon,
        title=f"{task.name}: a_exec vs a_nom at one step, the same guard after it\n"
              f"(training seeds {', '.join(map(str, stage.training_seeds))}, "
              f"{stage.episodes} held-out episodes each)")
    return {"results": str(where / f"{name}.json"), "figure": str(figure),
            "tiers": tiers, "checks": checks, "wall_clock_seconds": round(clock.seconds, 2)}
