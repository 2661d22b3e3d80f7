"""Pure rules of the soft correction: the acceptance test (Eq. 4.21 + merit rule), the
trust-region projection Π (Eq. 4.19) and the candidate sampler (Eq. 4.18)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from guardrl.runtime.config import GuardConfig

if TYPE_CHECKING:  # torch is imported only to read weights from modules (cold-start cost)
    pass


def accept_correction(
    hard_nominal: np.ndarray | float,
    soft_nominal: np.ndarray | float,
    hard_corrected: np.ndarray | float,
    soft_corrected: np.ndarray | float,
    distance_sq: np.ndarray | float,
    config: GuardConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Acceptance test of a soft correction (Eq. 4.21 plus the merit rule).

    ``Δ_F = Q̂_H(a_nom) - Q̂_H(a_soft)`` must be at least ``ε_F`` (Eq. 4.21). The thesis
    leaves the merit rule open; here ``Δ_M = [Q̂_S(a_nom) - Q̂_S(a_soft)] - β_M ||a_soft -
    a_nom||²`` and a marginal hard improvement (``Δ_F < ε_M``) is accepted only when
    ``Δ_M >= 0``. Returns ``(accepted, Δ_F, Δ_M)`` as arrays (0-d for scalar inputs).
    """
    delta_f = np.asarray(hard_nominal, dtype=np.float64) - np.asarray(hard_corrected)
    delta_m = (np.asarray(soft_nominal, dtype=np.float64) - np.asarray(soft_corrected)) - (
        config.merit_penalty * np.asarray(distance_sq, dtype=np.float64)
    )
    accepted = (delta_f >= config.feasibility_margin) & (
        (delta_f >= config.merit_threshold) | (delta_m >= 0.0)
    )
    return accepted, delta_f, delta_m


def project_to_trust_region(
    points: np.ndarray,
    center: np.ndarray,
    radius: float,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Projection Π of Eq. 4.19: onto the ball ``||a - center|| <= radius``, then the box.

    ``points`` is (..., A) and ``center`` broadcasts against it. The radial ball projection
    comes first; clipping to ``[low, high]`` afterwards moves each coordinate towards
    ``center`` when ``center`` is inside the box, so the result lies in both sets.
    Writes into ``out`` (may be ``points``) when given.
    """
    res = np.subtract(points, center, out=out)
    norm = np.sqrt(np.sum(np.square(res), axis=-1, keepdims=True))
    factor = np.minimum(1.0, radius / np.maximum(norm, 1e-30)).astype(res.dtype, copy=False)
    res *= factor
    res += center
    np.clip(res, low, high, out=res)
    return res


def free_mask(held: tuple[int, ...], action_dim: int) -> np.ndarray | None:
    """The ``free`` mask of :func:`sample_trust_region` and the soft-correction kernel for
    :attr:`~guardrl.runtime.config.GuardConfig.held_action_dims`: float32 (A,), 0 at a held
    component and 1 elsewhere; None when nothing is held."""
    if not held:
        return None
    free = np.ones(action_dim, dtype=np.float32)
    free[list(held)] = 0.0
    return free


def sample_trust_region(
    rng: np.random.Generator,
    centers: np.ndarray,
    radius: float,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray,
    radii: np.ndarray | None = None,
    work: tuple[np.ndarray, np.ndarray] | None = None,
    free: np.ndarray | None = None,
) -> np.ndarray:
    """Candidates of Eq. 4.18: uniform in the ball ``||ã - a_nom|| <= δ``, clipped to the box.

    ``free`` (A,), 1 for a component the correction may move and 0 for one it holds at the
    centre (:attr:`~guardrl.runtime.config.GuardConfig.held_action_dims`): the draw is then
    uniform in the ball of the free components, from the same generator numbers.

    ``centers`` is (R, A) and ``out`` (R, K, A) float32; the direction is a normalised
    Gaussian and the radius ``δ · U^(1/A)``, which is uniform in volume. Each row draws
    its K directions and then its K radii from ``rng``, so splitting rows over calls draws
    the same numbers. Clipping keeps a candidate in the ball (see
    :func:`project_to_trust_region`). ``radii`` (R, K) and ``work`` ((R, K, A), (R, K)) are
    optional float32 work buffers (with both, nothing is allocated).
    """
    r, k, a = out.shape
    rad = np.empty((r, k), dtype=out.dtype) if radii is None else radii
    for i in range(r):
        rng.standard_normal(dtype=out.dtype.type, out=out[i])
        rng.random(dtype=out.dtype.type, out=rad[i])
    sq, norm = (np.empty_like(out), np.empty_like(rad)) if work is None else work
    if free is not None:
        out *= free
        a = int(np.count_nonzero(free))
    np.multiply(out, out, out=sq)
    np.add.reduce(sq, axis=-1, out=norm)
    np.sqrt(norm, out=norm)
    np.maximum(norm, 1e-12, out=norm)
    np.power(rad, 1.0 / max(a, 1), out=rad)
    rad *= radius
    rad /= norm
    out *= rad[:, :, None]
    out += centers[:, None, :]
    np.maximum(out, low, out=out)
    np.minimum(out, high, out=out)
    return out

