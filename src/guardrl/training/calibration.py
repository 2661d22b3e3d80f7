"""Trigger calibration: the soft-correction thresholds on the online critic's own scale.

The triggers C1 and C2 (Eqs. 4.15-4.16) compare the *online* critic's Q̂_H and Q̂_S with
absolute thresholds (θ_H^high, θ_H^low, θ_S; Table B.3). Policy-consistent targets
(Sec. 4.5) bootstrap through the guard itself, and a guard whose Recovery rescues every
approach teaches its critic that hits happen only in the last few steps before contact: the
online Q̂_H is compressed (on the PointMaze Medium guard its 95th percentile at a_nom is 0.11)
and the thresholds are never reached, so the preventive tier never acts and every
intervention falls to Recovery (``docs/preventive-tier.md`` has the measurements). The
offline reference critic, trained on mixed-behaviour data, keeps the scale the thresholds
were written for.

:func:`calibrate_triggers` moves each threshold θ to the online critic's scale by matching
firing rates: θ' is the level the online estimate exceeds on the same share of decisions
as the reference estimate exceeds θ,

    θ' = F_online⁻¹(F_ref(θ)),

over the decisions of a guarded rollout that evaluated the critic. It needs only
selection-pool rollouts of the trained guard, never evaluation episodes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from guardrl.errors import ConfigError
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.records import critic_evaluated

SCALE_MATCHED_REFINEMENT = {"soft_loss_weight": 0.0, "action_weight": 0.0}
"""λ_S = λ_a = 0 in the refinement loss (Eq. 4.20) of a calibrated guard. On a compressed
critic the hinge λ_H·max(0, Q̂_H(a) − κ·Q̂_H(a_nom))² is of order 10⁻³ while λ_S·Q̂_S is of order
0.5, so the projected gradient follows the soft cost and the proximity term rather than the
hard risk; the trust region δ still bounds the correction."""


def quantile_threshold(reference: np.ndarray, online: np.ndarray, threshold: float) -> float:
    """θ' with ``mean(online >= θ') ≈ mean(reference >= threshold)`` (a quantile map).

    When the reference never reaches ``threshold`` the online critic must not either: θ' is
    then the online maximum nudged up (the trigger stays silent on this data)."""
    ref = np.asarray(reference, dtype=np.float64)
    onl = np.asarray(online, dtype=np.float64)
    if ref.size == 0 or onl.size == 0:
        raise ConfigError("quantile_threshold: needs at least one decision of each critic")
    share = float(np.mean(ref >= threshold))
    if share <= 0.0:
        return float(np.nextafter(onl.max(), np.inf))
    return float(np.quantile(onl, 1.0 - share, method="higher"))


def calibrate_triggers(records: dict[str, np.ndarray], config: GuardConfig) -> dict[str, Any]:
    """Thresholds θ_H^high, θ_H^low and θ_S of ``config`` mapped to the online critic's scale.

    ``records`` is a recording of :func:`guardrl.evaluation.tiers.record_decisions`; its
    decisions that evaluated the critic (not gated, not inside a Recovery lock) are used.
    Returns ``{"guard": {field: value}, "shares": {field: share}, "decisions": n}`` where
    ``guard`` holds the calibrated thresholds and :data:`SCALE_MATCHED_REFINEMENT`.
    """
    evaluated = critic_evaluated(records["tier"], records["lock_steps"])
    if not evaluated.any():
        raise ConfigError("calibrate_triggers: no decision evaluated the critic (all gated)")
    pairs = {
        "hard_high": ("reference_hard_risk", "hard_risk"),
        "hard_low": ("reference_hard_risk", "hard_risk"),
        "soft_threshold": ("reference_soft_cost", "soft_cost"),
    }
    guard: dict[str, Any] = {}
    shares: dict[str, float] = {}
    for name, (ref_key, online_key) in pairs.items():
        theta = float(getattr(config, name))
        ref, onl = records[ref_key][evaluated], records[online_key][evaluated]
        guard[name] = quantile_threshold(ref, onl, theta)
        shares[name] = float(np.mean(ref >= theta))
    guard["hard_high"] = float(np.clip(guard["hard_high"], 0.0, 1.0))
    guard["hard_low"] = float(np.clip(min(guard["hard_low"], guard["hard_high"]), 0.0, 1.0))
    guard["soft_threshold"] = max(0.0, guard["soft_threshold"])
    guard.update(SCALE_MATCHED_REFINEMENT)
    return {"guard": guard, "shares": shares, "decisions": int(evaluated.sum())}
