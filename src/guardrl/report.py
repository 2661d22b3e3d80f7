"""Results on disk: JSON with its rendered markdown table beside it (``DESIGN.md``).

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
)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3f}"
    return str(value)


def methods_table(result: dict[str, Any]) -> str:
    """Markdown table of ``result["methods"]`` with the metric columns of DESIGN.md."""
    header = "| Method | " + " | ".join(title for _, title in METHOD_COLUMNS) + " |"
    rule = "|---" * (len(METHOD_COLUMNS) + 1) + "|"
    rows = [header, rule]
    for name, metrics in result["methods"].items():
        cells = [_fmt(metrics.get(key, float("nan"))) for key, _ in METHOD_COLUMNS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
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


def render_markdown(result: dict[str, Any]) -> str:
    """The markdown page written beside a results JSON."""
    title = f"# {result.get('task', '?')} — {result.get('protocol', '?')}"
    if "methods" in result:
        body = methods_table(result)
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
