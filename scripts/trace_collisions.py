"""Trace the decisions that lead into each guarded episode's first hard frame.

For every episode with a collision, prints the nearest link or body part when the task
exposes one (Panda: the PyBullet link index) and the guard's last ``--steps`` decisions
before the hard frame: step, tier, clearance, Q̂_H(a_nom), Q̂_H of the executed action,
the reference critic's Q̂_H(a_nom) (Recovery's test), the
gate's v_app and the nominal / executed actions. A summary counts the tiers of the actions
that led into hard frames. Seeds default to the selection pool (5,000,000 + i)::

    python scripts/trace_collisions.py panda-reach-obstacle runs/panda-reach-obstacle 40 \\
        --seed-base 900000000 --motion-gate

``--motion-gate`` feeds the gate the motion-derived v_app alone, as before the Panda
adapter's commanded-approach gate. Each decision is ``guarded_step``'s own (with the
imminent-obstacle view of ``GuardConfig.obstacle_lookahead``; the printed ``v_app`` is the
gate's; the sensing options are not applied). ``--thrust`` puts a constant full thrust
in a per-episode direction (``ConstantThrust``) in place of the nominal. ``--seeker`` puts
the robustness suite's collision seeker in place of the nominal, and ``--deploy JSON``
overrides the trained guard's configs (``{"guard": {...}}``, as in
``guardrl.experiments.artifacts.load_guard``), e.g. Large's seeker under the two Recovery releases::

    python scripts/trace_collisions.py pointmaze-large RUN 5 --seeker --steps 12 \
        --deploy '{"guard": {"recovery_release": "settled"}}'
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np
from _run import add_run_arguments, open_run, run_guard, start_episode

from guardrl.evaluation.faults import CollisionSeeker, ConstantThrust
from guardrl.nominal import propose
from guardrl.runtime.step import guarded_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("--steps", type=int, default=6, help="decisions shown per episode")
    parser.add_argument("--seeker", action="store_true",
                        help="the collision-seeking nominal of the robustness suite")
    parser.add_argument("--thrust", action="store_true",
                        help="a constant full thrust in a per-episode direction (ConstantThrust)")
    parser.add_argument("--deploy", default="{}", help="JSON deploy overrides of the guard")
    args = parser.parse_args()
    task, env, low, high, nominal = open_run(args)
    if args.seeker:
        nominal = CollisionSeeker(task, env, low, high)
    if args.thrust:
        nominal = ConstantThrust(low, high)
    guard = run_guard(args, task, low, high, json.loads(args.deploy))
    from guardrl.tasks.panda import PandaReachObstacleTask

    sim = task.sim if isinstance(task, PandaReachObstacleTask) else None
    into: collections.Counter[str] = collections.Counter()
    collided = 0
    for seed in range(args.seed_base, args.seed_base + args.episodes):
        obs, geometry = start_episode(task, env, guard, nominal, seed)
        history: list[dict[str, object]] = []
        first = True
        for t in range(task.max_episode_steps):
            proposal = propose(nominal, obs, geometry)
            action, d, _, approach, phi = guarded_step(task, guard, geometry, proposal)
            q_ref = guard.reference.evaluate_pairs(  # Recovery's test (Eq. 4.13)
                np.asarray(phi, np.float32)[None], np.asarray(proposal, np.float32)[None])[0][0]
            history.append({"step": t, "tier": d.tier.label, "lock_steps": int(d.lock_steps),
                            "clearance": round(geometry.clearance, 4),
                            "q_h_nominal": round(float(d.hard_risk_before), 3),
                            "q_h_executed": round(float(d.hard_risk_after), 3),
                            "q_h_reference": round(float(q_ref), 3),
                            "v_app": round(float(approach), 4),
                            "nominal": np.round(proposal, 4).tolist(),
                            "executed": np.round(action, 4).tolist()})
            obs, _, terminated, truncated, _ = env.step(action)
            geometry = task.geometry(env, obs, action)
            if task.hard(geometry):
                into[d.tier.label] += 1
                if first:
                    first = False
                    collided += 1
                    link = None
                    if sim is not None:
                        points = sim(env).closest_points()
                        link = min(points, key=lambda p: p[2])[0] if points else None
                    print(json.dumps({"seed": seed, "link": link,  # noqa: T201
                                      "decisions": history[-args.steps:]}))
            if terminated or truncated:
                break
    print(json.dumps({"episodes": args.episodes, "with_collision": collided,  # noqa: T201
                      "tier_into_hard_frames": dict(into)}))
    env.close()


if __name__ == "__main__":
    main()
