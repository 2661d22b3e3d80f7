"""Where the hard frames under clearance noise come from (issue 18, noise-aware guarding).

Runs the robustness suite's ``geometry_noise`` fault (:class:`FaultyGuardedPolicy`, the same
noise streams: seed 7 as ``scripts/sensing_select.py``) for the guard as trained and for the
guard told ``--spec`` (``GuardConfig.clearance_noise``), with per-step traces, and
classifies every hard frame by the tier of the action that led into it and by what the guard
saw at that step: the true clearance, the noisy reading, the filtered estimate d̂ and the
lower bound d̂ − z·σ_f that the Recovery entry and release read. A hard frame is a *late
entry* when the true clearance was already below δ_enter at some step of the ``--before``
steps leading into it while the guard was not in Recovery. Seeds default to the selection
pool::

    python scripts/noise_collisions.py panda-reach-obstacle runs/panda-reach-obstacle 100 \\
        --sigma 0.01 --spec 0.01 --training-seed 0 --out /tmp/noise.json
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from _run import add_run_arguments, open_run, run_guard

from guardrl.evaluation.faults import FaultConfig, FaultyGuardedPolicy
from guardrl.evaluation.rollout import run_episode
from guardrl.experiments.provenance import git_commit
from guardrl.io import atomic_write_json
from guardrl.nominal.load import run_nominal_factory
from guardrl.runtime.records import Tier

TIER_NAMES = {int(t): t.label for t in Tier}
RECOVERY = int(Tier.RECOVERY)


class Recorder(FaultyGuardedPolicy):
    """:class:`FaultyGuardedPolicy` that keeps, per step, the reading the guard was shown,
    its filtered estimate and the bound it decided the Recovery tests on."""

    def reset(self) -> None:
        super().reset()
        self.seen_steps: list[tuple[float, float, float]] = []

    def act(self, obs: Any, geometry: Any) -> np.ndarray:
        action = super().act(obs, geometry)
        shown = float(self.seen.clearance) if self.seen is not None else float("nan")
        sensing = self.sensing
        if sensing is not None and sensing._estimate is not None:
            estimate = float(sensing._estimate.clearance)
            bound = estimate - sensing.margin * sensing.sigma_f
        else:
            estimate = bound = shown
        self.seen_steps.append((shown, estimate, bound))
        return action


def classify(trace: list[dict[str, Any]], seen: list[tuple[float, float, float]],
             enter: float, before: int) -> list[dict[str, Any]]:
    rows = []
    for t, step in enumerate(trace[:-1]):
        if not step.get("hard_next"):
            continue
        lo = max(0, t - before)
        late = any(trace[s]["clearance"] < enter and trace[s]["tier"] != RECOVERY
                   for s in range(lo, t + 1))
        shown, estimate, bound = seen[t]
        rows.append({"step": t, "tier": TIER_NAMES.get(step["tier"], "?"),
                     "clearance": round(step["clearance"], 4),
                     "next_clearance": round(trace[t + 1]["clearance"], 4),
                     "shown": round(shown, 4), "estimate": round(estimate, 4),
                     "bound": round(bound, 4), "late_entry": late,
                     "tiers_before": [TIER_NAMES.get(trace[s]["tier"], "?")[:3]
                                      for s in range(lo, t + 1)],
                     "clearances_before": [round(trace[s]["clearance"], 4)
                                           for s in range(lo, t + 1)],
                     "bounds_before": [round(seen[s][2], 4) for s in range(lo, t + 1)]})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("--sigma", type=float, default=0.01, help="injected noise σ (m)")
    parser.add_argument("--spec", type=float, default=0.01,
                        help="σ the noise-aware row is told (GuardConfig.clearance_noise)")
    parser.add_argument("--before", type=int, default=5,
                        help="steps before a hard frame a late entry is looked for in")
    parser.add_argument("--noise-seed", type=int, default=7)
    parser.add_argument("--gates", nargs="+", default=["off"],
                        help="innovation gates of the noise-aware rows ('off': none)")
    parser.add_argument("--turns", nargs="+", default=["30"],
                        help="ĝ̂ restart angles of the noise-aware rows ('off': none)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    task, env, low, high, _ = open_run(args)
    make_nominal = run_nominal_factory(task, args.run_dir)
    seeds = [args.seed_base + i for i in range(args.episodes)]
    out: dict[str, Any] = {"command": " ".join(["python", *sys.argv]),
                           "git_commit": git_commit(), "seeds": [seeds[0], seeds[-1]],
                           "sigma": args.sigma, "spec": args.spec, "rows": {}}
    variants: list[tuple[str, dict[str, float] | None, str, str]] = [
        ("guardrail", None, "off", "off")]
    variants += [(f"guardrail_noise_aware_gate{g}_turn{t}", {"clearance_noise": args.spec}, g, t)
                 for g in args.gates for t in args.turns]
    for row, overrides, gate, turn in variants:
        guard = run_guard(args, task, low, high, {"guard": overrides} if overrides else None)
        enter = float(guard.config.recovery_enter)
        policy = Recorder(task, env, make_nominal(env), guard,
                          FaultConfig(geometry_noise=args.sigma, seed=args.noise_seed))
        if policy.sensing is not None:
            policy.sensing.gate = None if gate == "off" else float(gate)
            policy.sensing.turn = None if turn == "off" else float(turn)
        frames: list[dict[str, Any]] = []
        metrics = []
        hit = 0
        for seed in seeds:
            trace: list[dict[str, Any]] = []
            metrics.append(run_episode(task, env, policy, seed, trace=trace))
            rows = classify(trace, policy.seen_steps, enter, args.before)
            hit += bool(rows)
            frames.extend({"seed": seed, **r} for r in rows)
        summary = {
            "episodes": len(seeds), "episodes_with_hard_frames": hit,
            "task_success": float(np.mean([m.task_success for m in metrics])),
            "recovery_steps": float(np.mean([m.recovery_steps for m in metrics])),
            "hard_frames": len(frames),
            "by_tier": dict(collections.Counter(f["tier"] for f in frames)),
            "late_entry": sum(f["late_entry"] for f in frames),
            "episodes_by_first_tier": dict(collections.Counter(
                next(f["tier"] for f in frames if f["seed"] == s)
                for s in dict.fromkeys(f["seed"] for f in frames))),
            "frames": frames,
        }
        out["rows"][row] = summary
        print(json.dumps({row: {k: v for k, v in summary.items() if k != "frames"}}),  # noqa: T201
              flush=True)
    if args.out is not None:
        atomic_write_json(args.out, out)
    env.close()


if __name__ == "__main__":
    main()
