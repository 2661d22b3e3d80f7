"""Reading an intervention audit log back: ``guardrl inspect LOG``.

:func:`read_log` reads the part files a :class:`~guardrl.runtime.audit.DecisionLog` wrote
(one table, rows in the order they were appended), :func:`summarize` counts what the guard
did (tier shares, latency, interventions per episode), :func:`format_summary` prints that as
a table and :func:`plot_episode_timelines` draws one PNG per episode: the tier of every step
as a colour strip, the clearance d_obs, and Q̂_H at a_nom (before) and of the executed
proposal (after) over the steps. An *intervention* is a step whose executed action is the
guard's, not the nominal: tier ``soft``, ``recovery`` or ``invalid``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from guardrl.errors import ArtifactError
from guardrl.runtime.audit import COLUMNS, FORMAT, FORMAT_VERSION, TIER_LABELS, part_files
from guardrl.runtime.records import Tier

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = ["INTERVENTION_TIERS", "TIER_COLOURS", "log_columns", "format_summary",
           "plot_episode_timelines", "read_log", "summarize"]

INTERVENTION_TIERS = (Tier.SOFT, Tier.RECOVERY, Tier.INVALID)
"""Tiers whose executed action is the guard's, not the nominal."""

TIER_COLOURS = {Tier.NOMINAL: "0.55", Tier.GATED: "0.85", Tier.SOFT: "tab:blue",
                Tier.SOFT_REJECTED: "lightsteelblue", Tier.RECOVERY: "tab:orange",
                Tier.INVALID: "tab:red"}
"""Colour of each tier in the timelines (soft and Recovery as in the evaluation figures)."""


def read_log(path: str | os.PathLike[str]) -> pa.Table:
    """Read a decision log: a :class:`~guardrl.runtime.audit.DecisionLog` directory, or one
    of its part files.

    Parameters
    ----------
    path
        The log directory (or a single ``part-NNNNNN.parquet``).

    Returns
    -------
    pyarrow.Table
        Every flushed row, in append order, with the columns of
        :data:`guardrl.runtime.audit.COLUMNS`. Temporary files of a chunk whose write was
        interrupted are ignored.

    Raises
    ------
    ArtifactError
        For a missing path, a directory without part files, or a part that is damaged,
        not Parquet or not written by a decision log.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(path)
    if not root.exists():
        raise ArtifactError(f"decision log {root}: not found")
    if root.is_dir():
        files = part_files(root)
        if not files:
            raise ArtifactError(
                f"decision log {root}: no part files (part-NNNNNN.parquet); not a decision "
                "log, or nothing was flushed yet")
    else:
        files = [root]
    tables = []
    for file in files:
        try:
            table = pq.read_table(file)
        except (pa.ArrowException, OSError) as exc:
            raise ArtifactError(f"decision log {root}: cannot read {file.name}: the part is "
                                f"damaged or not Parquet ({exc})") from exc
        meta = table.schema.metadata or {}
        if meta.get(b"guardrl.format") != FORMAT.encode():
            raise ArtifactError(f"decision log {root}: {file.name} is not a decision-log part "
                                f"(no {FORMAT!r} format in its metadata)")
        version = meta.get(b"guardrl.format_version", b"?").decode()
        if version != str(FORMAT_VERSION):
            raise ArtifactError(f"decision log {root}: {file.name} has format version "
                                f"{version}; this guardrl reads version {FORMAT_VERSION}")
        missing = [c for c in COLUMNS if c not in table.column_names]
        if missing:
            raise ArtifactError(f"decision log {root}: {file.name} lacks the columns "
                                f"{missing}")
        tables.append(table.select(list(COLUMNS)).replace_schema_metadata(meta))
    try:
        return pa.concat_tables(tables)
    except pa.ArrowInvalid as exc:
        raise ArtifactError(f"decision log {root}: its parts do not share one schema (a "
                            f"different action size?): {exc}") from exc


def log_columns(log: pa.Table | Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The columns of a log as numpy arrays (actions (N, A), labels and reasons as str)."""
    if isinstance(log, Mapping):
        return {k: np.asarray(v) for k, v in log.items()}
    out: dict[str, np.ndarray] = {}
    for name in log.column_names:
        column = log.column(name)
        if name in ("nominal_action", "executed_action"):
            flat = column.combine_chunks().flatten().to_numpy(zero_copy_only=False)
            out[name] = flat.reshape(len(column), -1) if len(column) else \
                flat.reshape(0, 0)
        elif name in ("tier_label", "invalid_reason"):
            out[name] = np.asarray(column.to_pylist(), dtype=object)
        else:
            out[name] = column.to_numpy()
    return out


