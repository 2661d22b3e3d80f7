"""The tier funnel: which branch of the cascade acts, how often each trigger fires, what an
intervention changes, and how close to a wall each tier first acts (Sec. 4.5.1).

:func:`record_decisions` rolls a guarded nominal out and records, at every step, the tier and
triggers of the decision together with both critics' estimates at a_nom: the current (online)
critic's Q̂_H, Q̂_S that the triggers C1-C3 read (Eqs. 4.15-4.17) and the reference critic's
Q̂_H^ref, Q̂_S^ref that the emergency test reads (Eq. 4.13). :func:`tier_funnel` summarises a
recording; :func:`guardrl.training.calibration.calibrate_triggers` derives trigger thresholds
from one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from guardrl.nominal import propose
from guardrl.runtime.records import Tier, critic_evaluated
from guardrl.runtime.step import guarded_step
from guardrl.tasks.base import Task

COLUMNS = ("episode", "step", "tier", "lock_steps", "c1", "c2", "c3", "accepted", "clearance",
           "approach",
           "hard_risk", "soft_cost", "reference_hard_risk", "reference_soft_cost",
           "hard_risk_after", "action_change", "hard_next")
"""Per-decision fields of a recording (Q̂ values at a_nom; ``hard_risk_after`` is Q̂_H of
the executed correction for the soft tiers; ``action_change`` is ‖a_exec − a_nom‖)."""


def record_decisions(task: Task, env: Any, nominal: Any, guard: Any, seeds: Sequence[int],
                     progress: bool = False) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """Roll ``guard`` in front of ``nominal`` on one episode per seed; record every decision.

    Returns the columns of :data:`COLUMNS` (one row per step) and per-episode summaries
    (``seed``, ``task_success``, ``collisions``, ``steps``, ``soft_accepted``,
    ``recovery_steps``). Both critics are evaluated at a_nom on every step (one batched
    forward each), so gated and locked steps carry estimates too.
    """
    rows: dict[str, list[Any]] = {k: [] for k in COLUMNS}
    episodes: list[dict[str, Any]] = []
    for e, seed in enumerate(tqdm(list(seeds), desc=f"record {task.name}", disable=not progress)):
        obs, _ = task.reset(env, seed)
        guard.reset()
        geometry = task.geometry(env, obs)
        summary = {"seed": int(seed), "task_success": False, "collisions": 0, "steps": 0,
                   "soft_accepted": 0, "recovery_steps": 0}
        for t in range(task.max_episode_steps):
            features = task.features(geometry)
            proposal = np.asarray(propose(nominal, obs, geometry), dtype=np.float32)
            hard, soft, _ = (v[0] for v in guard.critic.evaluate_pairs(features[None],
                                                                        proposal[None]))
            ref_hard, ref_soft, _ = (v[0] for v in guard.reference.evaluate_pairs(
                features[None], proposal[None]))
            step = guarded_step(task, guard, geometry, proposal, features)
            d = step.decision
            obs, _, terminated, truncated, info = env.step(step.action)
            geometry = task.geometry(env, obs, step.action)
            hit = bool(task.hard(geometry))
            values = (e, t, int(d.tier), d.lock_steps, d.triggers.c1, d.triggers.c2, d.triggers.c3,
                      d.accepted, step.clearance, float(step.approach), float(hard),
                      float(soft), float(ref_hard), float(ref_soft), d.hard_risk_after,
                      float(np.linalg.norm(step.action - proposal)), hit)
            for key, value in zip(COLUMNS, values, strict=True):
                rows[key].append(value)
            summary["collisions"] += int(hit)
            summary["soft_accepted"] += int(d.tier == Tier.SOFT)
            summary["recovery_steps"] += int(d.tier == Tier.RECOVERY)
            summary["steps"] += 1
            summary["task_success"] = summary["task_success"] or bool(task.is_success(info))
            if terminated or truncated:
                break
        episodes.append(summary)
    return {k: np.asarray(v) for k, v in rows.items()}, episodes


def _mean(values: np.ndarray) -> float | None:
    return float(np.mean(values)) if values.size else None


def first_interventions(records: dict[str, np.ndarray], tier: Tier,
                        release: float) -> np.ndarray:
    """Clearance at the first step of ``tier`` in each *approach*: a run of steps inside
    ``release`` clearance, which ends when the clearance rises above it again."""
    out = []
    seen = False
    prev_episode = -1
    for ep, clr, k in zip(records["episode"], records["clearance"], records["tier"],
                          strict=True):
        if ep != prev_episode or clr > release:
            seen, prev_episode = False, ep
        if k == int(tier) and not seen:
            out.append(clr)
            seen = True
    return np.asarray(out, dtype=np.float64)


def tier_funnel(records: dict[str, np.ndarray], release: float) -> dict[str, Any]:
    """The funnel of a recording: share of decisions per tier; C1/C2/C3 firing rates over the
    decisions that evaluated the critic (not gated, not locked); the accepted share of soft
    corrections; per tier the mean Q̂_H drop and mean ‖a_exec − a_nom‖; and the clearance at
    the first soft correction and the first Recovery entry of each approach (an approach
    ends when the clearance rises above ``release``)."""
    tier = records["tier"]
    n = int(tier.size)
    evaluated = critic_evaluated(tier, records["lock_steps"])
    triggered = (tier == int(Tier.SOFT)) | (tier == int(Tier.SOFT_REJECTED))
    per_tier: dict[str, Any] = {}
    for t in Tier:
        mask = tier == int(t)
        if not mask.any():
            continue
        drop = records["hard_risk"][mask] - records["hard_risk_after"][mask]
        per_tier[t.label] = {
            "share": float(mask.mean()),
            "count": int(mask.sum()),
            "mean_hard_risk_drop": _mean(drop[np.isfinite(drop)]),
            "mean_action_change": _mean(records["action_change"][mask]),
        }
    first_soft = first_interventions(records, Tier.SOFT, release)
    first_rec = first_interventions(records, Tier.RECOVERY, release)
    return {
        "decisions": n,
        "tiers": per_tier,
        "trigger_rates": {c: float(records[c][evaluated].mean()) if evaluated.any() else 0.0
                          for c in ("c1", "c2", "c3")},
        "accepted_share": float(records["accepted"][triggered].mean()) if triggered.any()
        else None,
        "clearance_first_soft": {"mean": _mean(first_soft), "count": int(first_soft.size)},
        "clearance_first_recovery": {"mean": _mean(first_rec), "count": int(first_rec.size)},
    }
