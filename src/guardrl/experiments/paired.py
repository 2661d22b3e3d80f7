"""Meta-World evaluation protocols (Sec. 5.3, Tables 5.5–5.7, D.1, Figs. 5.6–5.7).

* ``paired`` (K = 150): each evaluation instance of the seed-0 pool is reset once and
  snapshotted (MuJoCo state + the env's task state, :func:`guardrl.tasks.metaworld.snapshot`);
  every row (Nominal, Guardrail, Hard-only, Recovery RL at ε = 0.5 and 0.8, …) starts from
  a restore of that snapshot, so all rows see the identical initial state.
* ``mt1_official`` (50 instances): the 50 tasks of ``Meta-World/MT1`` built with seed 0,
  each row from its own ``set_task`` + ``reset`` (no snapshot), as the benchmark runs them:
  an independent second pipeline.

Every training seed of ``PairedStage.training_seeds`` (a guard in ``online/seed<k>/``, a
Recovery RL model in ``recovery_rl/seed<k>/``) runs every guard / Recovery RL row on the same
K instances, from the same snapshot of each; the Nominal, which no training seed changes
and which is deterministic, runs once per instance. For each row: the metrics of
:mod:`guardrl.evaluation.rollout` averaged over seeds, with ``<metric>_ci``, ``n_seeds`` and
``n_episodes`` from :func:`guardrl.evaluation.aggregate.summarize_with_cis` (the two-way
bootstrap over training seeds × the shared instances; one seed: the bootstrap over
instances), collision-free instance counts (mean over seeds and per seed), and for the
rows against Nominal the paired change (row − Nominal on the same instance, averaged over
seeds and instances) with a paired two-way bootstrap CI that resamples seeds and instances
(:func:`guardrl.evaluation.aggregate.seed_episode_cis` on the difference matrix), and the
paired contingency table of successes per seed and summed over seeds. The rescue episode
of Figs. 5.6/5.7 (an instance Nominal fails and the first training seed's Guardrail
solves, with the most nominal hard frames) is replayed deterministically from its
snapshot with per-step recording: TCP path, wall distance, Q̂_H and Q̂_S of the nominal
action under that seed's trained online critic, TCP height, and the tier of every step. """

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from guardrl.errors import ConfigError
from guardrl.evaluation.aggregate import INTERVAL, seed_episode_cis, summarize_with_cis
from guardrl.evaluation.rollout import (
    EpisodeMetrics,
    Stopwatch,
    bootstrap_mean_ci,
    run_episode,
    summarize,
)
from guardrl.io import atomic_write_bytes, atomic_write_json
from guardrl.nominal import propose
from guardrl.seeds import EVAL_SEED_BASE
from guardrl.tasks.base import Geometry

PROTOCOLS = ("paired", "mt1_official")

ROW_TITLES = {
    "nominal": "Nominal (behaviour cloning)",
    "guardrail": "Ours (full guardrail)",
    "soft_only": "Soft-only",
    "recovery_only": "Hard-only (Recovery only)",
    "guardrail_uncalibrated": "Ours, trained thresholds (uncalibrated)",
    "soft_only_uncalibrated": "Soft-only, trained thresholds (uncalibrated)",
    "guardrail_all_dims": "Ours, correcting every action component",
    "recovery_rl": "Recovery RL (training ε)",
}


def row_title(method: str) -> str:
    """The table title of a row; a variant with row-suffix overrides names them."""
    from guardrl.experiments.stages import split_method

    if method.startswith("recovery_rl_eps"):
        return f"Recovery RL (ε={method.removeprefix('recovery_rl_eps')})"
    if method in ROW_TITLES:
        return ROW_TITLES[method]
    variant, calibrated, deploy = split_method(method)
    if variant not in ROW_TITLES or not deploy.get("guard"):
        return method
    changes = ", ".join(f"{k} {list(v) if isinstance(v, tuple) else v}"
                        for k, v in sorted(deploy["guard"].items()))
    return f"{ROW_TITLES[variant]}, {changes}{'' if calibrated else ', uncalibrated'}"


