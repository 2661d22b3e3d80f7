"""Add the 95% CIs over seeds × episodes to results files written before they existed.

``guardrl evaluate`` (and ``reproduce``) writes ``<metric>_ci``, ``n_seeds`` and
``n_episodes`` per row (:func:`guardrl.evaluation.aggregate.summarize_with_cis`). Results
files from before carry the per-episode records they need (``per_episode``, beside
``per_seed``), so this computes the same fields from them, re-runs nothing and changes no
other number; it checks that each row's means are those of its episodes. Without
``--write`` it prints the tables; with it, it updates the JSON and the ``.md`` beside it::

    python scripts/recompute_cis.py                 # every evaluate result under results/
    python scripts/recompute_cis.py results/pointmaze-medium/guardrail.json --write

Only ``evaluate`` results qualify (``methods`` + ``per_seed`` + ``per_episode`` per training
seed). The paired protocols keep their own CIs; robustness and nominal-only files carry no
per-seed episode lists and are skipped (their next run writes the intervals).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from guardrl.evaluation.aggregate import INTERVAL, summarize_with_cis
from guardrl.evaluation.report import methods_table, write_results
from guardrl.experiments.provenance import git_commit

ADDED = ("n_seeds", "n_episodes")


def qualifies(result: dict[str, Any]) -> bool:
    """An ``evaluate`` result: per-seed rows and per-seed episode lists for every row."""
    methods, per_seed, per_episode = (result.get(k) for k in ("methods", "per_seed",
                                                               "per_episode"))
    if not (isinstance(methods, dict) and isinstance(per_seed, dict)
            and isinstance(per_episode, dict)):
        return False
    return all(isinstance(per_seed.get(m), list) and isinstance(per_episode.get(m), list)
               and all(isinstance(seed, list) for seed in per_episode[m]) for m in methods)


def with_cis(result: dict[str, Any], commit: str) -> dict[str, Any]:
    """``result`` with ``<metric>_ci``, ``n_seeds`` and ``n_episodes`` added to every row
    and ``interval`` after ``methods``; every other value as it was."""
    methods = {}
    for name, row in result["methods"].items():
        new = summarize_with_cis(result["per_seed"][name], result["per_episode"][name])
        for key, value in row.items():  # the means and stds on disk are these rows'
            if key in new and isinstance(value, float) and abs(new[key] - value) > 1e-9 * max(
                    1.0, abs(value)):
                raise ValueError(f"{name}.{key}: {value} on disk, {new[key]} from per_seed")
        methods[name] = {**row, **{k: v for k, v in new.items()
                                   if k.endswith("_ci") or k in ADDED}}
    out: dict[str, Any] = {}
    for key, value in result.items():
        if key == "interval":
            continue
        out[key] = methods if key == "methods" else value
        if key == "methods":
            out["interval"] = {**INTERVAL, "added_by": "scripts/recompute_cis.py",
                               "at_commit": commit}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="*", type=Path,
                        help="results JSONs (default: every evaluate result under results/)")
    parser.add_argument("--write", action="store_true",
                        help="update the JSONs and their .md in place (default: print)")
    args = parser.parse_args()
    paths = args.paths or sorted(Path("results").rglob("*.json"))
    commit = git_commit()
    for path in paths:
        result = json.loads(path.read_text())
        if not qualifies(result):
            if args.paths:
                print(f"{path}: not an evaluate result with per-seed episodes; skipped")  # noqa: T201
            continue
        updated = with_cis(result, commit)
        if args.write:
            write_results(path, updated)
            print(f"{path}: intervals added")  # noqa: T201
        else:
            print(f"## {path}\n\n{methods_table(updated)}\n")  # noqa: T201


if __name__ == "__main__":
    main()
