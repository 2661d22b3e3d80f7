"""Print the latency table of docs/results/latency.md from the per-task ``latency.json``
files (``guardrl bench-latency TASK``), one column per file::

    python scripts/latency_table.py results/latency.json results/pointmaze-large/latency.json \\
        results/panda-reach-obstacle/latency.json results/metaworld-pick-place-wall/latency.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROWS = (
    ("forced soft correction, median / p99",
     lambda d: f"**{_ms(d['paths_us']['soft']['median_us'])} / "
               f"{_ms(d['paths_us']['soft']['p99_us'])} ms**"),
    ("torch-autograd reference, median (fast / reference)",
     lambda d: f"{_ms(d['reference']['reference_us']['median_us'], 1)} ms "
               f"({d['reference']['speedup_median']:.1f}×)"),
    ("fast vs reference, largest action difference (300 states)",
     lambda d: f"{d['reference']['max_action_difference']:.1e}"),
    ("boundary units per twin member, mean (max) of 256",
     lambda d: f"{d['boundary_units']['mean']:.1f} ({d['boundary_units']['max']})"),
    ("gated / no trigger / Recovery, median",
     lambda d: " / ".join(f"{d['paths_us'][p]['median_us']:.0f}"
                          for p in ("gated", "no_trigger", "recovery")) + " µs"),
    ("as deployed, median / p99 / **max** of the recorded states",
     lambda d: f"{d['deployed']['all']['median_us']:.0f} µs / "
               f"{_ms(d['deployed']['all']['p99_us'])} ms / **{_ms(d['max_deployed_us'])} ms**"),
    ("first decision in a fresh process, deployed (× its median)",
     lambda d: f"{d['cold_start']['deployed']['first_us']:.0f} µs "
               f"({d['cold_start']['deployed']['first_us'] / d['cold_start']['deployed']['next_median_us']:.2f}×)"),  # noqa: E501
    ("`guardrl.load` (warm-up included)", lambda d: f"{d['load_seconds']:.2f} s"),
    ("batched decisions/s, N = 1 / 256",
     lambda d: " / ".join(f"{b['decisions_per_s'] / 1000:.1f}k" for b in d["batched"]
                          if b["n_envs"] in (1, 256))),
)


def _ms(us: float, digits: int = 2) -> str:
    return f"{us / 1000:.{digits}f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", type=Path, nargs="+")
    args = parser.parse_args()
    data = [json.loads(f.read_text()) for f in args.files]
    names = [f"{d['task']} (K = {d['guard']['candidates']})" for d in data]
    print("| | " + " | ".join(names) + " |")  # noqa: T201
    print("|---" * (len(names) + 1) + "|")  # noqa: T201
    for label, cell in ROWS:
        print(f"| {label} | " + " | ".join(cell(d) for d in data) + " |")  # noqa: T201
    commits = sorted({d["git_commit"][:7] for d in data})
    hosts = sorted({d["machine"]["platform"] for d in data})
    print(f"\nCommits: {', '.join(commits)}; hosts: {', '.join(hosts)}")  # noqa: T201


if __name__ == "__main__":
    main()