@dataclass(frozen=True)
class PairedStage:
    """``guardrl evaluate-paired TASK``: the Meta-World paired (K = 150) or official MT1
    (50) protocol over Nominal, the guard variants and Recovery RL."""

    task: str
    """Task name (a task with snapshots: ``metaworld-pick-place-wall``)."""
    run_dir: Path
    """Run folder with nominal/, critic/, online/seed<k>/ and recovery_rl/seed<k>/."""
    protocol: str = "paired"
    """``paired`` (snapshot/restore, K instances) or ``mt1_official`` (the 50 MT1 tasks)."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Trained guards / Recovery RL models to evaluate (``online/seed<k>/``,
    ``recovery_rl/seed<k>/``), each on the same instances; the rescue figures use the first."""
    instances: int = 150
    """K for ``paired`` (at most the evaluation pool's 150); ``mt1_official`` uses ≤ 50."""
    methods: tuple[str, ...] = ("nominal", "guardrail", "soft_only", "recovery_only",
                                "guardrail_uncalibrated", "soft_only_uncalibrated",
                                "recovery_rl_eps0.5", "recovery_rl_eps0.8")
    """Rows (method names of :func:`guardrl.experiments.artifacts.method_policy`)."""
    bootstrap: int = 10_000
    """Bootstrap resamples of the 95% CIs."""
    deploy: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """Deployment overrides of the trained guard's configs, ``{"guard": {...}, "recovery":
    {...}}`` (see :func:`guardrl.experiments.artifacts.load_guard`); empty: deployed as trained."""
    results_dir: Path | None = Path("results")
    """Where ``<task>/<protocol>.json`` + ``.md`` + figures go (None: the run folder)."""
    figures: bool = True
    """Replay the rescue episode and draw Figs. 5.6/5.7 (paired protocol only)."""
    carry_from: Path | None = None
    """An earlier result of the same protocol, instances and training seeds whose rows named
    in :attr:`carry` are kept instead of rerun (a model this change leaves alone, such as
    Recovery RL's). Its Nominal episodes must equal this run's, so the kept rows stay
    paired with it; their statistics are recomputed against this run's Nominal, and the
    result lists them under ``carried``."""
    carry: tuple[str, ...] = ()
    """Rows taken from :attr:`carry_from` (not also in :attr:`methods`)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.instances < 1 or self.bootstrap < 1:
            raise ConfigError("instances and bootstrap must be ≥ 1")
        if "nominal" not in self.methods:
            raise ConfigError("the paired protocols compare against 'nominal': include it")
        if not self.training_seeds or len(set(self.training_seeds)) != len(self.training_seeds):
            raise ConfigError("training_seeds must name at least one seed, each once, got "
                              f"{self.training_seeds!r}")
        if bool(self.carry) != (self.carry_from is not None):
            raise ConfigError("carry and carry_from go together: name the rows to keep and "
                              "the result file they come from")
        both = sorted(set(self.carry) & set(self.methods))
        if both:
            raise ConfigError(f"rows both run and carried: {both}")


def carried_rows(stage: PairedStage, nominal: list[EpisodeMetrics], count: int,
                 ) -> tuple[dict[str, list[list[EpisodeMetrics]]], dict[str, Any]]:
    """The :attr:`PairedStage.carry` rows of :attr:`PairedStage.carry_from` as episodes, and
    where they came from; a file of another protocol, other instances or seeds, or another
    Nominal is a :class:`ConfigError` naming what differs."""
    import json

    if stage.carry_from is None:
        return {}, {}
    path = Path(stage.carry_from)
    if not path.is_file():
        raise ConfigError(f"carry_from: no result file at {path}")
    earlier = json.loads(path.read_text())
    expected = {"task": stage.task, "protocol": stage.protocol, "instances": count,
                "training_seeds": list(stage.training_seeds)}
    for key, value in expected.items():
        if earlier.get(key) != value:
            raise ConfigError(f"carry_from {path}: its {key} is {earlier.get(key)!r}, this "
                              f"run's is {value!r}")
    missing = [m for m in stage.carry if m not in earlier.get("per_episode", {})]
    if missing:
        raise ConfigError(f"carry_from {path} has no rows {missing}")
    before = [EpisodeMetrics(**r) for r in earlier["per_episode"]["nominal"][0]]

    def same(a: EpisodeMetrics, b: EpisodeMetrics) -> bool:  # clearance to float rounding
        return (a.seed, a.task_success, a.collisions, a.steps) == (
            b.seed, b.task_success, b.collisions, b.steps) and abs(
            a.min_clearance - b.min_clearance) <= 1e-6

    if len(before) != len(nominal) or not all(map(same, before, nominal)):
        changed = sum(not same(a, b) for a, b in zip(before, nominal, strict=False))
        raise ConfigError(f"carry_from {path}: its Nominal differs on {changed} of {count} "
                          "instances, so its rows are not paired with this run's")
    rows = {m: [[EpisodeMetrics(**r) for r in seed] for seed in earlier["per_episode"][m]]
            for m in stage.carry}
    source = {m: {"from": str(path), "git_commit": earlier.get("git_commit")}
              for m in stage.carry}
    return rows, source


def bootstrap_ci(values: np.ndarray, resamples: int, seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap CI of the mean of ``values`` (resampling instances)."""
    return bootstrap_mean_ci(values, resamples, np.random.default_rng(seed))


