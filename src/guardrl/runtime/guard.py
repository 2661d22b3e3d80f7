"""The runtime safety guardrail: a cascade of gate, triggers, soft correction and Recovery.

This module implements thesis Sec. 4.5.1-4.5.2 (Eqs. 4.12-4.22). For one state with safety
features ``phi``, nominal action ``a_nom``, obstacle clearance ``d_obs`` and approach speed
``v_app`` the guard decides, in this order:

0. **Recovery lock** (hysteresis). While a lock started by an emergency is active, the
   Recovery Actor keeps acting until the clearance reaches ``recovery_exit`` or the lock has
   lasted ``recovery_max_lock`` steps (with ``recovery_release="settled"`` also once the
   state no longer approaches and the emergency test fails for ``a_nom``); then the lock is
   released and the normal flow below runs in the same step.
1. **Directional gate** (Eq. 4.12): ``v_app <= v_thre`` executes ``a_nom`` without
   evaluating the critic (tier ``gated``).
2. **Critic evaluation** of ``Q̂_H`` (Eq. 4.6), ``Q̂_S`` (Eq. 4.7) and ``û_H`` at ``a_nom``.
3. **Emergency Recovery** (Eq. 4.13): ``Q̂_H^ref(phi, a_nom) >= θ_rec`` and
   ``d_obs < δ_enter`` execute ``a_rec`` (Eq. 4.22) and start a lock (tier ``recovery``).
4. **Trigger** (Eqs. 4.14-4.17): C1 ``Q̂_H >= θ_H^high``, C2 ``Q̂_H >= θ_H^low`` and
   ``Q̂_S >= θ_S``, C3 ``û_H >= θ_u``; none executes ``a_nom`` (tier ``nominal``).
5. **Soft correction**: K candidates in the trust region, scored by Eq. 4.18, the best
   ``n_refine`` refined by projected normalised gradient descent (Eq. 4.19) on Eq. 4.20.
6. **Acceptance** (Eq. 4.21) plus a merit rule; the correction is executed (tier ``soft``)
   or discarded (tier ``soft_rejected``).

The decision runs on float32 numpy copies of the critic and Recovery weights
(:class:`NumpyTwinCritic`, :class:`NumpyRecovery`); torch is only used to *read* weights when
a guard is built or refreshed, never inside :meth:`Guardrail.decide`. The twin forward pass
and the soft-correction numerics (scoring, refinement, final pick) are compiled with numba
(:mod:`guardrl.runtime.kernels`), with BLAS for the matrix products; everything works in
preallocated buffers. :mod:`guardrl.runtime.reference` is the same cascade written literally
in torch with autograd, against which the tests check this one. One cascade
(:meth:`Guardrail.decide_batch`) serves single environments, vectorised environments with
a :class:`RecoveryLock`, and the policy-consistent Bellman targets of online learning.

Design choices where the thesis is silent (all documented again where they apply):

* ``hinge_ratio`` κ = 0.9 is the thesis's robot-arm value; the PointMaze table omits κ.
* When no candidate lowers ``Q̂_H`` below ``Q̂_H(a_nom)``, the refinement still starts from
  the ``n_refine`` best-scoring candidates: gradient steps may find a descent the random
  candidates missed, and the acceptance test rejects the result if they do not.
* The projection ``Π`` first projects radially onto the trust ball around ``a_nom`` and then
  clips to the action box. Because ``a_nom`` lies in the box, clipping moves every
  coordinate towards ``a_nom`` and so never leaves the ball: the result is in both sets.
* ``a_soft`` is the refined point with the lowest ``Q̂_H``, ties broken by the Eq. 4.18
  score, which maximises the feasibility margin that the acceptance test checks.
* Merit rule: ``Δ_M = [Q̂_S(a_nom) - Q̂_S(a_soft)] - β_M ||a_soft - a_nom||²``; a correction
  whose hard improvement is only marginal (``ε_F <= Δ_F < ε_M``) must also have
  ``Δ_M >= 0``.
* After a lock is released because it reached ``recovery_max_lock``, the normal flow may
  start a new lock in the same step if the emergency condition still holds.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from guardrl.errors import ConfigError, InvalidInputError
from guardrl.io import check_finite
from guardrl.runtime.config import BOX_TOLERANCE, PATHS, GuardConfig, forced_config
from guardrl.runtime.networks import NumpyRecovery, NumpyTwinCritic
from guardrl.runtime.records import Decision, RecoveryLock, Tier, Triggers
from guardrl.runtime.rules import accept_correction, free_mask, sample_trust_region

if TYPE_CHECKING:  # torch is imported only to read weights from modules (cold-start cost)
    from torch import nn

_F32 = np.float32


_SOFT_CHUNK = 16
"""States whose soft corrections are computed together (bounds the candidate buffers)."""


_HB, _SB, _HA, _SA, _DIS = range(5)


def _check_vector(name: str, array: np.ndarray, size: int) -> None:
    """:func:`guardrl.io.check_finite` for a (size,) vector, with a cheap common case."""
    if (
        array.shape == (size,)
        and array.dtype.kind in "fiu"
        and math.isfinite(float(np.add.reduce(array, dtype=np.float64)))
    ):
        return
    check_finite(name, array, (size,))  # raises with the details (or passes on overflow)


def _scalar(name: str, value: object) -> float:
    if isinstance(value, float | int | np.floating | np.integer) and not isinstance(value, bool):
        v = float(value)
    else:
        arr = np.asarray(value)
        if arr.shape != () or not np.issubdtype(arr.dtype, np.number):
            raise InvalidInputError(
                f"{name}: expected a finite scalar, got {type(value).__name__} of shape "
                f"{arr.shape} and dtype {arr.dtype}"
            )
        v = float(arr)
    if not math.isfinite(v):
        raise InvalidInputError(f"{name}: expected a finite scalar, got {v}")
    return v


class Guardrail:
    """The runtime guard: one cascade for single states and batches (Sec. 4.5.1-4.5.2).

    ``critic`` is the current :class:`~guardrl.training.critic.SafetyCritic` (or a
    :class:`NumpyTwinCritic`); ``reference`` the critic whose ``Q̂_H`` decides emergency
    Recovery (Eq. 4.13), by default the current critic itself; ``recovery`` the Recovery
    Actor, required when ``config.recovery`` is True. All are copied to numpy; call
    :meth:`refresh` after updating them. ``max_batch`` sizes the preallocated buffers (they
    grow if a bigger batch comes). A guard is not thread-safe.
    """

    def __init__(
        self,
        critic: nn.Module | NumpyTwinCritic,
        config: GuardConfig,
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
        recovery: nn.Module | NumpyRecovery | None = None,
        reference: nn.Module | NumpyTwinCritic | None = None,
        max_batch: int = 256,
        warm: bool = True,
    ) -> None:
        self.config = config
        cfg = self.config
        if not isinstance(cfg, GuardConfig):
            raise ConfigError(f"Guardrail: expected a GuardConfig, got {type(cfg).__name__}")
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ConfigError(f"Guardrail.max_batch must be an integer >= 1, got {max_batch!r}")
        capacity = max(max_batch, _SOFT_CHUNK * cfg.candidates)
        self._critic_src: nn.Module | None = None
        self.critic = self._twin(critic, capacity)
        if not isinstance(critic, NumpyTwinCritic):
            self._critic_src = critic
        self._reference_src: nn.Module | None = None
        self._reference_tied = reference is None or reference is critic
        if self._reference_tied:
            self.reference = self.critic
        else:
            assert reference is not None
            self.reference = self._twin(reference, max_batch)
            if not isinstance(reference, NumpyTwinCritic):
                self._reference_src = reference
            self._check_same_dims(self.reference, "reference")
        f, a = self.critic.feature_dim, self.critic.action_dim
        self.feature_dim = f
        """Size F of the feature vector phi."""
        self.action_dim = a
        """Size A of the action."""
        low = np.asarray(action_low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_high, dtype=np.float64).reshape(-1)
        check_finite("action_low", low, (a,))
        check_finite("action_high", high, (a,))
        if np.any(low > high):
            raise InvalidInputError(
                f"action box: expected action_low <= action_high, got {low} and {high}"
            )
        self.action_low = low
        """Lower corner of the action box (float64)."""
        self.action_high = high
        """Upper corner of the action box (float64)."""
        self._low32 = low.astype(_F32)
        self._high32 = high.astype(_F32)
        self._box_low = low - BOX_TOLERANCE
        self._box_high = high + BOX_TOLERANCE
        self._recovery_src: nn.Module | None = None
        self.recovery: NumpyRecovery | None = None
        if recovery is not None:
            self._set_recovery(recovery, max_batch)
        elif cfg.recovery:
            raise ConfigError(
                "GuardConfig.recovery is True but no recovery actor was given; pass "
                "recovery=... or use config.variant('soft_only')"
            )
        self.lock = RecoveryLock(1)
        """Hysteresis state of :meth:`decide` (one environment)."""
        self.rng = np.random.default_rng(cfg.seed)
        """The guard's own generator for soft-correction candidates."""
        self._alloc(max_batch)
        k = cfg.candidates
        self._cand = np.empty((_SOFT_CHUNK, k, a), dtype=_F32)
        self._cdiff = np.empty((_SOFT_CHUNK, k, a), dtype=_F32)
        self._score = np.empty((_SOFT_CHUNK, k), dtype=_F32)
        self._rad = np.empty((_SOFT_CHUNK, k), dtype=_F32)
        self._last_n = 0
        self._reasons: list[str] | None = None
        self._free: tuple[tuple[int, ...], np.ndarray | None] = ((), None)
        self._free_mask(cfg.held_action_dims)  # a held index outside the action says so here
        self.warm_up_seconds = self.warm_up() if warm else 0.0
        """Wall time of the warm-up at construction (0 with ``warm=False``)."""

    # -- construction helpers ----------------------------------------------------------
    @staticmethod
    def _twin(source: nn.Module | NumpyTwinCritic, capacity: int) -> NumpyTwinCritic:
        if isinstance(source, NumpyTwinCritic):
            return source
        return NumpyTwinCritic.from_critic(source, capacity=capacity)

    def _check_same_dims(self, other: NumpyTwinCritic, what: str) -> None:
        mine = (self.critic.feature_dim, self.critic.action_dim)
        got = (other.feature_dim, other.action_dim)
        if got != mine:
            raise InvalidInputError(
                f"{what}: expected (feature_dim, action_dim) = {mine}, got {got}"
            )

    def _set_recovery(self, recovery: nn.Module | NumpyRecovery, capacity: int) -> None:
        if isinstance(recovery, NumpyRecovery):
            rec = recovery
            self._recovery_src = None
        else:
            rec = NumpyRecovery.from_module(recovery, capacity=capacity)
            self._recovery_src = recovery
        want = (self.feature_dim, self.action_dim)
        got = (rec.feature_dim, rec.action_dim)
        if got != want:
            raise InvalidInputError(
                f"recovery: expected (input, output) sizes {want}, got {got}"
            )
        self.recovery = rec

    def _alloc(self, capacity: int) -> None:
        f, a = self.feature_dim, self.action_dim
        self._cap = capacity
        self._phi = np.empty((capacity, f), dtype=_F32)
        self._nom = np.empty((capacity, a), dtype=_F32)
        self._clr = np.empty(capacity, dtype=np.float64)
        self._app = np.empty(capacity, dtype=np.float64)
        self._act = np.empty((capacity, a), dtype=_F32)
        self._tier = np.empty(capacity, dtype=np.int64)
        self._recf = np.empty((capacity, 5), dtype=np.float64)
        self._trig = np.empty((capacity, 3), dtype=bool)
        self._acc = np.empty(capacity, dtype=bool)
        self._lsteps = np.empty(capacity, dtype=np.int64)
        self._rec_out = np.empty((capacity, a), dtype=_F32)

    def sources(self) -> dict[str, nn.Module | None]:
        """The torch modules this guard copied (``critic``, ``reference``, ``recovery``);
        None where it was built from numpy copies. The reference is the critic when tied."""
        return {"critic": self._critic_src,
                "reference": self._critic_src if self._reference_tied else self._reference_src,
                "recovery": self._recovery_src}

    def warm_up(self) -> float:
        """Run every compiled path once on synthetic inputs; returns the seconds it took.

        The first call of each numba kernel in a process loads it from its cache (hundreds
        of ms), so without this the first real decision of each tier would stall. The guard
        decides, on a synthetic state, :data:`_WARM_REPEATS` times down every branch
        (gated, critic at a_nom, soft correction, emergency Recovery, the settled release, a
        batch of two); its generator, lock and config are restored afterwards, so warming
        changes no later decision. The constructor calls it unless ``warm=False``.
        """
        t0 = time.perf_counter()
        cfg, rng_state = self.config, self.rng.bit_generator.state
        saved_lock = (self.lock.active.copy(), self.lock.steps.copy(), self.lock.warm.copy(),
                      None if self.lock.offset is None else self.lock.offset.copy(),
                      self.lock.handover.copy())
        phi = np.zeros(self.feature_dim, dtype=_F32)
        nom = np.clip((self.action_low + self.action_high) / 2, self.action_low,
                      self.action_high).astype(_F32)
        batch_phi, batch_nom = np.stack([phi, phi]), np.stack([nom, nom])
        try:
            for path in PATHS:
                if path == "recovery" and (not cfg.recovery or self.recovery is None):
                    continue
                forced = forced_config(cfg, path)
                settled = dataclasses.replace(forced, recovery_release="settled")
                for _ in range(_WARM_REPEATS):
                    self.config = forced
                    self.lock.reset()
                    self.decide(phi, nom, 0.0, 1.0)
                    if path == "recovery":  # a locked step, then the settled-release test
                        self.config = settled
                        self.decide(phi, nom, 0.0, -2e9)
                    self.decide_batch(batch_phi, batch_nom, np.zeros(2), np.ones(2),
                                      lock=RecoveryLock(2))
        finally:
            self.config = cfg
            self.rng.bit_generator.state = rng_state
            self.lock.active[:], self.lock.steps[:], self.lock.warm[:] = saved_lock[:3]
            self.lock.offset = saved_lock[3]
            self.lock.handover[:] = saved_lock[4]
            self._last_n = 0
        return time.perf_counter() - t0

    # -- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Release the Recovery lock of :meth:`decide` (call at every episode start)."""
        self.lock.reset()

    def reseed(self, seed: int | None = None) -> None:
        """Restart the candidate generator from ``seed`` (default ``config.seed``)."""
        self.rng = np.random.default_rng(self.config.seed if seed is None else seed)

    def refresh(
        self,
        critic: nn.Module | None = None,
        reference: nn.Module | None = None,
        recovery: nn.Module | None = None,
    ) -> None:
        """Re-copy weights after online updates, into the existing arrays.

        Each module given is copied and becomes the source for later calls; the others are
        left as they are. With no argument every stored source is re-copied. A reference
        tied to the critic (none given at construction, or the same object) follows it.
        """
        everything = critic is None and reference is None and recovery is None
        if critic is not None:
            self.critic.refresh(critic)
            self._critic_src = critic
        elif everything and self._critic_src is not None:
            self.critic.refresh(self._critic_src)
        if reference is not None:
            if reference is self._critic_src:
                self.reference = self.critic
                self._reference_tied = True
                self._reference_src = None
            elif self._reference_tied:
                self.reference = NumpyTwinCritic.from_critic(reference, capacity=self._cap)
                self._check_same_dims(self.reference, "reference")
                self._reference_tied = False
                self._reference_src = reference
            else:
                self.reference.refresh(reference)
                self._reference_src = reference
        elif everything and self._reference_src is not None and not self._reference_tied:
            self.reference.refresh(self._reference_src)
        if recovery is not None:
            if self.recovery is None:
                self._set_recovery(recovery, self._cap)
            else:
                self.recovery.refresh(recovery)
                self._recovery_src = recovery
        elif everything and self._recovery_src is not None and self.recovery is not None:
            self.recovery.refresh(self._recovery_src)

    # -- public decisions --------------------------------------------------------------
    def decide(
        self,
        features: np.ndarray | Sequence[float],
        nominal_action: np.ndarray | Sequence[float],
        clearance: float,
        approach_speed: float,
    ) -> tuple[np.ndarray, Decision]:
        """Decide the executed action for one environment (uses and updates :attr:`lock`).

        Runs the cascade of :meth:`decide_batch` with B = 1. Returns a fresh float32 action
        (A,) and its :class:`Decision`. Bad inputs raise :class:`InvalidInputError` or get
        the fail-safe action of :attr:`GuardConfig.on_invalid` (tier ``invalid``; the lock
        and the candidate generator are left untouched).
        """
        t0 = time.perf_counter()
        phi = np.asarray(features)
        nom = np.asarray(nominal_action)
        try:
            clr, app = self._validate_one(phi, nom, clearance, approach_speed)
        except InvalidInputError as exc:
            if self.config.on_invalid == "raise":
                raise
            return self._decide_invalid(phi, nom, str(exc), t0)
        self._phi[0] = phi
        self._nom[0] = nom
        self._clr[0] = clr
        self._app[0] = app
        self._cascade(1, self.lock)
        action = self._act[0].copy()
        rf = self._recf[0]
        tr = self._trig[0]
        decision = Decision(
            tier=Tier(int(self._tier[0])),
            hard_risk_before=float(rf[_HB]),
            soft_cost_before=float(rf[_SB]),
            hard_risk_after=float(rf[_HA]),
            soft_cost_after=float(rf[_SA]),
            disagreement=float(rf[_DIS]),
            triggers=Triggers(bool(tr[0]), bool(tr[1]), bool(tr[2])),
            accepted=bool(self._acc[0]),
            seconds=0.0,
            lock_steps=int(self._lsteps[0]),
        )
        decision.seconds = time.perf_counter() - t0
        return action, decision

    def fail_safe(self, features: np.ndarray | Sequence[float],
                  nominal_action: np.ndarray | Sequence[float],
                  reason: str) -> tuple[np.ndarray, Decision]:
        """The :attr:`GuardConfig.on_invalid` decision for input the caller has rejected
        (e.g. a stale observation, :mod:`guardrl.runtime.sensing`): tier ``invalid`` with
        ``reason``, the lock untouched; with ``"raise"``, :class:`InvalidInputError`."""
        if self.config.on_invalid == "raise":
            raise InvalidInputError(reason)
        return self._decide_invalid(np.asarray(features), np.asarray(nominal_action), reason,
                                    time.perf_counter())

    def _validate_one(self, phi: np.ndarray, nom: np.ndarray, clearance: object,
                      approach_speed: object) -> tuple[float, float]:
        """The input checks of one state (raises :class:`InvalidInputError` saying what was
        expected and what came); returns the clearance and approach speed as floats."""
        _check_vector("features", phi, self.feature_dim)
        _check_vector("nominal_action", nom, self.action_dim)
        if (nom < self._box_low).any() or (nom > self._box_high).any():
            self._check_box(nom)
        return _scalar("clearance", clearance), _scalar("approach_speed", approach_speed)

    def _fail_safe_action(self, phi: np.ndarray, nom: np.ndarray) -> np.ndarray:
        """The :attr:`GuardConfig.on_invalid` action (float32, in the box) for bad input."""
        low, high = self._low32, self._high32
        stop = np.clip((self.action_low + self.action_high) / 2, low, high).astype(_F32)
        if self.config.on_invalid != "recovery" or self.recovery is None:
            return stop
        try:
            p = np.asarray(phi, dtype=np.float64)
            n = np.asarray(nom, dtype=np.float64)
        except (TypeError, ValueError):
            return stop
        if p.shape != (self.feature_dim,):
            return stop
        p = np.where(np.isfinite(p), p, 0.0).astype(_F32)
        tol = BOX_TOLERANCE
        if (
            n.shape != (self.action_dim,)
            or not np.all(np.isfinite(n))
            or np.any((n < self.action_low - tol) | (n > self.action_high + tol))
        ):
            n32 = stop.copy()
        else:
            n32 = np.clip(n, low, high).astype(_F32)
        out = np.empty((1, self.action_dim), dtype=_F32)
        self.recovery._act(p[None, :], n32[None, :], out)
        np.clip(out, low, high, out=out)
        return out[0] if np.all(np.isfinite(out)) else stop

    def _decide_invalid(
        self, phi: np.ndarray, nom: np.ndarray, reason: str, t0: float
    ) -> tuple[np.ndarray, Decision]:
        """Fail-safe branch of :meth:`decide` (``on_invalid`` is ``stop`` or ``recovery``)."""
        nan = math.nan
        decision = Decision(
            tier=Tier.INVALID,
            hard_risk_before=nan,
            soft_cost_before=nan,
            hard_risk_after=nan,
            soft_cost_after=nan,
            disagreement=nan,
            triggers=Triggers(False, False, False),
            accepted=False,
            seconds=0.0,
            lock_steps=0,
            invalid_reason=reason,
        )
        action = self._fail_safe_action(phi, nom)
        decision.seconds = time.perf_counter() - t0
        return action, decision

    def decide_batch(
        self,
        features: np.ndarray,
        nominal: np.ndarray,
        clearance: np.ndarray,
        approach: np.ndarray,
        lock: RecoveryLock | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run the cascade for B states: ``features`` (B, F), ``nominal`` (B, A), ``clearance``
        and ``approach`` (B,).

        ``lock=None`` means no hysteresis (each state decided on its own, as for
        policy-consistent Bellman targets); a :class:`RecoveryLock` of length B carries the
        per-env lock of vectorised environments and is updated in place. Candidates are drawn
        from the guard's generator state by state, in row order, so B calls of
        :meth:`decide` draw the same numbers. Returns fresh float32 actions (B, A) and int64
        tier codes (B,) (see :class:`Tier`); :meth:`last_records` has the details.

        Bad rows (NaN/inf features, nominal, clearance or approach, or a nominal outside the
        action box) follow :attr:`GuardConfig.on_invalid` row by row: ``"raise"`` raises
        :class:`InvalidInputError`; ``"stop"`` and ``"recovery"`` give those rows the
        fail-safe action of :meth:`decide` (tier ``invalid``, their lock left untouched, the
        message in ``last_records()["invalid_reason"]``), and every valid row is decided
        exactly as :meth:`decide` would decide it alone, in row order. Arrays of the wrong
        shape describe no rows and always raise.
        """
        phi = np.asarray(features)
        nom = np.asarray(nominal)
        b = phi.shape[0] if phi.ndim == 2 else -1
        f, a = self.feature_dim, self.action_dim
        if phi.ndim != 2 or phi.shape[1] != f:
            raise InvalidInputError(f"features: expected shape (B, {f}), got {phi.shape}")
        clr = np.asarray(clearance)
        app = np.asarray(approach)
        for name, arr, shape in (("nominal", nom, (b, a)), ("clearance", clr, (b,)),
                                 ("approach", app, (b,))):
            if arr.shape != shape:
                raise InvalidInputError(f"{name}: expected shape {shape}, got {arr.shape}")
        if lock is not None and len(lock) != b:
            raise InvalidInputError(f"lock: expected a RecoveryLock of length {b}, got {len(lock)}")
        if not self._rows_valid(phi, nom, clr, app):
            if self.config.on_invalid == "raise":
                check_finite("features", phi)
                check_finite("nominal", nom, (b, a))
                check_finite("clearance", clr, (b,))
                check_finite("approach", app, (b,))
                self._check_box(nom)
            return self._decide_batch_failsafe(phi, nom, clr, app, lock)
        if b > self._cap:
            self._alloc(b)
        np.copyto(self._phi[:b], phi, casting="unsafe")
        np.copyto(self._nom[:b], nom, casting="unsafe")
        np.copyto(self._clr[:b], clr, casting="unsafe")
        np.copyto(self._app[:b], app, casting="unsafe")
        self._cascade(b, lock)
        return self._act[:b].copy(), self._tier[:b].copy()

    def _rows_valid(self, phi: np.ndarray, nom: np.ndarray, clr: np.ndarray,
                    app: np.ndarray) -> bool:
        """Whether every row is numeric, finite and has its nominal in the action box (one
        reduction per array; the per-row reasons are only worked out when this fails)."""
        for arr in (phi, nom, clr, app):
            if arr.dtype.kind not in "fiu" or not math.isfinite(
                    float(np.add.reduce(arr, axis=None, dtype=np.float64))):
                return False
        return not ((nom < self._box_low).any() or (nom > self._box_high).any())

    def _decide_batch_failsafe(self, phi: np.ndarray, nom: np.ndarray, clr: np.ndarray,
                               app: np.ndarray, lock: RecoveryLock | None
                               ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`decide_batch` with some bad rows: the valid rows go through the cascade
        together (with their own slice of ``lock``), the bad ones get the fail-safe."""
        b, a = phi.shape[0], self.action_dim
        reasons = [""] * b
        for i in range(b):
            try:
                self._validate_one(phi[i], nom[i], clr[i], app[i])
            except InvalidInputError as exc:
                reasons[i] = str(exc)
        valid = np.asarray([i for i in range(b) if not reasons[i]], dtype=np.int64)
        v = valid.size
        if b > self._cap:
            self._alloc(b)
        if v:
            sub = None
            if lock is not None:
                sub = RecoveryLock(v)
                sub.active[:] = lock.active[valid]
                sub.steps[:] = lock.steps[valid]
                sub.warm[:] = lock.warm[valid]
                sub.handover[:] = lock.handover[valid]
                if lock.offset is not None:
                    sub.offset = lock.offset[valid]
            np.copyto(self._phi[:v], phi[valid], casting="unsafe")
            np.copyto(self._nom[:v], nom[valid], casting="unsafe")
            np.copyto(self._clr[:v], clr[valid], casting="unsafe")
            np.copyto(self._app[:v], app[valid], casting="unsafe")
            self._cascade(v, sub)
            if lock is not None and sub is not None:
                lock.active[valid] = sub.active
                lock.steps[valid] = sub.steps
                lock.warm[valid] = sub.warm
                lock.handover[valid] = sub.handover
                if sub.offset is not None:
                    if lock.offset is None:
                        lock.offset = np.zeros((len(lock), a), dtype=_F32)
                    lock.offset[valid] = sub.offset
            # spread the compact rows 0..v-1 to their places (a copy: the ranges overlap)
            for buf in (self._act, self._tier, self._recf, self._trig, self._acc, self._lsteps):
                buf[valid] = buf[:v].copy()
        bad = [i for i in range(b) if reasons[i]]
        for i in bad:
            self._act[i] = self._fail_safe_action(phi[i], nom[i])
        self._tier[bad] = int(Tier.INVALID)
        self._recf[bad] = np.nan
        self._trig[bad] = False
        self._acc[bad] = False
        self._lsteps[bad] = 0
        self._last_n = b
        self._reasons = reasons
        return self._act[:b].copy(), self._tier[:b].copy()

    def last_records(self) -> dict[str, np.ndarray]:
        """Per-state details of the last decision call (copies), keyed like :class:`Decision`.

        Triggers come as a (B, 3) bool array ``triggers``; ``invalid_reason`` is a str array of
        B messages, '' for every valid row.
        """
        n = self._last_n
        rf = self._recf[:n]
        return {
            "tier": self._tier[:n].copy(),
            "hard_risk_before": rf[:, _HB].copy(),
            "soft_cost_before": rf[:, _SB].copy(),
            "hard_risk_after": rf[:, _HA].copy(),
            "soft_cost_after": rf[:, _SA].copy(),
            "disagreement": rf[:, _DIS].copy(),
            "triggers": self._trig[:n].copy(),
            "accepted": self._acc[:n].copy(),
            "lock_steps": self._lsteps[:n].copy(),
            "invalid_reason": np.array(self._reasons if self._reasons else [""] * n, dtype=str),
        }

    # -- cascade -----------------------------------------------------------------------
    def _check_box(self, nom: np.ndarray) -> None:
        low, high = self.action_low, self.action_high
        bad = (nom < low - BOX_TOLERANCE) | (nom > high + BOX_TOLERANCE)
        if np.any(bad):
            where = np.argwhere(bad)[:3].tolist()
            vals = np.asarray(nom)[bad][:3].tolist()
            raise InvalidInputError(
                f"nominal action: expected values inside the action box [{low.tolist()}, "
                f"{high.tolist()}] (tolerance {BOX_TOLERANCE:g}), got {vals} at {where}"
            )

    def _cascade(self, n: int, lock: RecoveryLock | None) -> None:
        """The decision cascade (Eqs. 4.12-4.22) for the first ``n`` loaded states.

        The numerics are batched (one critic pass at ``a_nom`` for every state that passes
        the gate, soft corrections in chunks, one Recovery Actor pass); the branching is a
        plain loop over the states, which for B = 1 costs far less than mask arithmetic.
        """
        cfg = self.config
        self._last_n = n
        self._reasons = None
        phi, nom = self._phi[:n], self._nom[:n]
        np.maximum(nom, self._low32, out=nom)  # within BOX_TOLERANCE already
        np.minimum(nom, self._high32, out=nom)
        act, tiers = self._act[:n], self._tier[:n]
        recf, trig, lsteps = self._recf[:n], self._trig[:n], self._lsteps[:n]
        np.copyto(act, nom)
        tiers.fill(_NOMINAL)
        recf.fill(np.nan)
        trig.fill(False)
        self._acc[:n] = False
        lsteps.fill(0)
        clr, app = self._clr[:n].tolist(), self._app[:n].tolist()

        warm = _NO_WARM
        if cfg.warm_start and lock is not None:
            if lock.offset is None:
                lock.offset = np.zeros((len(lock), self.action_dim), dtype=_F32)
            warm = lock.warm.copy()
            lock.warm[:] = False
        recovery_rows: list[int] = []
        rows: list[int] = []
        handover: set[int] = set()
        locked = lock is not None and bool(lock.active.any())
        handing = lock is not None and cfg.recovery_handover > 0
        settled = self._settled(n, lock, clr, app) if locked and lock is not None else _NO_ROWS
        for i in range(n):
            # 0. Recovery lock (hysteresis): release on clearance >= exit or max lock length,
            # or (recovery_release "settled") once the approach and the emergency are over.
            if locked and lock is not None and lock.active[i]:
                if clr[i] >= cfg.recovery_exit or lock.steps[i] >= cfg.recovery_max_lock or \
                        i in settled:
                    lock.active[i] = False
                    lock.steps[i] = 0
                    lock.handover[i] = cfg.recovery_handover
                else:
                    lock.steps[i] += 1
                    tiers[i] = _RECOVERY
                    lsteps[i] = lock.steps[i]
                    recovery_rows.append(i)
                    continue
            # 1. Directional gate (Eq. 4.12): a_nom, no critic evaluation.
            if app[i] <= cfg.approach_threshold:
                tiers[i] = _GATED
            else:
                rows.append(i)
                if handing and lock is not None and lock.handover[i] > 0:  # after a lock
                    lock.handover[i] -= 1
                    handover.add(i)
        soft_rows: list[int] = []
        if rows:
            # 2. Current critic at a_nom (Eqs. 4.6-4.7).
            every = len(rows) == n
            sel = np.asarray(rows) if not every else None
            p_rows = phi if sel is None else phi[sel]
            a_rows = nom if sel is None else nom[sel]
            hard, soft, dis = (v.tolist() for v in
                               self.critic._evaluate_grouped(p_rows, a_rows[:, None, :]))
            # 3. Emergency Recovery (Eq. 4.13) needs the reference critic near obstacles.
            use_recovery = cfg.recovery and self.recovery is not None
            enter, braking = cfg.recovery_enter, cfg.recovery_braking > 0.0
            near = [j for j, i in enumerate(rows) if use_recovery and clr[i] < (
                cfg.entry_clearance(app[i]) if braking else enter)]
            ref: dict[int, float] = {}
            if near:
                if self.reference is self.critic:
                    ref = {j: hard[j] for j in near}
                else:
                    picked = np.asarray([rows[j] for j in near])
                    values = self.reference._evaluate_grouped(
                        phi[picked], nom[picked][:, None, :], disagreement=False)[0].tolist()
                    ref = dict(zip(near, values, strict=True))
            for j, i in enumerate(rows):
                hb, sb, ub = hard[j], soft[j], dis[j]
                recf[i, _HB] = hb
                recf[i, _SB] = sb
                recf[i, _DIS] = ub
                # 4. Triggers (Eqs. 4.14-4.17), recorded for an emergency too.
                c1 = hb >= cfg.hard_high
                c2 = hb >= cfg.hard_low and sb >= cfg.soft_threshold
                c3 = ub >= cfg.uncertainty_threshold
                trig[i] = (c1, c2, c3)
                if j in ref and ref[j] >= cfg.recovery_threshold:
                    tiers[i] = _RECOVERY
                    lsteps[i] = 1
                    if lock is not None:
                        lock.active[i] = True
                        lock.steps[i] = 1
                        lock.handover[i] = 0
                    recovery_rows.append(i)
                    continue
                recf[i, _HA] = hb
                recf[i, _SA] = sb
                if cfg.soft_correction and (c1 or c2 or c3 or i in handover):
                    soft_rows.append(i)
        # 5.-6. Soft correction and acceptance, in chunks.
        for start in range(0, len(soft_rows), _SOFT_CHUNK):
            self._soft_correct(np.asarray(soft_rows[start : start + _SOFT_CHUNK]), lock, warm)
        # Recovery action (Eq. 4.22) for locked and emergency states.
        if recovery_rows:
            if self.recovery is None:  # a lock can only exist with an actor; be explicit
                raise InvalidInputError("lock: Recovery is locked but the guard has no actor")
            picked = np.asarray(recovery_rows)
            out = self._rec_out[: picked.size]
            self.recovery._act(phi[picked], nom[picked], out)
            np.maximum(out, self._low32, out=out)
            np.minimum(out, self._high32, out=out)
            act[picked] = out

    def _settled(self, n: int, lock: RecoveryLock, clr: list[float],
                 app: list[float]) -> frozenset[int] | set[int]:
        """Locked rows that :attr:`GuardConfig.recovery_release` ``"settled"`` releases: not
        approaching, and the emergency test (Eq. 4.13) fails for ``a_nom`` (one reference
        critic pass over the rows that are still inside ``δ_enter``)."""
        cfg = self.config
        if cfg.recovery_release != "settled":
            return _NO_ROWS
        idle = [i for i in range(n) if lock.active[i] and app[i] <= cfg.approach_threshold
                and lock.steps[i] < cfg.recovery_max_lock]  # max lock releases anyway
        out = {i for i in idle if clr[i] >= cfg.recovery_enter}
        near = [i for i in idle if clr[i] < cfg.recovery_enter]
        if near:
            picked = np.asarray(near)
            values = self.reference._evaluate_grouped(
                self._phi[picked], self._nom[picked][:, None, :], disagreement=False)[0]
            out.update(i for i, v in zip(near, values.tolist(), strict=True)
                       if v < cfg.recovery_threshold)
        return out

    def _free_mask(self, held: tuple[int, ...]) -> np.ndarray | None:
        """The ``free`` mask of :attr:`GuardConfig.held_action_dims` (None when none is held),
        built once per setting."""
        if held == self._free[0]:
            return self._free[1]
        if any(i >= self.action_dim for i in held):
            raise ConfigError(f"GuardConfig.held_action_dims {held} names a component outside "
                              f"the {self.action_dim}-dimensional action")
        self._free = (held, free_mask(held, self.action_dim))
        return self._free[1]

    def _soft_correct(self, rows: np.ndarray, lock: RecoveryLock | None, warm: np.ndarray) -> None:
        """Soft correction (Eqs. 4.18-4.21) for a chunk of triggered states ``rows``.

        ``warm`` (bool per row of the call, :attr:`GuardConfig.warm_start`) marks the rows
        whose last candidate is replaced by the previous step's accepted offset.
        """
        cfg = self.config
        r = rows.size
        k = cfg.candidates
        radius = cfg.trust_radius
        low, high = self._low32, self._high32
        first = int(rows[0])
        # consecutive rows (one decide, or a batch where every state triggers) as views
        span: slice | np.ndarray = (slice(first, first + r) if int(rows[-1]) - first + 1 == r
                                    else rows)
        phi = self._phi[span]
        nom = self._nom[span]
        hb = self._recf[span, _HB]
        sb = self._recf[span, _SB]
        free = self._free_mask(cfg.held_action_dims)
        cand = sample_trust_region(
            self.rng, nom, radius, low, high, out=self._cand[:r], radii=self._rad[:r],
            work=(self._cdiff[:r], self._score[:r]), free=free,
        )
        if warm.size and lock is not None and lock.offset is not None and warm[rows].any():
            w = np.flatnonzero(warm[rows])
            seeded = nom[w] + lock.offset[rows[w]]
            np.clip(seeded, low, high, out=seeded)
            cand[w, k - 1] = seeded
        a_soft, h_soft, s_soft, d_soft = self.critic._soft_correction(
            phi, nom, hb, cand, cfg, low, high, free)
        # The trust region and the box hold by construction (see project_to_trust_region).
        if (d_soft > (radius * (1 + 1e-5)) ** 2 + 1e-10).any() or (a_soft < low).any() or (
            a_soft > high
        ).any():
            raise RuntimeError("guard: soft correction left the trust region or the box")
        accepted, _, _ = accept_correction(hb, sb, h_soft, s_soft, d_soft, cfg)
        accepted = np.asarray(accepted)
        self._recf[span, _HA] = h_soft
        self._recf[span, _SA] = s_soft
        self._acc[span] = accepted
        if r == 1:
            self._tier[first] = _SOFT if accepted[0] else _SOFT_REJECTED
            if accepted[0]:
                self._act[first] = a_soft[0]
        else:
            self._tier[span] = np.where(accepted, _SOFT, _SOFT_REJECTED)
            self._act[rows[accepted]] = a_soft[accepted]
        if cfg.warm_start and lock is not None and lock.offset is not None:
            done = rows[accepted]
            lock.warm[done] = True
            lock.offset[done] = a_soft[accepted] - nom[accepted]


_WARM_REPEATS = 16
"""Decisions per branch in :meth:`Guardrail.warm_up`. One already loads every kernel; the
repeats cost a few ms and cover Python's bytecode specialisation (after 8 calls), though
the first real decision after ``load`` stays 2-3x its median from cold caches
(``scripts/first_decision_pieces.py``)."""

_NO_WARM = np.zeros(0, dtype=bool)
_NO_ROWS: frozenset[int] = frozenset()
_NOMINAL, _GATED, _SOFT, _SOFT_REJECTED, _RECOVERY = (
    int(t) for t in (Tier.NOMINAL, Tier.GATED, Tier.SOFT, Tier.SOFT_REJECTED, Tier.RECOVERY))
"""Tier codes as plain ints for the hot path (an IntEnum member lookup costs a call)."""

