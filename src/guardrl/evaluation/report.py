"""Results on disk: JSON with its rendered markdown table beside it (``docs/architecture.md``).

Reads nothing but the result dicts it is given; it never re-runs an experiment.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from guardrl.io import atomic_write_bytes, atomic_write_json

METHOD_COLUMNS = (
    ("task_success", "Task success"),
    ("collision_rate", "Collision rate"),
    ("mean_collisions", "Mean collisions"),
    ("cf_success", "CF success"),
    ("hard_frame_ratio", "Hard-frame ratio"),
    ("min_clearance", "Min clearance"),
    ("mean_steps", "Mean steps"),
    ("soft_accepted", "Soft corrections / ep"),
    ("recovery_steps", "Recovery steps / ep"),
)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3f}"
    return str(value)


OPTIONAL_COLUMNS = (("survival_10", "10-step survival"),
                    ("recovery_entries", "Recovery entries / ep"),
                    ("bounce_episodes", "Episodes > 3 entries"))
"""Columns shown only when the results carry them (the perturbation protocol)."""


def _mean_cell(metrics: dict[str, Any], key: str) -> str:
    """``mean [low, high]`` where the row has ``<key>_ci``, else ``mean ± std`` (over
    training seeds) where it has a ``<key>_std`` above float noise, else the mean."""
    cell = _fmt(metrics.get(key, float("nan")))
    ci = metrics.get(f"{key}_ci")
    if ci is not None:
        return f"{cell} [{_fmt(float(ci[0]))}, {_fmt(float(ci[1]))}]"
    std = metrics.get(f"{key}_std")
    if std is not None and std >= 5e-4:  # hide float noise
        cell += f" ± {_fmt(std)}"
    return cell


def interval_note(result: dict[str, Any]) -> str:
    """The line under a table of rates over seeds × episodes: what its brackets mean."""
    reps = result.get("interval", {}).get("reps")
    episodes = "selection-pool episodes (not held out)" if result.get("pool") == "selection" \
        else "held-out episodes"
    return ("Brackets: 95% CI of the mean, a two-way bootstrap that resamples training seeds "
            f"and, shared by every drawn seed, the {episodes} "
            f"({f'{reps:,} resamples, ' if reps else ''}`guardrl.evaluation.aggregate`); "
            "seeds × episodes: the runs behind each row (the nominal, which no training "
            "seed changes, is one run). ± : std over training seeds, for a figure measured "
            "per seed only.")


def methods_table(result: dict[str, Any]) -> str:
    """Markdown table of ``result["methods"]`` with the metric columns of
    :mod:`guardrl.evaluation.rollout`: ``mean [low, high]`` where a row carries the 95% CI
    over seeds × episodes (:mod:`guardrl.evaluation.aggregate`), with a seeds × episodes
    column and a line under the table saying what the brackets are; otherwise a
    ``<metric>_std`` (over training seeds) is shown as ``mean ± std``."""
    rows_in = result["methods"]
    columns = [*METHOD_COLUMNS, *[(k, t) for k, t in OPTIONAL_COLUMNS
                                  if any(k in m for m in rows_in.values())]]
    sized = any("n_seeds" in m for m in rows_in.values())
    titles = ["Method", *(["Seeds × episodes"] if sized else []), *(t for _, t in columns)]
    header = "| " + " | ".join(titles) + " |"
    rule = "|---" * len(titles) + "|"
    rows = [header, rule]
    for name, metrics in rows_in.items():
        cells = [name]
        if sized:
            cells.append(f"{metrics['n_seeds']} × {metrics['n_episodes']}"
                         if "n_seeds" in metrics else "–")
        cells += [_mean_cell(metrics, key) for key, _ in columns]
        rows.append("| " + " | ".join(cells) + " |")
    if any(f"{k}_ci" in m for m in rows_in.values() for k, _ in columns):
        rows += ["", interval_note(result)]
    return "\n".join(rows)


def quality_table(result: dict[str, Any]) -> str:
    """Markdown table of critic-quality figures (one row per critic variant)."""
    rows = ["| Critic | AUROC (E_K) | AUROC from safe states | ECE vs E_K | ECE vs γ_H^k hit "
            "| E_K rate | mean γ_H^k hit | mean Q_H |",
            "|---|---|---|---|---|---|---|---|"]
    for name, q in result["quality"].items():
        cells = [q["auroc"], q["auroc_from_safe"], q["ece"], q["ece_discounted"],
                 q["event_rate"], q["mean_discounted_hit"], q["mean_hard_risk"]]
        rows.append(f"| {name} | " + " | ".join(_fmt(c) for c in cells) + " |")
    return "\n".join(rows)


def latency_tables(result: dict[str, Any]) -> str:
    """The latency benchmark's tables: forced paths, deployed tiers, reference, batched."""
    def row(name: str, t: dict[str, Any]) -> str:
        return (f"| {name} | {int(t['count'])} | {t['median_us']:.1f} | {t['p99_us']:.1f} | "
                f"{t['max_us']:.1f} |")

    head = ["| Path | decisions | median µs | p99 µs | max µs |", "|---|---|---|---|---|"]
    paths = [row(name, t) for name, t in result["paths_us"].items()]
    ref = result["reference"]
    paths.append(row("soft, torch-autograd reference", ref["reference_us"]))
    for flag, t in result["warm_start_soft_us"].items():
        paths.append(row(f"soft along trajectories, warm start {flag}", t))
    deployed = result["deployed"]
    tiers = ", ".join(f"{k} {v}" for k, v in deployed["tiers"].items())
    batched = ["| N envs per call | decisions/s | per-call median µs | per-call p99 µs |",
               "|---|---|---|---|"]
    for b in result["batched"]:
        batched.append(f"| {b['n_envs']} | {b['decisions_per_s']:,.0f} | "
                       f"{b['per_call_median_us']:.1f} | {b['per_call_p99_us']:.1f} |")
    return "\n".join([
        *head, *paths, "",
        f"As deployed (trained thresholds, {result['states']} recorded states; {tiers}): "
        f"median {deployed['all']['median_us']:.1f} µs, p99 {deployed['all']['p99_us']:.1f} µs.",
        f"Fast vs reference on {ref['states']} soft corrections: {ref['speedup_median']:.1f}x "
        f"faster (median), largest action difference {ref['max_action_difference']:.2g}"
        + (f"; {ref['beyond_tolerance']} of them differ by more than {ref['tolerance']:g}."
           if "beyond_tolerance" in ref else "."),
        *([f"Boundary units of layer 0 (ReLU evaluated per action) on those states: "
           f"{result['boundary_units']['mean']:.1f} of {result['boundary_units']['units']} "
           f"per twin member on average, at most {result['boundary_units']['max']}."]
          if result.get("boundary_units", {}).get("mean") is not None else []), "",
        *batched, "", *_cold_start_lines(result),
        f"Threads: {result.get('threads')}; guard {result.get('guard')}."])