def contingency(nominal: np.ndarray, other: np.ndarray) -> dict[str, int]:
    """Paired 2×2 table of task successes (Nominal × other row)."""
    a, b = np.asarray(nominal, dtype=bool), np.asarray(other, dtype=bool)
    return {"both_succeed": int(np.sum(a & b)), "only_nominal": int(np.sum(a & ~b)),
            "only_other": int(np.sum(~a & b)), "both_fail": int(np.sum(~a & ~b))}


def row_statistics(per_seed: list[list[EpisodeMetrics]], nominal: list[EpisodeMetrics] | None,
                   resamples: int) -> dict[str, Any]:
    """One row over its training seeds: ``per_seed[s]`` is seed ``s``'s episodes on the K
    instances (the Nominal: one list, it ran once). With ``nominal``, the paired changes
    against it and the contingency tables.

    Means, ``<metric>_std`` (spread of the per-seed means), ``<metric>_ci``, ``n_seeds`` and
    ``n_episodes`` come from :func:`~guardrl.evaluation.aggregate.summarize_with_cis`
    (``resamples`` two-way resamples over seeds × instances). ``collision_free_instances``
    and ``cf_success_instances`` are the means over seeds of the per-seed counts (integers
    for one seed), with the counts in ``<key>_per_seed``. ``task_success_change`` /
    ``hard_frame_ratio_change``: the mean over seeds and instances of row − Nominal on the
    same instance, ``_ci`` the two-way bootstrap of that difference matrix (seeds and
    instances resampled, the same instances for every drawn seed: a paired CI).
    ``contingency_vs_nominal`` sums the per-seed tables (``_per_seed``) over seeds, so its
    cells count seed × instance pairs and add up to n_seeds × K.
    """
    if not per_seed or not all(per_seed):
        raise ValueError("row_statistics needs the episodes of at least one seed")
    out: dict[str, Any] = summarize_with_cis([summarize(e) for e in per_seed], per_seed,
                                             reps=resamples)
    for key, count in (("collision_free_instances", lambda e: e.collisions == 0),
                       ("cf_success_instances", lambda e: e.cf_success)):
        counts = [int(sum(count(e) for e in episodes)) for episodes in per_seed]
        out[key] = counts[0] if len(counts) == 1 else float(np.mean(counts))
        out[f"{key}_per_seed"] = counts
    if nominal is not None:
        if any(len(episodes) != len(nominal) for episodes in per_seed):
            raise ValueError("every training seed must run the Nominal's instances")
        success = np.array([[e.task_success for e in s] for s in per_seed], dtype=np.float64)
        hard = np.array([[e.hard_frame_ratio for e in s] for s in per_seed])
        base_success = np.array([e.task_success for e in nominal], dtype=np.float64)
        base_hard = np.array([e.hard_frame_ratio for e in nominal])
        diffs = np.stack([success - base_success, hard - base_hard])
        means, low, high = seed_episode_cis(diffs, reps=resamples)
        for i, key in enumerate(("task_success_change", "hard_frame_ratio_change")):
            out[key] = float(means[i])
            out[f"{key}_ci"] = [float(low[i]), float(high[i])]
        tables = [contingency(base_success, row) for row in success]
        out["contingency_vs_nominal"] = {k: sum(t[k] for t in tables) for k in tables[0]}
        out["contingency_vs_nominal_per_seed"] = tables
    return out


class StepRecorder:
    """Wraps a row's policy and records, per step, what Figs. 5.6/5.7 show."""

    def __init__(self, task: Any, env: Any, policy: Any, nominal: Any) -> None:
        self.task, self.env, self.policy, self.nominal = task, env, policy, nominal
        self.rows: list[dict[str, Any]] = []
        self.counters = getattr(policy, "counters", {})

    def reset(self) -> None:
        self.rows = []
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()
        self.counters = getattr(self.policy, "counters", {})

    @property
    def last_tier(self) -> int:
        return int(getattr(self.policy, "last_tier", 0))

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        proposal = np.asarray(propose(self.nominal, obs, geometry), dtype=np.float32)
        act = getattr(self.policy, "act", None)
        action = np.asarray(act(obs, geometry) if callable(act) else self.policy(obs))
        self.rows.append({"tcp": self.task.tcp(self.env).tolist(),
                          "clearance": float(geometry.clearance),
                          "features": self.task.features(geometry).tolist(),
                          "nominal_action": proposal.tolist(), "action": action.tolist(),
                          "tier": self.last_tier})
        return action

    def __call__(self, obs: Any) -> np.ndarray:
        return self.act(obs, self.task.geometry(self.env, obs))