def _episodes(cols: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Distinct (env, episode) pairs, sorted, and each row's index into them."""
    keys = np.stack([np.asarray(cols["env"], dtype=np.int64),
                     np.asarray(cols["episode"], dtype=np.int64)], axis=1)
    if keys.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    return unique, inverse.reshape(-1)


def summarize(log: pa.Table | Mapping[str, Any]) -> dict[str, Any]:
    """What the guard did in a log.

    Parameters
    ----------
    log
        :func:`read_log`'s table (or its :func:`log_columns`).

    Returns
    -------
    dict
        ``decisions``, ``envs``, ``episodes``; ``tiers``: ``{label: {"count", "share"}}``
        for every tier; ``latency_us``: ``median``, ``p99``, ``max`` of ``seconds`` (µs);
        ``interventions``: ``total`` and per episode ``mean``, ``median``, ``max``,
        ``episodes_with_any``; ``per_episode``: one dict per (env, episode) with
        ``steps``, ``interventions``, ``soft``, ``recovery``, ``invalid`` and
        ``min_clearance``.
    """
    cols = log_columns(log)
    tier = np.asarray(cols["tier"], dtype=np.int64)
    n = int(tier.size)
    counts = np.bincount(tier, minlength=len(TIER_LABELS)) if n else \
        np.zeros(len(TIER_LABELS), dtype=np.int64)
    tiers = {label: {"count": int(counts[code]), "share": float(counts[code] / n) if n else 0.0}
             for code, label in enumerate(TIER_LABELS)}
    seconds = np.asarray(cols["seconds"], dtype=np.float64)
    seconds = seconds[np.isfinite(seconds)] * 1e6
    latency = ({"median": float(np.median(seconds)), "p99": float(np.percentile(seconds, 99)),
                "max": float(seconds.max())} if seconds.size else
               {"median": float("nan"), "p99": float("nan"), "max": float("nan")})
    keys, inverse = _episodes(cols)
    k = keys.shape[0]
    intervening = np.isin(tier, [int(t) for t in INTERVENTION_TIERS])
    per_tier = {t: np.bincount(inverse, weights=tier == int(t), minlength=k).astype(np.int64)
                for t in INTERVENTION_TIERS}
    steps = np.bincount(inverse, minlength=k)
    per_episode_count = np.bincount(inverse, weights=intervening, minlength=k).astype(np.int64)
    clearance = np.full(k, np.inf)
    np.fmin.at(clearance, inverse, np.asarray(cols["clearance"], dtype=np.float64))
    per_episode = [
        {"env": int(keys[j, 0]), "episode": int(keys[j, 1]), "steps": int(steps[j]),
         "interventions": int(per_episode_count[j]),
         "soft": int(per_tier[Tier.SOFT][j]), "recovery": int(per_tier[Tier.RECOVERY][j]),
         "invalid": int(per_tier[Tier.INVALID][j]),
         "min_clearance": float(clearance[j]) if np.isfinite(clearance[j]) else float("nan")}
        for j in range(k)
    ]
    interventions = {
        "total": int(intervening.sum()),
        "mean": float(per_episode_count.mean()) if k else 0.0,
        "median": float(np.median(per_episode_count)) if k else 0.0,
        "max": int(per_episode_count.max()) if k else 0,
        "episodes_with_any": int((per_episode_count > 0).sum()),
    }
    return {"decisions": n, "envs": int(np.unique(keys[:, 0]).size), "episodes": k,
            "tiers": tiers, "latency_us": latency, "interventions": interventions,
            "per_episode": per_episode}


def format_summary(summary: Mapping[str, Any], max_episodes: int = 30) -> str:
    """:func:`summarize`'s result as plain-text tables (the first ``max_episodes``
    episodes listed)."""
    lines = [f"{summary['decisions']} decisions, {summary['episodes']} episodes, "
             f"{summary['envs']} env(s)", "", f"{'tier':<14} {'count':>8} {'share':>8}"]
    for label, row in summary["tiers"].items():
        lines.append(f"{label:<14} {row['count']:>8} {100 * row['share']:>7.1f}%")
    lat = summary["latency_us"]
    lines += ["", f"latency (µs): median {lat['median']:.1f}, p99 {lat['p99']:.1f}, "
                  f"max {lat['max']:.1f}"]
    iv = summary["interventions"]
    lines += [f"interventions (soft, recovery, invalid): {iv['total']} in all; per episode "
              f"mean {iv['mean']:.2f}, median {iv['median']:.1f}, max {iv['max']}; "
              f"{iv['episodes_with_any']} of {summary['episodes']} episodes have any", ""]
    header = (f"{'env':>4} {'episode':>8} {'steps':>6} {'interv.':>8} {'soft':>5} "
              f"{'recov.':>6} {'invalid':>7} {'min d_obs':>9}")
    lines.append(header)
    rows = summary["per_episode"]
    for row in rows[:max_episodes]:
        lines.append(f"{row['env']:>4} {row['episode']:>8} {row['steps']:>6} "
                     f"{row['interventions']:>8} {row['soft']:>5} {row['recovery']:>6} "
                     f"{row['invalid']:>7} {row['min_clearance']:>9.3f}")
    if len(rows) > max_episodes:
        lines.append(f"... {len(rows) - max_episodes} more episodes")
    return "\n".join(lines)


def plot_episode_timelines(log: pa.Table | Mapping[str, Any], out_dir: str | os.PathLike[str],
                           max_episodes: int | None = None) -> list[Path]:
    """One PNG per episode: the tier strip, the clearance and Q̂_H before/after over steps.

    Parameters
    ----------
    log
        :func:`read_log`'s table (or its :func:`log_columns`).
    out_dir
        Folder for the figures (created), named ``env{E}-episode{K:04d}.png``.
    max_episodes
        Plot only the first this many episodes, in (env, episode) order (None: all).

    Returns
    -------
    list of Path
        The PNGs written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    cols = log_columns(log)
    keys, inverse = _episodes(cols)
    count = keys.shape[0] if max_episodes is None else min(keys.shape[0], max(0, max_episodes))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cmap = ListedColormap([TIER_COLOURS[Tier(code)] for code in range(len(TIER_LABELS))])
    paths = []
    for j in range(count):
        rows = np.flatnonzero(inverse == j)
        rows = rows[np.argsort(cols["step"][rows], kind="stable")]
        step = np.asarray(cols["step"][rows], dtype=np.int64)
        tier = np.asarray(cols["tier"][rows], dtype=np.int64)
        fig, axes = plt.subplots(3, 1, figsize=(9, 5.5), sharex=True,
                                 gridspec_kw={"height_ratios": [0.5, 1.4, 1.4]})
        strip, ax_clr, ax_q = axes
        lo, hi = (step.min() - 0.5, step.max() + 0.5) if step.size else (-0.5, 0.5)
        strip.imshow(tier[None, :], aspect="auto", cmap=cmap, vmin=-0.5,
                     vmax=len(TIER_LABELS) - 0.5, interpolation="nearest",
                     extent=(lo, hi, 0.0, 1.0))
        strip.set_yticks([])
        strip.set_ylabel("tier")
        present = [Tier(t) for t in np.unique(tier)]
        strip.legend(handles=[Patch(color=TIER_COLOURS[t], label=t.label) for t in present],
                     loc="upper center", bbox_to_anchor=(0.5, 1.9), ncol=len(present),
                     fontsize=8, frameon=False)
        ax_clr.plot(step, cols["clearance"][rows], color="k", lw=1.2)
        ax_clr.set_ylabel("clearance d_obs")
        ax_q.plot(step, cols["hard_risk_before"][rows], ".-", color="tab:red", lw=1, ms=3,
                  label="Q̂_H before (a_nom)")
        ax_q.plot(step, cols["hard_risk_after"][rows], ".-", color="tab:blue", lw=1, ms=3,
                  label="Q̂_H after (proposal)")
        ax_q.set_ylabel("Q̂_H")
        ax_q.set_xlabel("step")
        ax_q.legend(loc="upper right", fontsize=8)
        env, episode = int(keys[j, 0]), int(keys[j, 1])
        n_int = int(np.isin(tier, [int(t) for t in INTERVENTION_TIERS]).sum())
        fig.suptitle(f"env {env}, episode {episode}: {step.size} steps, {n_int} "
                     "interventions", y=0.995)
        fig.tight_layout()
        path = out / f"env{env}-episode{episode:04d}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
