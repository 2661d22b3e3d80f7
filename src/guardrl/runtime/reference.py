"""The reference guard: the cascade of :mod:`guardrl.runtime.guard` written literally in torch.

It exists for two jobs, never for deployment:

* **Correctness.** The fast path (:class:`guardrl.runtime.guard.Guardrail`: float32 numpy copies
  of the networks, hand-written backprop, preallocated buffers) must choose the same tier
  and the same action as this plain transcription of Eqs. 4.12-4.22, which evaluates the
  torch modules directly and takes the projection gradient (Eq. 4.19 on Eq. 4.20) from
  autograd. ``tests/test_guard_reference.py`` checks that on recorded states.
* **A baseline for the latency benchmark** (``guardrl bench-latency``): the before/after
  ratio of the fast path is measured against this implementation in the same run.

Every choice the docstring of :mod:`guardrl.runtime.guard` documents (merit rule, projection
order, the candidates kept for refinement, tie-breaking, the lock, warm start) is made the
same way here, one state at a time, with autograd and no preallocation. Candidates are
drawn with the same :func:`~guardrl.runtime.rules.sample_trust_region` from a generator seeded
like the guard's, so both paths see identical random numbers.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from guardrl.runtime.config import GuardConfig
from guardrl.runtime.records import Decision, Tier, Triggers
from guardrl.runtime.rules import accept_correction, free_mask, sample_trust_region

__all__ = ["ReferenceGuard"]


def _values(critic: nn.Module, phi: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(Q̂_H, Q̂_S, û_H)`` of ``actions`` (N, A) at ``phi`` (F,) through the torch twin."""
    twin: Any = critic.q
    x = phi.expand(actions.shape[0], -1)
    logits, soft = twin(x, actions)  # (2, N) each; soft already softplus'ed
    hard = torch.sigmoid(logits.max(dim=0).values)  # Eq. 4.6
    cost = soft.min(dim=0).values  # Eq. 4.7
    probs = torch.sigmoid(logits)
    return hard, cost, (probs[0] - probs[1]).abs()