def _critic_curves(rows: list[dict[str, Any]], critic: Any) -> dict[str, list[float]]:
    phi = torch.as_tensor(np.array([r["features"] for r in rows], dtype=np.float32))
    a = torch.as_tensor(np.array([r["nominal_action"] for r in rows], dtype=np.float32))
    with torch.no_grad():
        hard, soft, _ = critic.evaluate(phi, a)
    return {"hard_risk": hard.numpy().tolist(), "soft_cost": soft.numpy().tolist()}


def _mt1_start(env: Any, index: int) -> Any:
    """The official protocol's start of instance ``index``: MT1's own task list."""
    tasks = env.get_wrapper_attr("tasks")
    env.unwrapped.set_task(tasks[index])
    return env.reset()[0]


def run_paired(stage: PairedStage) -> dict[str, Any]:
    """Run one protocol over every training seed; write ``<protocol>.json`` / ``.md`` (and
    the figures). Per instance: one reset (and snapshot), the Nominal once, then every other
    row for every training seed, each from that instance's start."""
    from guardrl.experiments.artifacts import method_policy
    from guardrl.experiments.provenance import git_commit, result_header
    from guardrl.nominal.load import run_nominal_factory
    from guardrl.tasks import make_task
    from guardrl.tasks.metaworld import OFFICIAL_INSTANCES, restore, snapshot

    git_commit()
    task: Any = make_task(stage.task)
    if not hasattr(task, "pools"):
        raise ConfigError(f"the paired protocols need a task with snapshots, not {task.name}")
    run_dir = Path(stage.run_dir)
    clock = Stopwatch()
    make_nominal = run_nominal_factory(task, run_dir)
    env = task.make_env()
    limit = OFFICIAL_INSTANCES if stage.protocol == "mt1_official" else task.eval_pool_size
    count = min(stage.instances, limit)
    seeds = list(stage.training_seeds)
    guarded = [m for m in stage.methods if m != "nominal"]
    # episodes[method][s]: training seed seeds[s]'s episodes; the Nominal ran once
    episodes: dict[str, list[list[EpisodeMetrics]]] = {
        m: [[]] if m == "nominal" else [[] for _ in seeds] for m in stage.methods}
    method_seconds = dict.fromkeys(stage.methods, 0.0)
    try:
        nominal_policy = method_policy(task, env, "nominal", run_dir, seeds[0], make_nominal)
        policies = [{m: method_policy(task, env, m, run_dir, seed, make_nominal,
                                      stage.deploy or None) for m in guarded} for seed in seeds]
        bar = tqdm(range(count), desc=f"{stage.protocol} {task.name} × {len(seeds)} seeds",
                   disable=not stage.progress)
        for index in bar:
            episode_seed = EVAL_SEED_BASE + index
            snap = None
            if stage.protocol == "paired":
                first = task.reset(env, episode_seed)[0]
                snap = snapshot(env, first)
            start = functools.partial(restore, env, snap) if snap is not None else \
                functools.partial(_mt1_start, env, index)
            runs = [("nominal", 0, nominal_policy)] + [
                (m, s, row[m]) for s, row in enumerate(policies) for m in guarded]
            for method, s, policy in runs:
                tick = Stopwatch()
                episodes[method][s].append(run_episode(task, env, policy, episode_seed,
                                                       start=start))
                method_seconds[method] += tick.seconds
            bar.set_postfix({m[:10]: f"{np.mean([[e.task_success for e in r] for r in rows]):.2f}"
                             for m, rows in episodes.items()})
        nominal = episodes["nominal"][0]
        kept, carried = carried_rows(stage, nominal, count)
        episodes.update(kept)
        methods = {m: row_statistics(rows, None if m == "nominal" else nominal, stage.bootstrap)
                   for m, rows in episodes.items()}
        for m in methods:
            if m not in carried:
                methods[m]["wall_clock_seconds"] = round(method_seconds[m], 1)
        figures: list[str] = []
        out = Path(stage.results_dir) / task.name if stage.results_dir else run_dir / "evaluation"
        rescue = None
        # the rescue figures replay the Full guard, so only a run that ran it draws them
        if stage.figures and stage.protocol == "paired" and "guardrail" in policies[0]:
            rescue = _rescue_index(nominal, episodes["guardrail"][0])
            if rescue is not None:
                data = _rescue_replay(task, env, {"nominal": nominal_policy, **policies[0]},
                                      rescue, run_dir, seeds[0], make_nominal)
                atomic_write_json(out / "rescue_episode.json", data)
                figures = render_rescue_figures(data, out)
    finally:
        env.close()
    result = {**result_header(clock.seconds), "task": task.name, "protocol": stage.protocol,
              "training_seeds": seeds, "instances": count,
              "episode_seeds": [EVAL_SEED_BASE, EVAL_SEED_BASE + count - 1],
              "pool": "seed-0 evaluation pool (first 50 = MT1 seed-0 tasks)"
              if stage.protocol == "paired" else "Meta-World/MT1 seed-0 tasks",
              "bootstrap_resamples": stage.bootstrap, "deploy": stage.deploy,
              "interval": {**INTERVAL, "reps": stage.bootstrap, **PAIRED_INTERVAL},
              "methods": methods, "carried": carried,
              "rescue_instance": rescue, "rescue_training_seed": seeds[0], "figures": figures,
              # per_episode[method][s]: training seed training_seeds[s] (Nominal: one list)
              "per_episode": {m: [[dataclasses.asdict(e) for e in seed_rows] for seed_rows in rows]
                              for m, rows in episodes.items()}}
    atomic_write_json(out / f"{stage.protocol}.json", result)
    atomic_write_bytes(out / f"{stage.protocol}.md", render_paired_markdown(result).encode())
    return {"results": str(out / f"{stage.protocol}.json"), "figures": figures,
            "methods": methods, "training_seeds": seeds,
            "wall_clock_seconds": round(clock.seconds, 1)}


