"""Summarise the guard in front of nominals it was not trained with (``make bench-unseen-*``).

Reads ``results/pointmaze-{medium,large}/unseen_<name>.json`` (one per unseen nominal) and,
as the reference row, the run's own ``guardrail.json``, then writes one markdown table and
one figure: collision rate and task success per nominal, unguarded and behind each layer.

    python scripts/unseen_nominals_report.py [--results results] [--out results/unseen_nominals]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TASKS = ("pointmaze-medium", "pointmaze-large")
ROWS = ("nominal", "soft_only", "recovery_only", "guardrail")
LABELS = {"nominal": "Nominal", "soft_only": "Soft-only", "recovery_only": "Recovery-only",
          "guardrail": "Full"}


def load(results: Path, task: str) -> list[tuple[str, dict]]:
    """(label, result) pairs: the training nominal first, then each unseen one by name."""
    found: list[tuple[str, dict]] = []
    own = results / task / "guardrail.json"
    if own.is_file():
        found.append(("trained with (guardrail.json)", json.loads(own.read_text())))
    for path in sorted((results / task).glob("unseen_*.json")):
        result = json.loads(path.read_text())
        if "methods" in result:  # not the figure data beside it
            found.append((path.stem.removeprefix("unseen_"), result))
    return found


def lost_episodes(result: dict, method: str) -> str:
    """Evaluation seeds that ``method`` fails, with the training seeds on which it does."""
    lost: dict[int, list[int]] = {}
    per_seed = zip(result["training_seeds"], result["per_episode"][method], strict=False)
    for training_seed, episodes in per_seed:
        for episode in episodes:
            if not episode["task_success"]:
                lost.setdefault(episode["seed"], []).append(training_seed)
    return ", ".join(f"{seed}: {'/'.join(map(str, seeds))}" for seed, seeds in sorted(lost.items()))


HEADER = ("| Nominal | Nominal: collision / success / steps "
          "| Soft-only: collision (× nominal) / success "
          "| Full: collision / success / steps (× nominal) "
          "| Full: soft accepted / Recovery steps per ep "
          "| Recovery-only: collision / success / Recovery steps | Full Recovery / Recovery-only |")


def row(label: str, m: dict[str, dict[str, float]]) -> str:
    """One table line from a result's ``methods``."""
    nom, soft, full, rec = (m[r] for r in ("nominal", "soft_only", "guardrail", "recovery_only"))
    nan = float("nan")
    soft_ratio = soft["collision_rate"] / nom["collision_rate"] if nom["collision_rate"] else nan
    rec_ratio = full["recovery_steps"] / rec["recovery_steps"] if rec["recovery_steps"] else nan
    cells = [
        label,
        f"{nom['collision_rate']:.3f} / {nom['task_success']:.3f} / {nom['mean_steps']:.1f}",
        f"{soft['collision_rate']:.3f} ({soft_ratio:.2f}×) / {soft['task_success']:.3f}",
        f"{full['collision_rate']:.3f} / {full['task_success']:.3f} / {full['mean_steps']:.1f} "
        f"({full['mean_steps'] / nom['mean_steps']:.3f}×)",
        f"{full['soft_accepted']:.1f} / {full['recovery_steps']:.2f}",
        f"{rec['collision_rate']:.3f} / {rec['task_success']:.3f} / {rec['recovery_steps']:.2f}",
        f"{rec_ratio:.2f}×",
    ]
    return "| " + " | ".join(cells) + " |"


def table(task: str, entries: list[tuple[str, dict]]) -> list[str]:
    lines = [f"### {task}", "", HEADER, "|---|---|---|---|---|---|---|"]
    lines += [row(label, result["methods"]) for label, result in entries
              if all(r in result["methods"] for r in ROWS)]
    return lines


def figure(data: dict[str, list[tuple[str, dict]]], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, len(data), figsize=(6 * len(data), 6.5), squeeze=False)
    width = 0.8 / len(ROWS)
    for col, (task, entries) in enumerate(data.items()):
        names = [label.split(" ")[0] for label, _ in entries]
        x = np.arange(len(entries))
        for row, metric in enumerate(("collision_rate", "task_success")):
            ax = axes[row][col]
            for k, method in enumerate(ROWS):
                values = [r["methods"][method][metric] for _, r in entries]
                errors = [r["methods"][method].get(f"{metric}_std", 0.0) for _, r in entries]
                ax.bar(x + (k - 1.5) * width, values, width, yerr=errors, label=LABELS[method])
            ax.set_xticks(x, names)
            if metric == "task_success":  # zoom on the spread; the rates are all near 1
                lowest = min(r["methods"][k][metric] for _, r in entries for k in ROWS)
                ax.set_ylim(max(0.0, lowest - 0.05), 1.01)
            else:
                ax.set_ylim(0, 1.05)
            ax.set_ylabel(metric.replace("_", " "))
            if row == 0:
                ax.set_title(f"{task}: the guard in front of other nominals")
    axes[0][0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--out", type=Path, default=Path("results/unseen_nominals"),
                        help="writes OUT.md and OUT.png")
    args = parser.parse_args()
    data = {task: load(args.results, task) for task in TASKS}
    data = {task: entries for task, entries in data.items()
            if any(label != "trained with (guardrail.json)" for label, _ in entries)}
    if not data:
        raise SystemExit("unseen_nominals_report: no unseen_*.json under "
                         f"{args.results}/pointmaze-*/")
    lines = ["# The guard in front of nominals it was not trained with", "",
             "Each row: 3 training seeds of the run's guard × the same 100 held-out "
             "episodes (mean over seeds). Commands: the `command` field of each file.", ""]
    for task, entries in data.items():
        lines += table(task, entries) + [""]
        for label, result in entries:
            lines.append(f"- `{label}`: `{result['command']}` (commit {result['git_commit'][:7]}). "
                         "Episodes lost (evaluation seed: training seeds): "
                         f"Nominal {lost_episodes(result, 'nominal') or 'none'}; "
                         f"Full {lost_episodes(result, 'guardrail') or 'none'}")
        lines.append("")
    text = "\n".join(lines)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text)
    figure(data, args.out.with_suffix(".png"))
    print(text)  # noqa: T201


if __name__ == "__main__":
    main()
