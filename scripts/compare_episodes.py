"""Compare two evaluation files episode by episode: which episodes of a row differ in
anything but the minimum clearance, and by how much the minimum clearance moved. Used to
check that a numerics change leaves the committed rows as they were::

    python scripts/compare_episodes.py NEW.json results/pointmaze-medium/guardrail.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("new", type=Path)
    parser.add_argument("old", type=Path)
    parser.add_argument("--method", default="guardrail")
    args = parser.parse_args()
    new = json.loads(args.new.read_text())["per_episode"][args.method]
    old = json.loads(args.old.read_text())["per_episode"][args.method]
    changed, worst, total = 0, 0.0, 0
    for seed_new, seed_old in zip(new, old, strict=True):
        for a, b in zip(seed_new, seed_old, strict=True):
            total += 1
            other = sorted(k for k in a if k != "min_clearance" and a[k] != b[k])
            worst = max(worst, abs(a["min_clearance"] - b["min_clearance"]))
            if other:
                changed += 1
                print(json.dumps({"seed": a["seed"], **{k: [a[k], b[k]] for k in other}}))  # noqa: T201
    print(json.dumps({"method": args.method, "episodes": total,  # noqa: T201
                      "differ_beyond_min_clearance": changed,
                      "largest_min_clearance_change": worst}))


if __name__ == "__main__":
    main()
