"""The online-budget curve of a sweep: each evaluation row as a function of the online steps.

Reads the record of a ``guardrl sweep`` whose grid has several ``--online-steps`` (one
``evaluate`` per budget cell, over the same training seeds and held-out episodes) and writes
``results/budget/<task>.json`` (the table: per method and budget, the mean, the 95% CI over
seeds × episodes and the seeds × episodes behind it), ``.md`` and ``.png``::

    guardrl sweep pointmaze-medium --seeds 0 1 2 --online-steps 10000 30000 100000 \\
        --stages online calibrate evaluate --methods nominal guardrail soft_only \\
        --runs-root runs/sweeps/medium-30k --name medium-budget --results-dir results
    python scripts/budget_curve.py results/sweeps/medium-budget.json

The cells' evaluation files live in the sweep's run folders (not committed); the numbers are
copied into the budget file, which records the sweep's command and commit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

METRICS = ("collision_rate", "task_success", "mean_steps", "soft_accepted", "recovery_steps",
           "recovery_entries")
"""The columns of the budget table, in order."""


def budget_table(record: dict[str, Any], task: str) -> dict[str, Any]:
    """Per method, per budget: mean, CI and seeds × episodes of each of :data:`METRICS`."""
    cells = sorted((r for r in record["results"] if r["task"] == task and r["results"]),
                   key=lambda r: r["online_steps"])
    if not cells:
        raise SystemExit(f"{task}: the sweep record has no finished evaluation cell")
    rows: dict[str, dict[str, Any]] = {}
    for cell in cells:
        result = json.loads(Path(cell["results"]).read_text())
        for method, m in result["methods"].items():
            per_budget = rows.setdefault(method, {})
            per_budget[str(cell["online_steps"])] = {
                "n_seeds": m.get("n_seeds"), "n_episodes": m.get("n_episodes"),
                **{k: {"mean": m[k], "ci": m.get(f"{k}_ci")} for k in METRICS if k in m}}
    return {"task": task, "budgets": [c["online_steps"] for c in cells],
            "training_seeds": cells[0]["training_seeds"], "methods": rows,
            "sweep": {"name": record["name"], "command": record["command"],
                      "git_commit": record["git_commit"]},
            "command": "python scripts/budget_curve.py " + " ".join(_argv())}


def _argv() -> list[str]:
    import sys

    return sys.argv[1:]


def markdown(table: dict[str, Any]) -> str:
    lines = [f"# {table['task']} — online budget", "",
             "| Method | Online steps | Seeds × episodes | " + " | ".join(METRICS) + " |",
             "|---" * (len(METRICS) + 3) + "|"]
    for method, per_budget in table["methods"].items():
        for steps, row in per_budget.items():
            cells = []
            for k in METRICS:
                v = row.get(k)
                if v is None:
                    cells.append("–")
                elif v["ci"]:
                    cells.append(f"{v['mean']:.3f} [{v['ci'][0]:.3f}, {v['ci'][1]:.3f}]")
                else:
                    cells.append(f"{v['mean']:.3f}")
            lines.append(f"| {method} | {int(steps):,} | {row['n_seeds']} × {row['n_episodes']}"
                         f" | " + " | ".join(cells) + " |")
    sweep = table["sweep"]
    lines += ["", "Brackets: 95% CI over training seeds × held-out episodes "
              "(`guardrl.evaluation.aggregate`).", "",
              f"Sweep: `{sweep['command']}` at `{sweep['git_commit']}`  ",
              f"Table: `{table['command']}`", ""]
    return "\n".join(lines)


def figure(table: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = ("collision_rate", "recovery_steps", "mean_steps")
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.8))
    for ax, key in zip(axes, panels, strict=True):
        for method, per_budget in table["methods"].items():
            steps = [int(s) for s in per_budget]
            rows = [per_budget[s].get(key) for s in per_budget]
            if any(r is None for r in rows):
                continue
            mean = [r["mean"] for r in rows]
            ax.plot(steps, mean, marker="o", label=method)
            if all(r["ci"] for r in rows):
                ax.fill_between(steps, [r["ci"][0] for r in rows], [r["ci"][1] for r in rows],
                                alpha=0.15)
        ax.set_xscale("log")
        ax.set_xlabel("online steps per seed")
        ax.set_title(key.replace("_", " "))
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"{table['task']}: online budget ({len(table['training_seeds'])} seeds, "
                 "95% CI over seeds × episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("record", type=Path, help="a guardrl sweep record (JSON)")
    parser.add_argument("--task", help="the task (default: the record's only task)")
    parser.add_argument("--out", type=Path, default=Path("results/budget"))
    args = parser.parse_args()
    record = json.loads(args.record.read_text())
    tasks = sorted({r["task"] for r in record["results"]})
    task = args.task or (tasks[0] if len(tasks) == 1 else None)
    if task is None:
        raise SystemExit(f"the record holds several tasks ({', '.join(tasks)}); pass --task")
    table = budget_table(record, task)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{task}.json"
    path.write_text(json.dumps(table, indent=1) + "\n")
    path.with_suffix(".md").write_text(markdown(table))
    figure(table, path.with_suffix(".png"))
    print(f"wrote {path}, .md and .png")  # noqa: T201


if __name__ == "__main__":
    main()