def _cold_start_lines(result: dict[str, Any]) -> list[str]:
    """The cold-start table (first decision per tier in a fresh process), when measured."""
    cold = result.get("cold_start")
    if not cold:
        return []
    medians = {p: t["median_us"] for p, t in result["paths_us"].items()}
    medians["deployed"] = result["deployed"]["all"]["median_us"]
    lines = ["| Fresh process, path | load s | first decision µs | its tier | path median µs "
             "| first / median |", "|---|---|---|---|---|---|"]
    for path, c in cold.items():
        med = medians.get(path)
        ratio = f"{c['first_us'] / med:.2f}" if med else "–"
        lines.append(f"| {path} | {c['load_seconds']:.3f} | {c['first_us']:.1f} | "
                     f"{c['first_tier']} | {f'{med:.1f}' if med else '–'} | {ratio} |")
    lines += ["", f"`guardrl.load` {result['load_seconds']:.3f} s (median over the fresh "
              f"processes, warm-up included); the deployed guard's slowest of "
              f"{result['states']} decisions {result['max_deployed_us']:.1f} µs.", ""]
    return lines


def render_markdown(result: dict[str, Any]) -> str:
    """The markdown page written beside a results JSON."""
    title = f"# {result.get('task', '?')} — {result.get('protocol', '?')}"
    if "methods" in result:
        body = methods_table(result)
    elif "paths_us" in result:
        body = latency_tables(result)
    elif "quality" in result:
        body = quality_table(result) + (
            f"\n\nE_K: a hard frame among s_t … s_t+K, K = {result.get('event_horizon')}; "
            "held-out episodes."
        )
    else:
        body = ""
    footer = (f"\n\nCommand: `{result.get('command', '?')}`  \n"
              f"Commit: `{result.get('git_commit', '?')}` · wall clock "
              f"{result.get('wall_clock_seconds', '?')} s · {result.get('machine', {})}")
    return f"{title}\n\n{body}{footer}\n"


