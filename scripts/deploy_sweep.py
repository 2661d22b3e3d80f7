"""Selection-pool sweep of deployment overrides of a trained guard.

Evaluates the guard of ``RUN/online/seed0`` with each override on selection-pool episodes
(seeds 5,000,000 + i: never an evaluation seed, see ``guardrl.seeds.EVAL_SEED_BASE``)
in front of the trained nominal (``clean``), the collision-seeking nominal of the
robustness suite (``seeker``) and/or a constant full thrust in a direction drawn per
episode (``thrust``, :class:`~guardrl.evaluation.faults.ConstantThrust`), and prints one
JSON line per override. Used to choose preset
values without looking at evaluation episodes, e.g. (the PointMaze Recovery values)::

    python scripts/deploy_sweep.py pointmaze-medium runs/pointmaze-medium-rscale2 20 \
        clean,seeker '{"guard": {"recovery_enter": 0.35, "recovery_exit": 0.45}}'

An override is ``{"guard": {GuardConfig field: value}, "recovery": {...}}`` as in
``guardrl.experiments.artifacts.load_guard``; ``{}`` deploys the guard as trained. ``--motion-gate``
feeds the gate the motion-derived v_app alone (no ``Task.commanded_velocity``), e.g. to
compare the arms' commanded-approach gate with it. ``--unguarded`` runs
the proposer alone (no guard), and ``--seed-base`` moves the episode seeds, e.g. to
``guardrl.seeds.EVAL_SEED_BASE`` to compare how hard the pool is with the held-out set.
"""

from __future__ import annotations

import argparse
import json

from _run import add_run_arguments, open_run, run_guard

from guardrl.evaluation.faults import CollisionSeeker, ConstantThrust
from guardrl.evaluation.rollout import GuardedPolicy, run_episode, summarize

METRICS = ("task_success", "collision_rate", "hard_frame_ratio", "mean_steps", "min_clearance",
           "recovery_steps", "soft_accepted")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("nominals", help="comma-separated: clean, seeker, thrust")
    parser.add_argument("overrides", nargs="+", help="JSON deploy overrides")
    parser.add_argument("--unguarded", action="store_true", help="run the proposer alone")
    args = parser.parse_args()
    task, env, low, high, nominal = open_run(args)
    seeds = [args.seed_base + i for i in range(args.episodes)]
    for spec in args.overrides:
        guard = run_guard(args, task, low, high, json.loads(spec))
        out = {}
        for name in args.nominals.split(","):
            if name not in ("clean", "seeker", "thrust"):
                parser.error(f"nominals are clean, seeker and thrust, got {name!r}")
            proposer = (nominal if name == "clean" else ConstantThrust(low, high)
                        if name == "thrust" else CollisionSeeker(task, env, low, high))
            policy = proposer if args.unguarded else GuardedPolicy(task, env, proposer, guard)
            summary = summarize([run_episode(task, env, policy, s) for s in seeds])
            out[name] = {k: round(summary[k], 4) for k in METRICS}
        print(json.dumps({"run": str(args.run_dir), "variant": args.variant,  # noqa: T201
                          "override": json.loads(spec),
                          "motion_gate": args.motion_gate, "unguarded": args.unguarded,
                          "seed_base": args.seed_base, **out}),
              flush=True)
    env.close()


if __name__ == "__main__":
    main()
