"""Pool the files of ``scripts/select_trust_multi_nominal.sh`` over training seeds and
apply the selection rule of ``results/ablations/trust_multi_nominal/README.json``::

    python scripts/trust_multi_nominal_report.py results/ablations/trust_multi_nominal

Prints a Markdown table per maze (Full's clean task success, collision rate and mean steps
behind each nominal and radius, the nominal alone, the seeker and thrust collision rates,
Soft-only's rows from the ``soft_only_*.jsonl`` files and the pushed episodes of
``scripts/select_trust_pushed.sh`` (``pushed_*.jsonl``, and ``pushed_retrained*`` of
retrained guards) when they are there)
and the radius the rule picks, and writes the same as ``summary.json`` / ``summary.md``.
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

RADII = (0.5, 0.625, 0.75)


def _radius(override: dict) -> float:
    return float(override.get("guard", {}).get("trust_radius", 0.75))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--trained-radius", type=float, default=0.75)
    args = parser.parse_args()
    summary: dict = {}
    lines = []
    for maze in ("medium", "large"):
        files = sorted(args.folder.glob(f"pointmaze-{maze}_seed*.jsonl"))
        if not files:
            continue
        # (nominal, radius or "alone", proposer) -> list of per-seed metric dicts
        cells: dict = collections.defaultdict(list)
        for path in files:
            for line in path.read_text().splitlines():
                row = json.loads(line)
                key = "alone" if row["unguarded"] else _radius(row["override"])
                for proposer in ("clean", "seeker", "thrust"):
                    if proposer in row:
                        cells[(row["nominal_name"], key, proposer)].append(row[proposer])

        def mean(name, key, proposer, metric, cells=cells):
            values = [r[metric] for r in cells.get((name, key, proposer), [])]
            return sum(values) / len(values) if values else None

        soft: dict = collections.defaultdict(list)  # (nominal, radius) -> per-seed clean rows
        for path in sorted(args.folder.glob(f"soft_only_pointmaze-{maze}_seed*.jsonl")):
            for line in path.read_text().splitlines():
                row = json.loads(line)
                soft[(row["nominal_name"], _radius(row["override"]))].append(row["clean"])
        nominals = sorted({k[0] for k in cells}, key=lambda n: (n != "trained", n))
        table = {"seeds": len(files), "nominals": {}}
        worst_gap = {r: 0.0 for r in RADII}
        passes = {r: True for r in RADII}
        for name in nominals:
            alone = mean(name, "alone", "clean", "task_success")
            entry = {"alone": {m: mean(name, "alone", "clean", m)
                               for m in ("task_success", "collision_rate", "mean_steps")}}
            for r in RADII:
                row = {m: mean(name, r, "clean", m) for m in
                       ("task_success", "collision_rate", "mean_steps", "recovery_steps",
                        "soft_accepted")}
                for proposer in ("seeker", "thrust"):
                    row[f"{proposer}_collision_rate"] = mean(name, r, proposer, "collision_rate")
                entry[r] = row
                gap = alone - row["task_success"]
                worst_gap[r] = max(worst_gap[r], gap)
                if row["collision_rate"] > 0 or gap > 0.01 + 1e-9 or (
                        row["seeker_collision_rate"] or 0) > 0:
                    passes[r] = False
            table["nominals"][name] = entry
        passing = [r for r in RADII if passes[r]]
        pick = max(passing) if passing else min(RADII, key=lambda r: (worst_gap[r], -r))
        table.update({"passes": {str(r): passes[r] for r in RADII},
                      "worst_success_gap": {str(r): round(worst_gap[r], 4) for r in RADII},
                      "pick": pick})
        summary[maze] = table
        lines += [f"## pointmaze-{maze} ({len(files)} guards x 50 selection episodes)", "",
                  "| Nominal | Alone: success / collision / steps | "
                  + " | ".join(f"Full δ {r}: success / collision / steps" for r in RADII) + " |",
                  "|---|---|" + "---|" * len(RADII)]
        for name, entry in table["nominals"].items():
            a = entry["alone"]
            cols = [f"{a['task_success']:.3f} / {a['collision_rate']:.3f} / {a['mean_steps']:.1f}"]
            for r in RADII:
                e = entry[r]
                cols.append(f"{e['task_success']:.3f} / {e['collision_rate']:.3f} / "
                            f"{e['mean_steps']:.1f}")
            lines.append(f"| {name} | " + " | ".join(cols) + " |")
        trained = table["nominals"].get("trained", {})
        if trained:
            lines += ["", "| Trained nominal, δ | Seeker collision rate | Thrust collision rate "
                      "| Recovery steps / ep | Soft accepted / ep |", "|---|---|---|---|---|"]
            for r in RADII:
                e = trained[r]
                lines.append(f"| {r} | {e['seeker_collision_rate']:.3f} | "
                             f"{e['thrust_collision_rate']:.3f} | {e['recovery_steps']:.2f} | "
                             f"{e['soft_accepted']:.1f} |")
        if soft:
            table["soft_only"] = {}
            lines += ["", "| Soft-only behind | " + " | ".join(
                f"δ {r}: success / collision rate (× the nominal's)" for r in RADII) + " |",
                "|---|" + "---|" * len(RADII)]
            for name in sorted({k[0] for k in soft}, key=lambda n: (n != "trained", n)):
                alone = mean(name, "alone", "clean", "collision_rate")
                cols, entry = [], {}
                for r in RADII:
                    rows = soft[(name, r)]
                    ok = sum(x["task_success"] for x in rows) / len(rows)
                    hit = sum(x["collision_rate"] for x in rows) / len(rows)
                    entry[r] = {"task_success": ok, "collision_rate": hit, "guards": len(rows)}
                    cols.append(f"{ok:.3f} / {hit:.3f} ({hit / alone:.2f}×)")
                table["soft_only"][name] = entry
                lines.append(f"| {name} | " + " | ".join(cols) + " |")
        pushed: dict = collections.defaultdict(int)  # radius -> episodes with a hard frame
        pushed_n: dict = collections.defaultdict(int)
        files = [*sorted(args.folder.glob(f"pushed_pointmaze-{maze}_seed*.jsonl")),
                 *sorted(args.folder.glob(f"pushed_retrained*_pointmaze-{maze}.jsonl"))]
        for path in files:
            for line in path.read_text().splitlines():
                row = json.loads(line)
                if "guardrail" in row:  # the per-row line of perturbed_collisions.py
                    key = (f"retrained {row['trained_trust_radius']}"
                           if "trained_trust_radius" in row else row["trust_radius"])
                    pushed[key] += row["guardrail"]["episodes_with_hard_frames"]
                    pushed_n[key] += row["guardrail"]["episodes"]
        if pushed_n:
            table["pushed_episodes_with_hard_frames"] = {
                str(r): [pushed[r], pushed_n[r]] for r in pushed_n}
            lines += ["", "Pushed selection episodes with a hard frame (Full): " + ", ".join(
                f"δ {r}: {pushed[r]} / {pushed_n[r]}" for r in pushed_n)
                + " (not part of the rule)."]
        lines += ["", "Worst success gap to the nominal alone: "
                  + ", ".join(f"δ {r}: {worst_gap[r]:+.3f}" for r in RADII)
                  + f". Passing rule (1): {passing or 'none'}. **Pick: δ {pick}.**", ""]
    (args.folder / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    (args.folder / "summary.md").write_text("\n".join(lines))
    print("\n".join(lines))  # noqa: T201


if __name__ == "__main__":
    main()
