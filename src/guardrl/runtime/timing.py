"""Wall time of :meth:`Guardrail.decide` per tier (the latency benchmark's inner loop)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from guardrl.errors import InvalidInputError
from guardrl.runtime.guard import Guardrail

if TYPE_CHECKING:  # torch is imported only to read weights from modules (cold-start cost)
    pass


def time_decisions(
    guard: Guardrail,
    features: np.ndarray,
    nominal: np.ndarray,
    clearance: np.ndarray,
    approach: np.ndarray,
    reset_each: bool = False,
) -> dict[str, dict[str, float]]:
    """Run :meth:`Guardrail.decide` on N states in order and summarise its wall time.

    Returns ``{tier label or "all": {"count", "median_us", "p99_us", "mean_us"}}`` for the
    tiers that occurred. ``reset_each`` releases the Recovery lock before every state.
    """
    feats = np.asarray(features)
    n = feats.shape[0] if feats.ndim == 2 else 0
    if n == 0:
        raise InvalidInputError(f"features: expected shape (N, F) with N >= 1, got {feats.shape}")
    nom = np.asarray(nominal)
    clr = np.asarray(clearance)
    app = np.asarray(approach)
    for name, arr, shape in (
        ("nominal", nom, (n, guard.action_dim)),
        ("clearance", clr, (n,)),
        ("approach", app, (n,)),
    ):
        if arr.shape != shape:
            raise InvalidInputError(f"{name}: expected shape {shape}, got {arr.shape}")
    by_tier: dict[str, list[float]] = {}
    every: list[float] = []
    for i in range(n):
        if reset_each:
            guard.reset()
        _, d = guard.decide(feats[i], nom[i], float(clr[i]), float(app[i]))
        by_tier.setdefault(d.tier.label, []).append(d.seconds)
        every.append(d.seconds)
    out: dict[str, dict[str, float]] = {}
    for label, secs in [*by_tier.items(), ("all", every)]:
        us = np.asarray(secs) * 1e6
        out[label] = {
            "count": float(us.size),
            "median_us": float(np.median(us)),
            "p99_us": float(np.percentile(us, 99)),
            "mean_us": float(np.mean(us)),
        }
    return out
