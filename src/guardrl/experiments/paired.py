"""Meta-World evaluation protocols (Sec. 5.3, Tables 5.5–5.7, D.1, Figs. 5.6–5.7).

* ``paired`` (K = 150): each evaluation instance of the seed-0 pool is reset once and
  snapshotted (MuJoCo state + the env's task state, :func:`guardrl.tasks.metaworld.snapshot`);
  every row (Nominal, Guardrail, Hard-only, Recovery RL at ε = 0.5 and 0.8, …) starts from
  a restore of that snapshot, so all rows see the identical initial state.
* ``mt1_official`` (50 instances): the 50 tasks of ``Meta-World/MT1`` built with seed 0,
  each row from its own ``set_task`` + ``reset`` (no snapshot), as the benchmark runs them:
  an independent second pipeline.

For each row: the metrics of :mod:`guardrl.evaluation.rollout`, 95% percentile-bootstrap CIs
over instances of task success and hard-frame ratio, collision-free instance counts, and for
the guard rows the paired bootstrap CI of the change against Nominal and the paired
contingency table of successes. The rescue episode of Figs. 5.6/5.7 (an instance Nominal
fails and Guardrail solves, with the most nominal hard frames) is replayed deterministically
from its snapshot with per-step recording: TCP path, wall distance, Q̂_H and Q̂_S of the
nominal action under the trained online critic, TCP height, and the tier of every step. """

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
    "recovery_rl": "Recovery RL (training ε)",
}


def row_title(method: str) -> str:
    if method.startswith("recovery_rl_eps"):
        return f"Recovery RL (ε={method.removeprefix('recovery_rl_eps')})"
    return ROW_TITLES.get(method, method)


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
    training_seed: int = 0
    """Which trained guard / Recovery RL model to evaluate (one seed, as the thesis)."""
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
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.instances < 1 or self.bootstrap < 1:
            raise ConfigError("instances and bootstrap must be ≥ 1")
        if "nominal" not in self.methods:
            raise ConfigError("the paired protocols compare against 'nominal': include it")


