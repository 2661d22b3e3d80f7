"""Split a PointMaze evaluation's extra task time by how much the nominal itself touches
the walls in the same episode. Reads ``per_episode`` of an evaluation file (the nominal's
row is the same for every training seed) and, for each guarded row, groups the
(training seed, episode) pairs by the nominal's collision count in that episode::

    python scripts/time_by_contacts.py results/pointmaze-medium/guardrail.json \
        --out results/ablations/time_cost/by_nominal_contacts_medium.json

Writes the table as JSON (and a scatter of extra steps against the nominal's collisions
next to it, ``.png``) and prints it. ``per_recovery_step`` adds the task time each Recovery
step costs: Recovery-only's over the nominal, and Full's over Soft-only on the same pairs,
split by whether Soft-only collided in the episode.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

BINS = ((0, 0), (1, 20), (21, 10**9))


def _label(low: int, high: int) -> str:
    return f"{low}" if low == high else (f"{low}+" if high >= 10**9 else f"{low}-{high}")


def _per_recovery_step(per_episode: dict, nominal: dict) -> dict:
    """Task time per Recovery step: Recovery-only's extra steps over the nominal, and Full's
    over Soft-only on the same (training seed, episode) pairs, split by whether Soft-only
    collided in that episode."""
    if not {"guardrail", "soft_only", "recovery_only"} <= set(per_episode):
        return {}

    def flat(method: str) -> list[dict]:
        return [e for seed_rows in per_episode[method] for e in seed_rows]

    def ratio(extra: float, recovery: float) -> float | None:
        return round(extra / recovery, 2) if recovery else None

    rec = flat("recovery_only")
    out = {"recovery_only_over_nominal": ratio(
        sum(e["steps"] - nominal[e["seed"]]["steps"] for e in rec),
        sum(e["recovery_steps"] for e in rec))}
    pairs = list(zip(flat("guardrail"), flat("soft_only"), strict=True))
    for label, keep in (("all", lambda s: True), ("soft_only_collided", lambda s: s > 0),
                        ("soft_only_collision_free", lambda s: s == 0)):
        group = [(f, s) for f, s in pairs if keep(s["collisions"])]
        extra = sum(f["steps"] - s["steps"] for f, s in group)
        recovery = sum(f["recovery_steps"] for f, _ in group)
        out[f"full_over_soft_only_{label}"] = {
            "pairs": len(group),
            "extra_steps_per_episode": round(extra / len(group), 2) if group else None,
            "recovery_steps_per_episode": round(recovery / len(group), 2) if group else None,
            "steps_per_recovery_step": ratio(extra, recovery)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("evaluation", type=Path)
    parser.add_argument("--methods", nargs="+", default=["guardrail", "soft_only", "recovery_only"])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    data = json.loads(args.evaluation.read_text())
    per_episode = data["per_episode"]
    nominal = {e["seed"]: e for e in per_episode["nominal"][0]}
    table: dict = {"source": str(args.evaluation), "git_commit_of_source": data["git_commit"],
                   "bins": "the nominal's collision count in the same episode", "methods": {}}
    points = {}
    for method in args.methods:
        rows = [e for seed_rows in per_episode[method] for e in seed_rows]
        extra_all = sum(e["steps"] - nominal[e["seed"]]["steps"] for e in rows)
        nominal_all = sum(nominal[e["seed"]]["steps"] for e in rows)
        out = {"episodes": len(rows), "steps_ratio": round(1 + extra_all / nominal_all, 4),
               "bins": {}}
        for low, high in BINS:
            group = [e for e in rows if low <= nominal[e["seed"]]["collisions"] <= high]
            if not group:
                continue
            extra = sum(e["steps"] - nominal[e["seed"]]["steps"] for e in group)
            base = sum(nominal[e["seed"]]["steps"] for e in group)
            out["bins"][_label(low, high)] = {
                "episodes": len(group),
                "nominal_mean_steps": round(base / len(group), 1),
                "extra_steps_per_episode": round(extra / len(group), 2),
                "steps_ratio": round(1 + extra / base, 4),
                "share_of_extra_steps": round(extra / extra_all, 3) if extra_all else None,
                "recovery_steps": round(sum(e["recovery_steps"] for e in group) / len(group), 2),
                "soft_accepted": round(sum(e["soft_accepted"] for e in group) / len(group), 2),
                "success": round(sum(e["task_success"] for e in group) / len(group), 3),
            }
        table["methods"][method] = out
        points[method] = [(nominal[e["seed"]]["collisions"],
                           e["steps"] - nominal[e["seed"]]["steps"]) for e in rows]
    table["per_recovery_step"] = _per_recovery_step(per_episode, nominal)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(table, indent=2) + "\n")
    print(json.dumps(table, indent=2))  # noqa: T201

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for method, pts in points.items():
        ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=8, alpha=0.5, label=method)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("nominal's collisions in the episode")
    ax.set_ylabel("guarded steps - nominal steps")
    ax.set_title(f"{data['task']}: where the extra time is spent")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out.with_suffix(".png"), dpi=110)


if __name__ == "__main__":
    main()
