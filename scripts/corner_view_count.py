"""How often the corner reading of the imminent view changes what the guard sees.

Runs the trained guard of ``RUN/online/seed<k>`` (deployed as its config says) on
selection-pool episodes in front of the trained nominal (``clean``) and the collision
seeker (``seeker``), and counts, over every guarded step, the steps with a wall ahead
within the task's corner clearance and those at which the corner reading gives another ĝ
than the view without it (``guardrl.runtime.step.imminent_view``)::

    python scripts/corner_view_count.py pointmaze-medium RUN 5
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np
from _run import add_run_arguments, open_run, run_guard

from guardrl.evaluation.faults import CollisionSeeker
from guardrl.evaluation.rollout import GuardedPolicy, run_episode
from guardrl.runtime import step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    args = parser.parse_args()
    task, env, low, high, nominal = open_run(args)
    committed = step.imminent_view
    counts = {"steps": 0, "ahead_within_corner": 0, "view_changed": 0}

    def counting(geometry: Any, lookahead: float, corner: float = 0.0) -> Any:
        seen = committed(geometry, lookahead, corner)
        counts["steps"] += 1
        ahead = getattr(geometry, "ahead", None)
        if lookahead > 0.0 and ahead is not None and ahead.clearance < corner:
            counts["ahead_within_corner"] += 1
            if not np.allclose(seen.away, committed(geometry, lookahead, 0.0).away):
                counts["view_changed"] += 1
        return seen

    step.imminent_view = counting  # guarded_step looks the view up at call time
    try:
        for kind in ("clean", "seeker"):
            counts.update(dict.fromkeys(counts, 0))
            guard = run_guard(args, task, low, high)
            proposer = nominal if kind == "clean" else CollisionSeeker(task, env, low, high)
            policy = GuardedPolicy(task, env, proposer, guard)
            for i in range(args.episodes):
                run_episode(task, env, policy, args.seed_base + i)
            print(json.dumps({"run": str(args.run_dir), "training_seed": args.training_seed,  # noqa: T201
                              "nominal": kind, "episodes": args.episodes,
                              "corner_clearance": step.corner_of(task, guard), **counts}),
                  flush=True)
    finally:
        step.imminent_view = committed
    env.close()


if __name__ == "__main__":
    main()