def bootstrap_ci(values: np.ndarray, resamples: int, seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap CI of the mean of ``values`` (resampling instances)."""
    return bootstrap_mean_ci(values, resamples, np.random.default_rng(seed))


def contingency(nominal: np.ndarray, other: np.ndarray) -> dict[str, int]:
    """Paired 2×2 table of task successes (Nominal × other row)."""
    a, b = np.asarray(nominal, dtype=bool), np.asarray(other, dtype=bool)
    return {"both_succeed": int(np.sum(a & b)), "only_nominal": int(np.sum(a & ~b)),
            "only_other": int(np.sum(~a & b)), "both_fail": int(np.sum(~a & ~b))}


def row_statistics(episodes: list[EpisodeMetrics], nominal: list[EpisodeMetrics] | None,
                   resamples: int) -> dict[str, Any]:
    """Summary + CIs of one row; with ``nominal``, the paired changes and contingency."""
    out: dict[str, Any] = dict(summarize(episodes))
    success = np.array([e.task_success for e in episodes], dtype=np.float64)
    hard = np.array([e.hard_frame_ratio for e in episodes])
    out["task_success_ci"] = bootstrap_ci(success, resamples, seed=1)
    out["hard_frame_ratio_ci"] = bootstrap_ci(hard, resamples, seed=2)
    out["collision_free_instances"] = int(sum(e.collisions == 0 for e in episodes))
    out["cf_success_instances"] = int(sum(e.cf_success for e in episodes))
    if nominal is not None:
        base_success = np.array([e.task_success for e in nominal], dtype=np.float64)
        base_hard = np.array([e.hard_frame_ratio for e in nominal])
        out["task_success_change"] = float(np.mean(success - base_success))
        out["task_success_change_ci"] = bootstrap_ci(success - base_success, resamples, 3)
        out["hard_frame_ratio_change"] = float(np.mean(hard - base_hard))
        out["hard_frame_ratio_change_ci"] = bootstrap_ci(hard - base_hard, resamples, 4)
        out["contingency_vs_nominal"] = contingency(base_success, success)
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
    """Run one protocol; write ``<protocol>.json`` / ``.md`` (and the figures)."""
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
    per_method: dict[str, list[EpisodeMetrics]] = {m: [] for m in stage.methods}
    method_seconds = dict.fromkeys(stage.methods, 0.0)
    try:
        policies = {m: method_policy(task, env, m, run_dir, stage.training_seed, make_nominal,
                                     stage.deploy or None) for m in stage.methods}
        bar = tqdm(range(count), desc=f"{stage.protocol} {task.name}",
                   disable=not stage.progress)
        for index in bar:
            seed = EVAL_SEED_BASE + index
            snap = None
            if stage.protocol == "paired":
                first = task.reset(env, seed)[0]
                snap = snapshot(env, first)
            for method, policy in policies.items():
                tick = Stopwatch()
                start = functools.partial(restore, env, snap) if snap is not None else \
                    functools.partial(_mt1_start, env, index)
                per_method[method].append(run_episode(task, env, policy, seed, start=start))
                method_seconds[method] += tick.seconds
            bar.set_postfix({m[:10]: f"{np.mean([e.task_success for e in r]):.2f}"
                             for m, r in per_method.items()})
        nominal = per_method["nominal"]
        methods = {m: row_statistics(rows, None if m == "nominal" else nominal,
                                     stage.bootstrap) for m, rows in per_method.items()}
        for m in methods:
            methods[m]["wall_clock_seconds"] = round(method_seconds[m], 1)
        figures: list[str] = []
        out = Path(stage.results_dir) / task.name if stage.results_dir else run_dir / "evaluation"
        rescue = None
        if stage.figures and stage.protocol == "paired" and "guardrail" in per_method:
            rescue = _rescue_index(nominal, per_method["guardrail"])
            if rescue is not None:
                data = _rescue_replay(task, env, policies, rescue, run_dir,
                                      stage.training_seed, make_nominal)
                atomic_write_json(out / "rescue_episode.json", data)
                figures = render_rescue_figures(data, out)
    finally:
        env.close()
    result = {**result_header(clock.seconds), "task": task.name, "protocol": stage.protocol,
              "training_seed": stage.training_seed, "instances": count,
              "episode_seeds": [EVAL_SEED_BASE, EVAL_SEED_BASE + count - 1],
              "pool": "seed-0 evaluation pool (first 50 = MT1 seed-0 tasks)"
              if stage.protocol == "paired" else "Meta-World/MT1 seed-0 tasks",
              "bootstrap_resamples": stage.bootstrap, "deploy": stage.deploy,
              "methods": methods,
              "rescue_instance": rescue, "figures": figures,
              "per_episode": {m: [dataclasses.asdict(e) for e in rows]
                              for m, rows in per_method.items()}}
    atomic_write_json(out / f"{stage.protocol}.json", result)
    atomic_write_bytes(out / f"{stage.protocol}.md", render_paired_markdown(result).encode())
    return {"results": str(out / f"{stage.protocol}.json"), "figures": figures,
            "methods": methods, "wall_clock_seconds": round(clock.seconds, 1)}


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
    """Replay instance ``index`` for Nominal and Guardrail with per-step recording (the
    replay is deterministic, so it is the evaluated episode)."""
    from guardrl.experiments.artifacts import online_dir
    from guardrl.tasks.metaworld import restore, snapshot
    from guardrl.training.critic import load_critic

    critic, _ = load_critic(online_dir(run_dir, training_seed) / "critic.pt")
    seed = EVAL_SEED_BASE + index
    snap = snapshot(env, task.reset(env, seed)[0])
    data: dict[str, Any] = {"task": task.name, "instance": index, "episode_seed": seed,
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


def render_paired_markdown(result: dict[str, Any]) -> str:
    """Tables 5.5/D.1 (rows with CIs) and 5.7 (ablation, trigger counts) for one protocol."""
    n = result["instances"]
    lines = [f"# {result['task']} — {result['protocol']} protocol ({n} instances)", "",
             "| Method | Task success (95% CI) | Hard-frame ratio (95% CI) | Collision rate "
             "(episode) | Collision-free instances | CF success | Mean steps "
             "| Soft / Recovery per episode |", "|---|---|---|---|---|---|---|---|"]
    for method, m in result["methods"].items():
        lines.append(
            f"| {row_title(method)} | {m['task_success']:.3f} {_ci(m['task_success_ci'])} "
            f"| {m['hard_frame_ratio']:.3f} {_ci(m['hard_frame_ratio_ci'])} "
            f"| {m['collision_rate']:.3f} | {m['collision_free_instances']}/{n} "
            f"| {m['cf_success']:.3f} | {m['mean_steps']:.1f} "
            f"| {m['soft_accepted']:.1f} / {m['recovery_steps']:.1f} |")
    lines += ["", "Paired changes against Nominal (95% bootstrap CI over instances) and the "
              "paired contingency table of successes (Nominal × row):", "",
              "| Method | Δ task success | Δ hard-frame ratio | both succeed | only Nominal "
              "| only row | both fail |", "|---|---|---|---|---|---|---|"]
    for method, m in result["methods"].items():
        if "contingency_vs_nominal" not in m:
            continue
        c = m["contingency_vs_nominal"]
        lines.append(
            f"| {row_title(method)} | {m['task_success_change']:+.3f} "
            f"{_ci(m['task_success_change_ci'])} | {m['hard_frame_ratio_change']:+.3f} "
            f"{_ci(m['hard_frame_ratio_change_ci'])} | {c['both_succeed']} | "
            f"{c['only_nominal']} | {c['only_other']} | {c['both_fail']} |")
    if result.get("rescue_instance") is not None:
        lines += ["", f"Rescue episode (Figs. 5.6/5.7): instance {result['rescue_instance']}."]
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