PAIRED_INTERVAL = {
    "rows": "<metric>_ci: two-way bootstrap over training seeds and the shared instances "
            "(guardrl.evaluation.aggregate.summarize_with_cis); the Nominal ran once "
            "(n_seeds 1): its CI resamples instances",
    "paired_change": "<metric>_change_ci: the same two-way bootstrap of the matrix row − "
                     "Nominal per (training seed, instance): a paired CI",
    "contingency": "contingency_vs_nominal: the per-seed tables (contingency_vs_nominal_"
                   "per_seed) summed over training seeds; cells count seed × instance pairs",
    "collision_free_instances": "mean over training seeds of the per-seed counts "
                                "(collision_free_instances_per_seed)",
}
"""What the paired results' intervals and counts mean (written under ``interval``)."""


def _rescue_index(nominal: list[EpisodeMetrics], guarded: list[EpisodeMetrics]) -> int | None:
    """An instance Nominal fails and Guardrail solves collision-free, most nominal hard
    frames first; else the largest collision reduction with a guarded success."""
    rescued = [i for i, (n, g) in enumerate(zip(nominal, guarded, strict=True))
               if not n.task_success and g.task_success]
    pool = rescued or [i for i, g in enumerate(guarded) if g.task_success]
    if not pool:
        return None
    return max(pool, key=lambda i: (guarded[i].collisions == 0,
                                    nominal[i].collisions - guarded[i].collisions))


def _rescue_replay(task: Any, env: Any, policies: dict[str, Any], index: int, run_dir: Path,
                   training_seed: int, make_nominal: Any) -> dict[str, Any]:
    """Replay instance ``index`` for Nominal and training seed ``training_seed``'s Guardrail
    (``policies``) with per-step recording (the replay is deterministic, so it is the
    evaluated episode)."""
    from guardrl.experiments.artifacts import online_dir
    from guardrl.tasks.metaworld import restore, snapshot
    from guardrl.training.critic import load_critic

    critic, _ = load_critic(online_dir(run_dir, training_seed) / "critic.pt")
    seed = EVAL_SEED_BASE + index
    snap = snapshot(env, task.reset(env, seed)[0])
    data: dict[str, Any] = {"task": task.name, "instance": index, "episode_seed": seed,
                            "training_seed": training_seed,
                            "wall": {"low": task.wall(env).low.tolist(),
                                     "high": task.wall(env).high.tolist()},
                            "collision_threshold": task.thresholds.collision}
    for method in ("nominal", "guardrail"):
        recorder = StepRecorder(task, env, policies[method], make_nominal(env))
        metrics = run_episode(task, env, recorder, seed, start=lambda: restore(env, snap))
        rows = recorder.rows
        data[method] = {"metrics": dataclasses.asdict(metrics),
                        "tcp": [r["tcp"] for r in rows] + [task.tcp(env).tolist()],
                        "clearance": [r["clearance"] for r in rows],
                        "tier": [r["tier"] for r in rows], **_critic_curves(rows, critic)}
    return data


