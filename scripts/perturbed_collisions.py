"""Where the hard frames of the velocity-perturbation stress test come from, per guard row.

Runs rows of ``guardrl evaluate --protocol perturbed --perturb`` (the same pushes: schedule
seed 0, the same episode seeds) with per-step traces, and classifies every hard frame by
what led into it:

* ``forced``: the action into it was one of the five forced pushes;
* ``window``: within the 10-step survival window after a push (counted by the metric);
* ``later``: outside both.

and, for the non-forced ones, by the tier of the action that led into the hard frame, by
whether a Recovery lock had ended within the previous ``--after`` steps (a release to a
guard tier; a push that interrupts a lock is not one), and by how hard that action braked:
its component along ĝ (away from the nearest wall) as a share of the most the action box
allows (1: the box corner that points most directly away). Seeds default to the selection
pool::

    python scripts/perturbed_collisions.py pointmaze-medium \\
        runs/sweeps/medium-30k/pointmaze-medium/default-30000 100 --training-seed 0 \\
        --methods guardrail guardrail_exit_release_handover

Each hard frame also gets ``since_switch``: the steps since the guard's imminent-obstacle
view (``GuardConfig.obstacle_lookahead``) last read another wall than the nearest in that
episode (None: never before it). ``--deploy JSON`` overrides every row's guard config
(e.g. the candidate generator's ``seed``, to see how much a row's rate moves with the
random stream alone).
``--clean`` runs the same rows without pushes (task time, Recovery steps). ``--release-clearance
X``, an experiment outside the guard, lets the settled release (``recovery_release =
"settled"``) end a lock only at a clearance of at least X (it patches
:meth:`Guardrail._settled` in this process).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from typing import Any

import numpy as np
from _run import add_run_arguments, open_run

from guardrl.evaluation.perturb import FORCED_TIER, PerturbationConfig, PerturbedPolicy
from guardrl.evaluation.rollout import run_episode
from guardrl.experiments.artifacts import method_policy
from guardrl.nominal.load import run_nominal_factory
from guardrl.runtime.records import Tier
from guardrl.runtime.step import corner_of, imminent_view, lookahead_of
from guardrl.tasks.base import away_in_action_space

RECOVERY = int(Tier.RECOVERY)
NOT_A_RELEASE = (RECOVERY, FORCED_TIER)
TIER_NAMES = {int(t): t.label for t in Tier} | {FORCED_TIER: "forced"}


def classify(trace: list[dict[str, Any]], schedule: list[int], cfg: PerturbationConfig,
             after: int) -> list[dict[str, Any]]:
    """One row per hard frame of an episode's trace: the step of the action into it, its
    phase (forced / window / later), the tier of that action and the steps since the last
    Recovery release (None: none within ``after``)."""
    rows = []
    for t, step in enumerate(trace[:-1]):
        if not step.get("hard_next"):
            continue
        phase = "later"
        for s in schedule:
            if s <= t < s + cfg.forced_steps:
                phase = "forced"
            elif s + cfg.forced_steps <= t < s + cfg.forced_steps + cfg.survival_window \
                    and phase != "forced":
                phase = "window"
        since = None
        for back in range(1, after + 1):
            if t - back < 0:
                break
            if trace[t - back]["tier"] == RECOVERY and \
                    trace[t - back + 1]["tier"] not in NOT_A_RELEASE:
                since = back
                break
        rows.append({"step": t, "phase": phase, "tier": TIER_NAMES.get(step["tier"], "?"),
                     "clearance": round(step["clearance"], 3), "since_release": since,
                     "braking": round(step["braking"], 3),
                     "approach_speed": round(step["approach_speed"], 3)})
    return rows


class Recorder:
    """Passes a policy through and keeps, per step, the executed action's share of the
    strongest braking the box allows, the state's v_app (read by :func:`classify`) and
    whether the guard's imminent-obstacle view read another wall than the nearest
    (``lookahead`` τ and ``corner``, :func:`guardrl.runtime.step.imminent_view`)."""

    def __init__(self, policy: PerturbedPolicy, low: np.ndarray, high: np.ndarray,
                 lookahead: float = 0.0, corner: float = 0.0) -> None:
        self.policy, self.low, self.high = policy, low, high
        self.lookahead, self.corner = lookahead, corner
        self.steps: list[tuple[float, float]] = []
        self.switched: list[int] = []
        """Steps of the current episode at which the view read the wall ahead."""

    @property
    def last_tier(self) -> int:
        return self.policy.last_tier

    @property
    def counters(self) -> dict[str, int]:
        return self.policy.counters

    def reset(self) -> None:
        self.steps = []
        self.switched = []
        self.policy.reset()

    def act(self, obs: Any, geometry: Any) -> np.ndarray:
        if imminent_view(geometry, self.lookahead, self.corner) is not geometry:
            self.switched.append(len(self.steps))
        action = self.policy.act(obs, geometry)
        away = away_in_action_space(geometry.away, action.shape[0])
        best = float(np.where(away > 0, self.high, self.low) @ away)  # the box's max a·ĝ
        share = float(action @ away) / best if best > 0 else 0.0
        self.steps.append((share, float(geometry.approach_speed)))
        return action


def patch_settled(clearance: float) -> None:
    """Make the settled release of :class:`Guardrail` also need ``d_obs >= clearance``."""
    from guardrl.runtime.guard import Guardrail

    settled = Guardrail._settled

    def at_clearance(self: Guardrail, n: int, lock: Any, clr: list[float],
                     app: list[float]) -> set[int]:
        return {i for i in settled(self, n, lock, clr, app) if clr[i] >= clearance}

    Guardrail._settled = at_clearance  # type: ignore[method-assign]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser)
    parser.add_argument("--methods", nargs="+", default=["guardrail"])
    parser.add_argument("--after", type=int, default=10,
                        help="a release this many steps or fewer before counts")
    parser.add_argument("--clean", action="store_true", help="no pushes")
    parser.add_argument("--deploy", default="{}",
                        help="JSON deploy overrides of every row's guard, e.g. its candidate "
                             "seed '{\"guard\": {\"seed\": 1}}'")
    parser.add_argument("--release-clearance", type=float, default=None,
                        help="the settled release needs at least this clearance")
    args = parser.parse_args()
    if args.release_clearance is not None:
        patch_settled(args.release_clearance)
    task, env, low, high, _nominal = open_run(args)
    make_nominal = run_nominal_factory(task, args.run_dir)
    cfg = PerturbationConfig(perturbations=0) if args.clean else PerturbationConfig()
    seeds = [args.seed_base + i for i in range(args.episodes)]
    out: dict[str, Any] = {"command": " ".join(["python", *sys.argv]),
                           "seeds": [seeds[0], seeds[-1]], "clean": args.clean,
                           "release_clearance": args.release_clearance,
                           "deploy": json.loads(args.deploy), "rows": {}}
    for method in args.methods:
        inner = method_policy(task, env, method, args.run_dir, args.training_seed, make_nominal,
                              json.loads(args.deploy))
        policy = PerturbedPolicy(task, env, inner, cfg, seed=0)
        guard = getattr(inner, "guard", None)
        recorder = Recorder(policy, low, high, lookahead_of(task, guard), corner_of(task, guard))
        frames: list[dict[str, Any]] = []
        episodes_hit = 0
        metrics = []
        for seed in seeds:
            trace: list[dict[str, Any]] = []
            metrics.append(run_episode(task, env, recorder, seed, trace=trace))
            for step, (share, v_app) in zip(trace, recorder.steps, strict=False):
                step["braking"], step["approach_speed"] = share, v_app
            rows = classify(trace, policy.schedule, cfg, args.after)
            for r in rows:  # steps since the imminent-obstacle view last read another wall
                before = [t for t in recorder.switched if t <= r["step"]]
                r["since_switch"] = r["step"] - before[-1] if before else None
            episodes_hit += bool(rows)
            frames.extend({"seed": seed, **r} for r in rows)
        free = [f for f in frames if f["phase"] != "forced"]
        braking = [f["braking"] for f in free if f["tier"] == "recovery"]
        summary = {
            "episodes": len(seeds), "episodes_with_hard_frames": episodes_hit,
            "task_success": float(np.mean([m.task_success for m in metrics])),
            "mean_steps": float(np.mean([m.steps for m in metrics])),
            "recovery_steps": float(np.mean([m.recovery_steps for m in metrics])),
            "hard_frames": len(frames),
            "by_phase": dict(collections.Counter(f["phase"] for f in frames)),
            "unforced_by_tier": dict(collections.Counter(f["tier"] for f in free)),
            "unforced_after_release": sum(f["since_release"] is not None for f in free),
            "recovery_braking_median": round(float(np.median(braking)), 3) if braking else None,
            "survival_10": round(policy.survival(), 4),
            "frames": frames,
        }
        out["rows"][method] = summary
        print(json.dumps({method: {k: v for k, v in summary.items() if k != "frames"}}),  # noqa: T201
              flush=True)
    print(json.dumps(out))  # noqa: T201
    env.close()


if __name__ == "__main__":
    main()