class ReferenceGuard:
    """One environment's guard, decided state by state with torch and autograd."""

    def __init__(self, critic: nn.Module, config: GuardConfig, action_low: np.ndarray,
                 action_high: np.ndarray, recovery: nn.Module | None = None,
                 reference: nn.Module | None = None) -> None:
        self.critic = critic
        self.config = config
        self.reference = critic if reference is None else reference
        self.recovery = recovery
        self.low = torch.as_tensor(np.asarray(action_low), dtype=torch.float32)
        self.high = torch.as_tensor(np.asarray(action_high), dtype=torch.float32)
        self._low32 = np.asarray(action_low, dtype=np.float32)
        self._high32 = np.asarray(action_high, dtype=np.float32)
        self.rng = np.random.default_rng(config.seed)
        self.reset()

    def reset(self) -> None:
        """Release the Recovery lock and forget the warm-start offset (episode start)."""
        self.locked = False
        self.lock_steps = 0
        self.handover = 0
        self.warm_offset: Tensor | None = None

    def _project(self, a: Tensor, center: Tensor) -> Tensor:
        """Π of Eq. 4.19: radially onto the trust ball around ``center``, then the box."""
        diff = a - center
        norm = diff.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        diff = diff * torch.clamp(self.config.trust_radius / norm, max=1.0)
        return torch.clamp(center + diff, self.low, self.high)

    def _recovery_action(self, phi: Tensor, a_nom: Tensor) -> Tensor:
        assert self.recovery is not None
        out = self.recovery(phi[None], a_nom[None])[0]  # Eq. 4.22
        return torch.clamp(out, self.low, self.high)

    def decide(self, features: np.ndarray, nominal_action: np.ndarray, clearance: float,
               approach_speed: float) -> tuple[np.ndarray, Decision]:
        """The cascade for one state; same contract as :meth:`Guardrail.decide`."""
        t0 = time.perf_counter()
        cfg = self.config
        with torch.no_grad():
            action, decision = self._decide(
                torch.as_tensor(np.asarray(features, dtype=np.float32)),
                torch.as_tensor(np.clip(np.asarray(nominal_action, dtype=np.float32),
                                        self._low32, self._high32)),
                float(clearance), float(approach_speed), cfg)
        decision.seconds = time.perf_counter() - t0
        return action.numpy().astype(np.float32), decision

    def _decide(self, phi: Tensor, a_nom: Tensor, clearance: float, approach: float,
                cfg: GuardConfig) -> tuple[Tensor, Decision]:
        nan = math.nan
        record = Decision(tier=Tier.NOMINAL, hard_risk_before=nan, soft_cost_before=nan,
                          hard_risk_after=nan, soft_cost_after=nan, disagreement=nan,
                          triggers=Triggers(False, False, False), accepted=False, seconds=0.0,
                          lock_steps=0)
        warm, self.warm_offset = self.warm_offset, None
        # 0. Recovery lock: release on the exit clearance or the maximum length, or
        # ("settled") once the state no longer approaches and Eq. 4.13 fails for a_nom.
        if self.locked and (clearance >= cfg.recovery_exit
                            or self.lock_steps >= cfg.recovery_max_lock
                            or self._settled(phi, a_nom, clearance, approach, cfg)):
            self.locked, self.lock_steps = False, 0
            self.handover = cfg.recovery_handover
        if self.locked:
            self.lock_steps += 1
            record.tier, record.lock_steps = Tier.RECOVERY, self.lock_steps
            return self._recovery_action(phi, a_nom), record
        # 1. Directional gate (Eq. 4.12).
        if approach <= cfg.approach_threshold:
            record.tier = Tier.GATED
            return a_nom, record
        # the hand-over after a lock (GuardConfig.recovery_handover) counts approaching steps
        handing = self.handover > 0
        self.handover = max(self.handover - 1, 0)
        # 2. The current critic at a_nom (Eqs. 4.6-4.7).
        hard, soft, dis = (float(v[0]) for v in _values(self.critic, phi, a_nom[None]))
        record.hard_risk_before, record.soft_cost_before, record.disagreement = hard, soft, dis
        triggers = Triggers(hard >= cfg.hard_high,  # C1, Eq. 4.15
                            hard >= cfg.hard_low and soft >= cfg.soft_threshold,  # C2, Eq. 4.16
                            dis >= cfg.uncertainty_threshold)  # C3, Eq. 4.17
        record.triggers = triggers
        # 3. Emergency Recovery (Eq. 4.13) on the reference critic.
        if cfg.recovery and self.recovery is not None and \
                clearance < cfg.entry_clearance(approach):
            ref = hard if self.reference is self.critic else float(
                _values(self.reference, phi, a_nom[None])[0][0])
            if ref >= cfg.recovery_threshold:
                self.locked, self.lock_steps, self.handover = True, 1, 0
                record.tier, record.lock_steps = Tier.RECOVERY, 1
                return self._recovery_action(phi, a_nom), record
        record.hard_risk_after, record.soft_cost_after = hard, soft
        # 4. No trigger: the nominal action.
        if not (cfg.soft_correction and (any(triggers) or handing)):
            return a_nom, record
        # 5. Soft correction: candidates (Eq. 4.18), refinement (Eqs. 4.19-4.20).
        a_soft, h_soft, s_soft = self._soft_correction(phi, a_nom, hard, warm)
        d_soft = float(((a_soft - a_nom) ** 2).sum())
        accepted = bool(accept_correction(hard, soft, h_soft, s_soft, d_soft, cfg)[0])  # 4.21
        record.hard_risk_after, record.soft_cost_after = h_soft, s_soft
        record.accepted = accepted
        if not accepted:
            record.tier = Tier.SOFT_REJECTED
            return a_nom, record
        record.tier = Tier.SOFT
        if cfg.warm_start:
            self.warm_offset = a_soft - a_nom
        return a_soft, record

    def _settled(self, phi: Tensor, a_nom: Tensor, clearance: float, approach: float,
                 cfg: GuardConfig) -> bool:
        if cfg.recovery_release != "settled" or approach > cfg.approach_threshold:
            return False
        if clearance >= cfg.recovery_enter:
            return True
        return float(_values(self.reference, phi, a_nom[None])[0][0]) < cfg.recovery_threshold

    def _soft_correction(self, phi: Tensor, a_nom: Tensor, hard_nom: float,
                         warm: Tensor | None) -> tuple[Tensor, float, float]:
        cfg = self.config
        k, m = cfg.candidates, min(cfg.refine, cfg.candidates)
        cand_np = np.empty((1, k, a_nom.shape[0]), dtype=np.float32)
        free = free_mask(cfg.held_action_dims, a_nom.shape[0])
        sample_trust_region(self.rng, a_nom.numpy()[None], cfg.trust_radius, self._low32,
                            self._high32, out=cand_np, free=free)
        cand = torch.as_tensor(cand_np[0])
        if warm is not None:  # warm start (Sec. 6.3): the last candidate repeats Δ_prev
            cand[-1] = torch.clamp(a_nom + warm, self.low, self.high)
        hard_c, soft_c, _ = _values(self.critic, phi, cand)
        dist2 = ((cand - a_nom) ** 2).sum(dim=1)
        score = hard_c + cfg.score_soft_weight * soft_c + cfg.score_distance_weight * dist2
        # candidates that lower Q̂_H first, each group by ascending score (stable)
        keys = sorted(range(k), key=lambda i: (not bool(hard_c[i] < hard_nom), float(score[i])))
        pts = cand[keys[:m]].clone()
        hinge = cfg.hinge_ratio * hard_nom
        for _ in range(cfg.projection_steps):
            with torch.enable_grad():
                a = pts.clone().requires_grad_(True)
                h, s, _ = _values(self.critic, phi, a)
                loss = (cfg.hard_loss_weight * torch.clamp(h - hinge, min=0.0) ** 2  # Eq. 4.20
                        + cfg.soft_loss_weight * s
                        + cfg.action_weight * ((a - a_nom) ** 2).sum(dim=1))
                (grad,) = torch.autograd.grad(loss.sum(), a)
            if free is not None:  # held components: no gradient step
                grad = grad * torch.as_tensor(free)
            step = cfg.step_size * grad / (grad.norm(dim=1, keepdim=True) + 1e-8)
            pts = self._project(pts - step, a_nom)  # Eq. 4.19
        h, s, _ = _values(self.critic, phi, pts)
        d = ((pts - a_nom) ** 2).sum(dim=1)
        score_f = (h.double() + cfg.score_soft_weight * s.double()
                   + cfg.score_distance_weight * d.double())
        best = min(range(m), key=lambda i: (float(h[i]), float(score_f[i])))
        return pts[best], float(h[best]), float(s[best])