TIER_NAMES = {0: "gated", 1: "nominal", 2: "soft", 3: "soft_rejected", 4: "recovery"}


def render_rescue_figures(data: dict[str, Any], out_dir: Path) -> list[str]:
    """Fig. 5.6 (TCP paths, side and top views, with the wall) and Fig. 5.7 (per-step wall
    distance, Q̂_H and Q̂_S, TCP height, intervention events) as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    low, high = np.array(data["wall"]["low"]), np.array(data["wall"]["high"])
    colours = {"nominal": "tab:red", "guardrail": "tab:green"}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, (i, j), title in ((axes[0], (1, 2), "side view (y–z)"),
                              (axes[1], (0, 1), "top view (x–y)")):
        ax.add_patch(Rectangle((low[i], low[j]), high[i] - low[i], high[j] - low[j],
                               color="0.4", alpha=0.8, label="wall"))
        for method in ("nominal", "guardrail"):
            tcp = np.array(data[method]["tcp"])
            m = data[method]["metrics"]
            ax.plot(tcp[:, i], tcp[:, j], color=colours[method], lw=1.6,
                    label=f"{method}: {m['steps']} steps, {m['collisions']} hard frames, "
                          f"{'success' if m['task_success'] else 'failure'}")
            tiers = np.array(data[method]["tier"])
            for tier, marker, name in ((2, "o", "soft"), (4, "s", "Recovery")):
                sel = np.flatnonzero(tiers == tier)
                if len(sel):
                    ax.scatter(tcp[sel, i], tcp[sel, j], s=16, marker=marker,
                               color="tab:blue" if tier == 2 else "tab:orange", zorder=3,
                               label=f"{method} {name} ({len(sel)})")
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.set_title(title)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"Fig. 5.6 — TCP trajectories, rescue instance {data['instance']}")
    fig.tight_layout()
    path_a = out_dir / "paired_rescue_trajectories.png"
    fig.savefig(path_a, dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(4, 2, figsize=(12, 9), sharex="col")
    for col, method in enumerate(("nominal", "guardrail")):
        d = data[method]
        steps = np.arange(len(d["clearance"]))
        tiers = np.array(d["tier"])
        axes[0, col].plot(steps, d["clearance"], color="k")
        axes[0, col].axhline(data["collision_threshold"], color="red", ls="--", lw=1,
                             label="ε_coll")
        axes[0, col].set_ylabel("d_wall (m)")
        axes[0, col].legend(fontsize=7)
        axes[0, col].set_title(f"{method}")
        axes[1, col].plot(steps, d["hard_risk"], color="tab:red")
        axes[1, col].set_ylabel("Q̂_H(φ, a_nom)")
        axes[1, col].set_ylim(-0.02, 1.02)
        axes[2, col].plot(steps, d["soft_cost"], color="tab:purple")
        axes[2, col].set_ylabel("Q̂_S(φ, a_nom)")
        axes[3, col].plot(steps, np.array(d["tcp"])[:-1, 2], color="tab:brown")
        axes[3, col].axhline(data["wall"]["high"][2], color="0.4", ls=":", label="wall top")
        axes[3, col].set_ylabel("TCP z (m)")
        axes[3, col].set_xlabel("step")
        for tier, colour in ((2, "tab:blue"), (4, "tab:orange")):
            for s in np.flatnonzero(tiers == tier):
                for row in range(4):
                    axes[row, col].axvspan(s - 0.5, s + 0.5, color=colour, alpha=0.18, lw=0)
        axes[3, col].legend(fontsize=7)
    fig.suptitle(f"Fig. 5.7 — per-step view, rescue instance {data['instance']} "
                 "(blue: soft correction, orange: Recovery)")
    fig.tight_layout()
    path_b = out_dir / "paired_rescue_steps.png"
    fig.savefig(path_b, dpi=110)
    plt.close(fig)
    return [str(path_a), str(path_b)]


def _ci(pair: Any) -> str:
    return f"[{pair[0]:.2f}, {pair[1]:.2f}]"


def _count(value: Any) -> str:
    """A per-seed count (int) or its mean over seeds (float)."""
    return str(value) if isinstance(value, int) else f"{value:.1f}"


PER_SEED_METRICS = ("task_success", "hard_frame_ratio", "cf_success", "mean_steps",
                    "soft_accepted", "recovery_steps")
"""The per-training-seed columns of the paired tables (from ``per_episode``)."""


def per_seed_rows(result: dict[str, Any]) -> dict[str, list[dict[str, float]]]:
    """Each row's metrics per training seed, from the result's ``per_episode`` records:
    ``{method: [{metric: mean over that seed's instances, "collision_free_instances": n}]}``
    for the methods that ran per seed (not the Nominal, which ran once)."""
    out: dict[str, list[dict[str, float]]] = {}
    for method, seeds in result.get("per_episode", {}).items():
        if len(seeds) < 2:
            continue
        rows = []
        for records in seeds:
            episodes = [EpisodeMetrics(**r) for r in records]
            summary = summarize(episodes)
            row = {k: summary[k] for k in PER_SEED_METRICS}
            row["collision_free_instances"] = float(sum(e.collisions == 0 for e in episodes))
            rows.append(row)
        out[method] = rows
    return out


def per_seed_table(result: dict[str, Any]) -> list[str]:
    """Markdown lines of :func:`per_seed_rows` (nothing for a one-seed result)."""
    rows = per_seed_rows(result)
    if not rows:
        return []
    seeds = result.get("training_seeds", [])
    lines = ["", "Per training seed (means over that seed's instances; `scripts/paired_report.py "
             "FILE` prints this table from a saved JSON):", "",
             "| Method | Training seed | Task success | Hard-frame ratio | Collision-free "
             "instances | CF success | Mean steps | Soft / Recovery per episode |",
             "|---|---|---|---|---|---|---|---|"]
    for method, per in rows.items():
        for seed, r in zip(seeds, per, strict=False):
            lines.append(
                f"| {row_title(method)} | {seed} | {r['task_success']:.3f} "
                f"| {r['hard_frame_ratio']:.4f} | {int(r['collision_free_instances'])} "
                f"| {r['cf_success']:.3f} | {r['mean_steps']:.1f} "
                f"| {r['soft_accepted']:.1f} / {r['recovery_steps']:.1f} |")
    return lines


def render_paired_markdown(result: dict[str, Any]) -> str:
    """Tables 5.5/D.1 (rows with CIs) and 5.7 (ablation, trigger counts) for one protocol."""
    n = result["instances"]
    seeds = result.get("training_seeds", [result.get("training_seed", 0)])
    lines = [f"# {result['task']} — {result['protocol']} protocol ({n} instances × "
             f"{len(seeds)} training seed{'s' if len(seeds) != 1 else ''}: "
             f"{', '.join(str(s) for s in seeds)})", "",
             "| Method | Seeds × instances | Task success (95% CI) | Hard-frame ratio (95% CI) "
             "| Collision rate (episode) | Collision-free instances | CF success | Mean steps "
             "| Soft / Recovery per episode |", "|---|---|---|---|---|---|---|---|---|"]
    for method, m in result["methods"].items():
        per_seed = m.get("collision_free_instances_per_seed", [])
        spread = f" ({', '.join(str(c) for c in per_seed)})" if len(per_seed) > 1 else ""
        lines.append(
            f"| {row_title(method)} | {m.get('n_seeds', 1)} × {m.get('n_episodes', n)} "
            f"| {m['task_success']:.3f} {_ci(m['task_success_ci'])} "
            f"| {m['hard_frame_ratio']:.3f} {_ci(m['hard_frame_ratio_ci'])} "
            f"| {m['collision_rate']:.3f} | {_count(m['collision_free_instances'])}/{n}{spread} "
            f"| {m['cf_success']:.3f} | {m['mean_steps']:.1f} "
            f"| {m['soft_accepted']:.1f} / {m['recovery_steps']:.1f} |")
    lines += ["", "Means over training seeds × instances; 95% CIs from the two-way bootstrap "
              "over training seeds and the shared instances (the Nominal, which no training "
              "seed changes, ran once per instance: its CI resamples instances). "
              "Collision-free instances: the mean over seeds of the per-seed counts (per seed "
              "in parentheses).", "",
              "Paired changes against Nominal (row − Nominal on the same instance, averaged "
              "over seeds and instances; 95% paired two-way bootstrap CI resampling training "
              "seeds and instances) and the paired contingency table of successes "
              "(Nominal × row), summed over training seeds (each cell counts seed × "
              "instance pairs; per seed in the JSON):", "",
              "| Method | Seeds × instances | Δ task success | Δ hard-frame ratio "
              "| both succeed | only Nominal | only row | both fail |",
              "|---|---|---|---|---|---|---|---|"]
    for method, m in result["methods"].items():
        if "contingency_vs_nominal" not in m:
            continue
        c = m["contingency_vs_nominal"]
        lines.append(
            f"| {row_title(method)} | {m.get('n_seeds', 1)} × {m.get('n_episodes', n)} "
            f"| {m['task_success_change']:+.3f} "
            f"{_ci(m['task_success_change_ci'])} | {m['hard_frame_ratio_change']:+.3f} "
            f"{_ci(m['hard_frame_ratio_change_ci'])} | {c['both_succeed']} | "
            f"{c['only_nominal']} | {c['only_other']} | {c['both_fail']} |")
    for method, source in result.get("carried", {}).items():
        lines += ["", f"{row_title(method)}: episodes kept from `{source['from']}` (commit "
                  f"`{source.get('git_commit')}`, the same Nominal episodes), statistics "
                  "recomputed here."]
    lines += per_seed_table(result)
    if result.get("rescue_instance") is not None:
        lines += ["", f"Rescue episode (Figs. 5.6/5.7): instance {result['rescue_instance']}, "
                  f"training seed {result.get('rescue_training_seed', seeds[0])}."]
    lines += ["", f"Command: `{result.get('command', '?')}`  ",
              f"Commit: `{result.get('git_commit', '?')}` · wall clock "
              f"{result.get('wall_clock_seconds', '?')} s · {result.get('machine', {})}", ""]
    return "\n".join(lines)


def protocol_agreement(paired: dict[str, Any], official: dict[str, Any],
                       methods: tuple[str, ...] = ("nominal", "guardrail")) -> dict[str, Any]:
    """Table 5.6: the two protocols side by side and their largest difference."""
    keys = ("task_success", "hard_frame_ratio", "cf_success")
    table: dict[str, Any] = {}
    worst = 0.0
    for method in methods:
        if method not in paired["methods"] or method not in official["methods"]:
            continue
        row = {}
        for key in keys:
            a, b = official["methods"][method][key], paired["methods"][method][key]
            row[key] = {"mt1_official": a, "paired": b, "difference": b - a}
            if key != "cf_success":
                worst = max(worst, abs(b - a))
        table[method] = row
    return {"rows": table, "max_abs_difference_success_hard": worst}


def write_agreement(results_dir: Path, task_name: str) -> dict[str, Any]:
    """Table 5.6 from the two protocol JSONs on disk: ``protocol_agreement.json`` / ``.md``."""
    import json

    out = Path(results_dir) / task_name
    paired = json.loads((out / "paired.json").read_text())
    official = json.loads((out / "mt1_official.json").read_text())
    table = protocol_agreement(paired, official)
    result = {"task": task_name, "protocol": "protocol_agreement",
              "sources": {"paired": paired["git_commit"], "mt1_official": official["git_commit"]},
              "instances": {"paired": paired["instances"], "mt1_official": official["instances"]},
              **table}
    lines = [f"# {task_name} — the two evaluation protocols (Table 5.6)", "",
             f"| Metric | MT1 official ({official['instances']}) Nominal | Ours "
             f"| Paired ({paired['instances']}) Nominal | Ours |", "|---|---|---|---|---|"]
    rows = table["rows"]
    for key, title in (("task_success", "Task success"), ("hard_frame_ratio", "Hard-frame ratio"),
                       ("cf_success", "Collision-free success")):
        if "nominal" in rows and "guardrail" in rows:
            n, g = rows["nominal"][key], rows["guardrail"][key]
            lines.append(f"| {title} | {n['mt1_official']:.3f} | {g['mt1_official']:.3f} "
                         f"| {n['paired']:.3f} | {g['paired']:.3f} |")
    lines += ["", "Largest protocol difference in task success / hard-frame ratio: "
              f"{table['max_abs_difference_success_hard']:.3f}.", ""]
    atomic_write_json(out / "protocol_agreement.json", result)
    atomic_write_bytes(out / "protocol_agreement.md", "\n".join(lines).encode())
    return result


OFFICIAL = 50
"""Instances of the official MT1 protocol (the 50 tasks of ``Meta-World/MT1``)."""
