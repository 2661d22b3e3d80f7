"""Compiled soft correction of the guard (Eqs. 4.18-4.21 numerics), one call per chunk.

A soft correction is a few hundred tiny array operations: scoring K candidates, picking
the n_refine best, T_proj projected-gradient steps through the twin critic for each, and
the final pick. Run op by op from Python, numpy's per-call overhead costs more than the
arithmetic, so this module compiles the whole sequence with numba (``cache=True``: compiled
once per machine into ``__pycache__``). The matrix products still go to BLAS
(``np.dot`` with an output buffer); everything between them is a compiled loop in
preallocated buffers.

Weights are the guard's bias-augmented copies (:class:`guardrl.runtime.networks.NumpyTwinCritic`):
``wta[l][t]`` is layer ``l`` of twin member ``t`` as (in + 1, out [+ 1]) with the bias in
the last input row and, for hidden layers, a constant unit in the last output column;
``wa[l][t]`` is its transpose. Inputs rows are ``[phi, a, 1]``. The arithmetic is float32
like the numpy forward pass; ``tests/test_guard_reference.py`` checks the decisions
against the torch-autograd reference path.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

__all__ = ["forward_rows", "soft_correct_rows"]

_F32 = np.float32


@njit(cache=True, nogil=True)
def _sigmoid(x: float) -> float:  # pragma: no cover - compiled
    if x >= 0.0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


@njit(cache=True, nogil=True)
def _softplus(x: float) -> float:  # pragma: no cover - compiled
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


@njit(cache=True, nogil=True)
def _forward(x: Any, n: int, wta: Any, acts: Any) -> None:  # pragma: no cover - compiled
    """Both members on the first ``n`` rows of ``x``; outputs in ``acts[-1][t][:n]``."""
    last = len(wta) - 1
    for t in range(2):
        h = x[:n]
        for l in range(last + 1):
            z = acts[l][t][:n]
            np.dot(h, wta[l][t], z)
            if l < last:
                for i in range(n):
                    for j in range(z.shape[1]):
                        if z[i, j] < 0.0:
                            z[i, j] = 0.0
            h = z


@njit(cache=True, nogil=True)
def forward_rows(x: Any, n: int, wta: Any, acts: Any, hard: Any, soft: Any, dis: Any,  # pragma: no cover  # noqa: E501
                 rmin: Any) -> None:
    """The twin on the first ``n`` rows ``[phi, a, 1]`` of ``x``: ``Q̂_H = sigmoid(max_i
    q_Hi)`` (Eq. 4.6), ``Q̂_S = softplus(min_i raw_i)`` (Eq. 4.7, softplus is monotone),
    ``û_H = |sigmoid(q_H1) - sigmoid(q_H2)|`` and the min raw soft value, per row;
    activations stay in ``acts`` for a backward pass."""
    _forward(x, n, wta, acts)
    out = acts[len(acts) - 1]
    for i in range(n):
        l0, l1 = out[0, i, 0], out[1, i, 0]
        r = min(out[0, i, 1], out[1, i, 1])
        hard[i] = _sigmoid(max(l0, l1))
        soft[i] = _softplus(r)
        dis[i] = abs(np.float32(_sigmoid(l0)) - np.float32(_sigmoid(l1)))
        rmin[i] = r


@njit(cache=True, nogil=True)
def _values(acts: Any, i: int) -> tuple[Any, Any, float, int, int]:  # pragma: no cover
    """(Q̂_H, Q̂_S, softplus'(min raw), hard member, soft member) of row ``i`` (Eqs. 4.6-4.7)."""
    out = acts[len(acts) - 1]
    l0, l1 = out[0, i, 0], out[1, i, 0]
    r0, r1 = out[0, i, 1], out[1, i, 1]
    hard = np.float32(_sigmoid(max(l0, l1)))
    soft = np.float32(_softplus(min(r0, r1)))
    return hard, soft, _sigmoid(min(r0, r1)), 0 if l0 >= l1 else 1, 0 if r0 <= r1 else 1


@njit(cache=True, nogil=True)
def soft_correct_rows(phi: Any, nom: Any, hard_nom: Any, cand: Any, wta: Any, wa: Any,  # pragma: no cover  # noqa: E501
                      w0a: Any, x: Any, acts: Any, grads: Any, seed: Any, ga: Any,
                      pts: Any, a_soft: Any, h_soft: Any, s_soft: Any, d_soft: Any,
                      score_soft: float, score_dist: float, m: int, steps: int,
                      hinge_ratio: float, two_h: float, lam_s: float, two_a: float,
                      eta: float, radius: float, low: Any, high: Any) -> None:
    """Soft correction numerics for R states; writes ``a_soft``, ``h_soft``, ``s_soft``,
    ``d_soft`` (the chosen correction, its Q̂_H, Q̂_S and squared distance to a_nom).

    ``phi`` (R, F), ``nom`` (R, A), ``hard_nom`` (R,) = Q̂_H(a_nom), ``cand`` (R, K, A)
    drawn in the trust region. Per state: score the K candidates (Eq. 4.18); take the m
    best, those with Q̂_H below Q̂_H(a_nom) first, each group by ascending score (stable);
    run ``steps`` projected normalised gradient steps on Eq. 4.20 (Eq. 4.19, Π = ball then
    box); pick the lowest Q̂_H, ties by score. Work buffers: ``x`` (≥ K, F + A + 1) with 1 in
    the last column, ``acts[l]`` (2, ≥ K, width_l), ``grads[l]`` (2, ≥ m, width_l) for the
    hidden layers, ``seed`` (2, ≥ m, 2), ``ga`` (2, ≥ m, A), ``pts`` (≥ m, A).
    """
    n_rows, k, a_dim = cand.shape
    f_dim = phi.shape[1]
    top = len(wta) - 1
    score = np.empty(k, dtype=np.float32)
    dropped = np.empty(k, dtype=np.bool_)
    order = np.empty(m, dtype=np.int64)
    taken = np.empty(k, dtype=np.bool_)
    for r in range(n_rows):
        hb = hard_nom[r]
        hb32 = np.float32(hb)
        # Eq. 4.18: score every candidate
        for c in range(k):
            for i in range(f_dim):
                x[c, i] = phi[r, i]
            for i in range(a_dim):
                x[c, f_dim + i] = cand[r, c, i]
        _forward(x, k, wta, acts)
        for c in range(k):
            hard, soft, _, _, _ = _values(acts, c)
            d2 = np.float32(0.0)
            for i in range(a_dim):
                diff = cand[r, c, i] - nom[r, i]
                d2 += diff * diff
            score[c] = (np.float32(soft * np.float32(score_soft)) + hard) + d2 * np.float32(
                score_dist)
            dropped[c] = not (hard < hb32)
        # the m best: kept first, then by score, then by index (a stable sort's order)
        taken[:] = False
        for s in range(m):
            best = -1
            for c in range(k):
                if taken[c]:
                    continue
                if best < 0 or (dropped[c] < dropped[best]) or (
                        dropped[c] == dropped[best] and score[c] < score[best]):
                    best = c
            taken[best] = True
            order[s] = best
        for s in range(m):
            for i in range(a_dim):
                pts[s, i] = cand[r, order[s], i]
            for i in range(f_dim):
                x[s, i] = phi[r, i]
        hinge = np.float32(hinge_ratio * hb)
        # Eq. 4.19: projected normalised gradient descent on Eq. 4.20
        for _ in range(steps):
            for s in range(m):
                for i in range(a_dim):
                    x[s, f_dim + i] = pts[s, i]
            _forward(x, m, wta, acts)
            for s in range(m):
                hard, _, dsoft, hm, sm = _values(acts, s)
                excess = hard - hinge
                dh = np.float32(two_h * excess * hard * (1.0 - hard)) if excess > 0.0 else _F32(0)
                ds = np.float32(lam_s * dsoft)
                for t in range(2):
                    seed[t, s, 0] = dh if t == hm else np.float32(0.0)
                    seed[t, s, 1] = ds if t == sm else np.float32(0.0)
            for t in range(2):
                g = seed[t][:m]
                for l in range(top, 0, -1):
                    gh = grads[l - 1][t][:m]
                    np.dot(g, wa[l][t], gh)
                    act = acts[l - 1][t]
                    for s in range(m):
                        for j in range(gh.shape[1]):
                            if act[s, j] <= 0.0:
                                gh[s, j] = 0.0
                    g = gh
                np.dot(g, w0a[t], ga[t][:m])
            for s in range(m):
                norm2 = np.float32(0.0)
                for i in range(a_dim):
                    gi = (ga[0, s, i] + ga[1, s, i]) + np.float32(two_a) * (pts[s, i] - nom[r, i])
                    ga[0, s, i] = gi
                    norm2 += gi * gi
                scale = np.float32(eta) / (np.float32(math.sqrt(norm2)) + np.float32(1e-8))
                dist2 = np.float32(0.0)
                for i in range(a_dim):
                    pts[s, i] = pts[s, i] - ga[0, s, i] * scale
                    diff = pts[s, i] - nom[r, i]
                    dist2 += diff * diff
                factor = min(np.float32(1.0), np.float32(radius) / max(
                    np.float32(math.sqrt(dist2)), np.float32(1e-30)))
                for i in range(a_dim):
                    v = nom[r, i] + (pts[s, i] - nom[r, i]) * factor
                    pts[s, i] = min(max(v, low[i]), high[i])
        # the final pick: lowest Q̂_H, ties broken by the score (then the lower index)
        for s in range(m):
            for i in range(a_dim):
                x[s, f_dim + i] = pts[s, i]
        _forward(x, m, wta, acts)
        best = -1
        best_h = 0.0
        best_score = 0.0
        for s in range(m):
            h_fin, s_fin, _, _, _ = _values(acts, s)
            d_fin = 0.0
            for i in range(a_dim):
                step = pts[s, i] - nom[r, i]
                d_fin += float(step * step)
            sc = float(h_fin) + score_soft * float(s_fin) + score_dist * d_fin
            if best < 0 or h_fin < best_h or (h_fin == best_h and sc < best_score):
                best, best_h, best_score = s, float(h_fin), sc
                h_soft[r] = h_fin
                s_soft[r] = s_fin
                d_soft[r] = d_fin
        for i in range(a_dim):
            a_soft[r, i] = pts[best, i]