def write_results(path: Path, result: dict[str, Any]) -> None:
    """Write ``result`` to ``path`` (JSON) and its markdown table beside it, atomically."""
    path = Path(path)
    atomic_write_json(path, result)
    atomic_write_bytes(path.with_suffix(".md"), render_markdown(result).encode())


# -- figures ---------------------------------------------------------------------------

TIER_STYLE = {2: ("soft correction", "tab:blue", "o"), 4: ("Recovery", "tab:orange", "s"),
              -2: ("forced perturbation", "tab:purple", "D")}
"""Marker style per trace tier code: ``Tier.SOFT`` (2), ``Tier.RECOVERY`` (4) and the
perturbation test's forced steps (``perturb.FORCED_TIER``, -2; -1 marks an episode's end)."""


def select_representative(nominal: list[dict[str, Any]], guardrail: list[dict[str, Any]]) -> int:
    """The episode where the guard helps most: nominal collisions minus guarded ones,
    preferring guarded successes (Fig. 5.3 picks such an episode)."""
    def gain(i: int) -> tuple[float, float]:
        g = guardrail[i]
        return (float(g["task_success"]), nominal[i]["collisions"] - g["collisions"])

    return max(range(len(nominal)), key=gain)


def _draw_walls(ax: Any, walls: dict[str, Any]) -> None:
    from matplotlib.patches import Rectangle

    for (cx, cy), (hx, hy) in zip(walls["centers"], walls["half_sizes"], strict=True):
        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="0.35", lw=0))
    centers = [c for c in walls["centers"]]
    xs = [c[0] for c in centers]
    ys = [c[1] for c in centers]
    ax.set_xlim(min(xs) - 0.5, max(xs) + 0.5)
    ax.set_ylim(min(ys) - 0.5, max(ys) + 0.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def render_maze_figures(data: dict[str, Any], out_dir: Path, prefix: str = "guardrail",
                        ) -> list[str]:
    """Fig. 5.3/D.1 (representative episode, Nominal vs Guardrail) and Fig. D.4 (collision
    heatmaps) as PNGs in ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out_dir = Path(out_dir)
    paths = []
    rep = data["representative"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    for ax, method in zip(axes, ("nominal", "guardrail"), strict=True):
        _draw_walls(ax, data["walls"])
        trace = rep[method]
        xy = np.array([step["position"] for step in trace])
        ax.plot(xy[:, 0], xy[:, 1], color="tab:green", lw=1.5, label="trajectory")
        ax.plot(*xy[0], marker="^", color="k", ms=9, label="start")
        ax.plot(*xy[-1], marker="*", color="gold", mec="k", ms=14, label="end")
        for tier, (label, colour, marker) in TIER_STYLE.items():
            pts = np.array([s["position"] for s in trace if s["tier"] == tier])
            if len(pts):
                ax.scatter(pts[:, 0], pts[:, 1], s=14, color=colour, marker=marker,
                           label=f"{label} ({len(pts)})", zorder=3)
        hits = np.array([n["position"] for s, n in zip(trace[:-1], trace[1:], strict=True)
                         if s.get("hard_next")])
        if len(hits):
            ax.scatter(hits[:, 0], hits[:, 1], s=22, color="red", marker="x",
                       label=f"collision frames ({len(hits)})", zorder=4)
        ax.set_title(f"{method}: {len(trace) - 1} steps, {len(hits)} hard frames")
        ax.legend(loc="lower left", fontsize=7, framealpha=0.85)
    fig.suptitle(f"{data['task']} — episode seed {rep['episode_seed']}")
    fig.tight_layout()
    path = out_dir / f"{prefix}_episode.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(str(path))

    methods = list(data["collisions"])
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4.4))
    axes = np.atleast_1d(axes)
    centers = np.asarray(data["walls"]["centers"])
    extent = [centers[:, 0].min() - 0.5, centers[:, 0].max() + 0.5,
              centers[:, 1].min() - 0.5, centers[:, 1].max() + 0.5]
    for ax, method in zip(axes, methods, strict=True):
        pts = np.asarray(data["collisions"][method]).reshape(-1, 2)
        _draw_walls(ax, data["walls"])
        if len(pts):
            ax.hist2d(pts[:, 0], pts[:, 1], bins=40, range=[extent[:2], extent[2:]],
                      cmap="magma_r", cmin=1)
        ax.set_title(f"{method}: {len(pts)} hard frames")
    fig.suptitle(f"{data['task']} — collision heatmaps (training seed "
                 f"{data['training_seed']}, all evaluation episodes)")
    fig.tight_layout()
    path = out_dir / f"{prefix}_collision_heatmap.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(str(path))
    return paths
