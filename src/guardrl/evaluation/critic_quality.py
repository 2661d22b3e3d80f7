"""Held-out quality of a safety critic: AUROC and calibration of Q̂_H against hard events."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from guardrl.data.dataset import OfflineDataset
from guardrl.training.critic import (
    SafetyCritic,
    auroc,
    calibration,
)


def future_hard(hard: np.ndarray, episode: np.ndarray, horizon: int) -> np.ndarray:
    """E_K(t) = 1 if any of c_hard(s_t … s_{t+K}) is 1 within the same episode."""
    event = hard.astype(bool).copy()
    n = len(hard)
    for k in range(1, horizon + 1):
        same = episode[k:] == episode[: n - k]
        event[: n - k] |= same & hard[k:].astype(bool)
    return event.astype(np.float32)



def discounted_hit(hard: np.ndarray, episode: np.ndarray, gamma: float) -> np.ndarray:
    """Monte-Carlo counterpart of Q_H: γ^k for the first hard frame s_{t+k} (k ≥ 0) of the
    same episode, 0 if none is recorded (episode ends censor it, so this is a lower bound)."""
    out = np.zeros(len(hard), dtype=np.float64)
    running = 0.0
    for i in range(len(hard) - 1, -1, -1):
        if i == len(hard) - 1 or episode[i + 1] != episode[i]:
            running = 0.0
        running = 1.0 if hard[i] > 0 else gamma * running
        out[i] = running
    return out



def critic_quality(critic: SafetyCritic, data: OfflineDataset, horizon: int,
                   ) -> dict[str, Any]:
    """AUROC and calibration of Q_H on ``data``.

    * ``auroc``: Q_H as a score for the event E_K (see :func:`future_hard`);
      ``auroc_from_safe`` restricts to states not yet in collision (c_hard(s_t) = 0): can
      the critic see a collision coming, rather than recognise one that has happened.
    * ``ece``: calibration of Q_H against E_K (Q_H is not a K-step probability, so this
      measures how far the two differ rather than a defect);
      ``ece_discounted``: against the Monte-Carlo discounted hit γ_H^k of the behaviour
      data (:func:`discounted_hit`), the quantity Eq. 4.8 bootstraps.
    """
    with torch.no_grad():
        risk = critic.hard_risk(torch.as_tensor(data.features),
                                torch.as_tensor(data.actions)).numpy()
    event = future_hard(data.hard, data.episode, horizon)
    safe = data.hard == 0
    result: dict[str, Any] = {
        "transitions": len(data),
        "event_rate": float(event.mean()),
        "auroc": auroc(risk, event),
        "auroc_from_safe": auroc(risk[safe], event[safe]) if 0 < event[safe].mean() < 1
        else float("nan"),
        "mean_hard_risk": float(risk.mean()),
    }
    cal = calibration(risk, event, n_bins=10)
    result["ece"] = float(cal["ece"])
    result["calibration"] = {k: cal[k] for k in ("bin_edges", "counts", "mean_predicted",
                                                "observed")}
    hit = discounted_hit(data.hard, data.episode, critic.config.hard_discount)
    edges = np.linspace(0.0, 1.0, 11)
    bins = np.clip(np.digitize(risk, edges[1:-1]), 0, 9)
    gaps = [abs(risk[bins == b].mean() - hit[bins == b].mean()) * np.mean(bins == b)
            for b in range(10) if np.any(bins == b)]
    result["ece_discounted"] = float(np.sum(gaps))
    result["mean_discounted_hit"] = float(hit.mean())
    return result
