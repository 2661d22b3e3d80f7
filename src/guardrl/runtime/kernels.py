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
_SMALL_ROWS = 12
"""Up to this many actions, :func:`_forward_split` computes layer 1 with a loop over the
nonzero inputs instead of a BLAS product: for the n_refine points of the descent a BLAS
call on a few rows costs more than the arithmetic (``benchmarks/soft_path_parts.py``)."""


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
def _prepare_state(phi: Any, nom: Any, radius: float, wt: Any, wb: Any,  # pragma: no cover
                   st: Any) -> None:
    """Split layer 0's units for one state's trust region (see :func:`soft_correct_rows`).

    A unit whose pre-activation keeps its sign over the whole ball ``||a - a_nom|| <=
    radius`` is affine (always active) or zero (never active) there; only the others, the
    boundary units, need their ReLU per action. With ``d = a - a_nom``, layer 1's
    pre-activation is then ``u + [h_B(d), d] · W`` where ``u`` folds in the affine units at
    a_nom and the bias, and ``W`` stacks the boundary units' rows of layer 1 over ``V``,
    the affine units' action weights pushed through layer 1. ``st`` = (z0 (2, w0),
    zb (2, w0), w0b (2, A, w0), wcat (2, w0 + A, w1), u (2, w1),
    tmp (2, 1 + A, w1), nb (2,)).

    The affine units' product with layer 1 is accumulated unit by unit, over those units
    only: one BLAS call on a (1 + A)-row matrix cost more than the loop (most of a state's
    preparation) and multiplied every zero row of the units that are not affine.
    """
    z0, zb, w0b, wcat, u, tmp, nb = st
    f_dim, a_dim = phi.shape[0], nom.shape[0]
    reach = radius * (1.0 + 1e-4) + 1e-7  # projected points may sit a rounding outside
    for t in range(2):
        w0, w1 = wt[0][t], wt[1][t]
        width0, width1 = w0.shape[1], w1.shape[1]
        zt = z0[t]
        for j in range(width0):
            zt[j] = wb[0][t][j]
        for i in range(f_dim):
            p = phi[i]
            for j in range(width0):
                zt[j] += p * w0[i, j]
        for k in range(a_dim):
            p = nom[k]
            for j in range(width0):
                zt[j] += p * w0[f_dim + k, j]
        tt = tmp[t]  # row 0: Σ_affine z_j(a_nom)·W1[j], rows 1..A: Σ_affine W0a[k, j]·W1[j]
        tt[:, :] = 0.0
        n = 0
        for j in range(width0):
            s2 = 0.0
            for k in range(a_dim):
                s2 += float(w0[f_dim + k, j]) ** 2
            spread = math.sqrt(s2) * reach
            z = float(zt[j])
            tol = 1e-4 * (abs(z) + spread) + 1e-6  # float32 rounding of z(a) stays inside
            if z - spread > tol:  # active everywhere in the ball: affine in a
                row1 = w1[j]
                zj = zt[j]
                for jj in range(width1):
                    tt[0, jj] += zj * row1[jj]
                for k in range(a_dim):
                    wk = w0[f_dim + k, j]
                    for jj in range(width1):
                        tt[1 + k, jj] += wk * row1[jj]
            elif z + spread >= -tol:  # a boundary unit
                zb[t, n] = zt[j]
                for k in range(a_dim):
                    w0b[t, k, n] = w0[f_dim + k, j]
                row = wcat[t, n]
                for jj in range(width1):
                    row[jj] = w1[j, jj]
                n += 1
        for jj in range(width1):  # the affine units at a_nom and their action weights
            u[t, jj] = wb[1][t][jj] + tt[0, jj]
        for k in range(a_dim):
            row = wcat[t, n + k]
            for jj in range(width1):
                row[jj] = tt[1 + k, jj]
        nb[t] = n


@njit(cache=True, nogil=True)
def _forward_split(pts: Any, n: int, nom: Any, wt: Any, wb: Any, st: Any,  # pragma: no cover
                   xflat: Any, acts: Any) -> None:
    """Both members on the first ``n`` actions ``pts`` of the state :func:`_prepare_state`
    split; layer 1's output in ``acts[1][t][:n]``, the network's in ``acts[-1][t][:n]``,
    and layer 1's inputs ``[h_B, d]`` in ``xflat[t]`` as (n, nb[t] + A)."""
    _, zb, w0b, wcat, u, _, nb = st
    top = len(wt) - 1
    a_dim = pts.shape[1]
    for t in range(2):
        m = nb[t]
        cols = m + a_dim
        x = xflat[t][: n * cols].reshape(n, cols)
        for i in range(n):
            xi = x[i]
            for q in range(m):
                xi[q] = zb[t, q]
            for k in range(a_dim):
                d = pts[i, k] - nom[k]
                xi[m + k] = d
                for q in range(m):
                    xi[q] += d * w0b[t, k, q]
            for q in range(m):
                if xi[q] < 0.0:
                    xi[q] = 0.0
        z = acts[1][t][:n]
        wc = wcat[t]
        width1 = z.shape[1]
        if n > _SMALL_ROWS:  # the K candidates: one BLAS product, then u and the ReLU
            np.dot(x, wc[:cols], z)
            for i in range(n):
                zi = z[i]
                for jj in range(width1):
                    val = zi[jj] + u[t, jj]
                    zi[jj] = val if (top == 1 or val > 0.0) else np.float32(0.0)
        else:  # the refined points: u + [h_B, d]·W by rows, skipping the zero units
            for i in range(n):
                zi = z[i]
                for jj in range(width1):
                    zi[jj] = u[t, jj]
                xi = x[i]
                for q in range(cols):
                    xq = xi[q]
                    if xq != 0.0:
                        row = wc[q]
                        for jj in range(width1):
                            zi[jj] += xq * row[jj]
                if top != 1:
                    for jj in range(width1):
                        if zi[jj] <= 0.0:
                            zi[jj] = np.float32(0.0)
        h2 = z
        for l in range(2, top + 1):
            z = acts[l][t][:n]
            np.dot(h2, wt[l][t], z)
            b = wb[l][t]
            width = z.shape[1]
            for i in range(n):
                for j in range(width):
                    val = z[i, j] + b[j]
                    z[i, j] = val if (l == top or val > 0.0) else np.float32(0.0)
            h2 = z


@njit(cache=True, nogil=True)
def soft_correct_rows(phi: Any, nom: Any, hard_nom: Any, cand: Any, wt: Any, wb: Any,  # pragma: no cover  # noqa: E501
                      w: Any, st: Any, hflat: Any, gflat: Any, acts: Any, grads: Any,
                      seed: Any, ga: Any,
                      pts: Any, a_soft: Any, h_soft: Any, s_soft: Any, d_soft: Any,
                      score_soft: float, score_dist: float, m: int, steps: int,
                      hinge_ratio: float, two_h: float, lam_s: float, two_a: float,
                      eta: float, radius: float, low: Any, high: Any, free: Any) -> None:
    """Soft correction numerics for R states; writes ``a_soft``, ``h_soft``, ``s_soft``,
    ``d_soft`` (the chosen correction, its Q̂_H, Q̂_S and squared distance to a_nom).

    ``phi`` (R, F), ``nom`` (R, A), ``hard_nom`` (R,) = Q̂_H(a_nom), ``cand`` (R, K, A)
    drawn in the trust region. Per state: score the K candidates (Eq. 4.18); take the m
    best, those with Q̂_H below Q̂_H(a_nom) first, each group by ascending score (stable);
    run ``steps`` projected normalised gradient steps on Eq. 4.20 (Eq. 4.19, Π = ball then
    box); pick the lowest Q̂_H, ties by score. Weights are the plain twin arrays per layer
    (at least one hidden layer): ``wt[l]`` (2, in, out), ``wb[l]`` (2, out), ``w[l]``
    (2, out, in). Work buffers: ``st`` (see :func:`_prepare_state`), ``hflat`` and
    ``gflat`` (2, ≥ K · (width_0 + A)), ``acts[l]`` (2, ≥ K, width_l), ``grads[l]``
    (2, ≥ m, width_l) for the hidden layers, ``seed`` (2, ≥ m, 2), ``ga`` (2, ≥ m, A),
    ``pts`` (≥ K, A). ``free`` (A,) is 1 for a component the descent moves and 0 for a held
    one (its gradient component is dropped; the candidates hold it already).

    Every candidate and every refined point lies in the trust ball around a_nom, so the
    layer-0 units whose pre-activation keeps its sign over the ball are affine or zero
    there (:func:`_prepare_state`); layer 1 is then one product over the remaining
    boundary units and the action offset only, the same function re-associated (it agrees
    with the plain forward pass to float32 rounding). With the arms' small trust radii
    nearly every unit is affine, and layer 1 costs almost nothing.

    Shortcuts: φ's part of layer 0 is computed once per state; a member whose backward
    seeds are all zero (no hinge excess and λ_S = 0, or the other member holds both the
    max logit and the min soft value) skips its backward pass; and when every gradient is
    zero (all m points below the hinge, λ_S = 0 and λ_a = 0) the descent stops, since a
    zero step leaves each point where it is (the reference path still re-projects it,
    which can move it by one float32 rounding).
    """
    n_rows, k, a_dim = cand.shape
    top = len(wt) - 1
    nb = st[6]
    w0b = st[2]
    wcat = st[3]
    score = np.empty(k, dtype=np.float32)
    dropped = np.empty(k, dtype=np.bool_)
    order = np.empty(m, dtype=np.int64)
    taken = np.empty(k, dtype=np.bool_)
    live = np.empty(2, dtype=np.bool_)
    for r in range(n_rows):
        hb = hard_nom[r]
        hb32 = np.float32(hb)
        nom_r = nom[r]
        _prepare_state(phi[r], nom_r, radius, wt, wb, st)
        # Eq. 4.18: score every candidate
        for q in range(k):
            for i in range(a_dim):
                pts[q, i] = cand[r, q, i]
        _forward_split(pts, k, nom_r, wt, wb, st, hflat, acts)
        for q in range(k):
            hard, soft, _, _, _ = _values(acts, q)
            d2 = np.float32(0.0)
            for i in range(a_dim):
                diff = cand[r, q, i] - nom[r, i]
                d2 += diff * diff
            score[q] = (np.float32(soft * np.float32(score_soft)) + hard) + d2 * np.float32(
                score_dist)
            dropped[q] = not (hard < hb32)
        # the m best: kept first, then by score, then by index (a stable sort's order)
        taken[:] = False
        for s in range(m):
            best = -1
            for q in range(k):
                if taken[q]:
                    continue
                if best < 0 or (dropped[q] < dropped[best]) or (
                        dropped[q] == dropped[best] and score[q] < score[best]):
                    best = q
            taken[best] = True
            order[s] = best
        for s in range(m):
            for i in range(a_dim):
                pts[s, i] = cand[r, order[s], i]
        hinge = np.float32(hinge_ratio * hb)
        # Eq. 4.19: projected normalised gradient descent on Eq. 4.20
        fresh = False  # acts hold the current points' values
        for _ in range(steps):
            _forward_split(pts, m, nom_r, wt, wb, st, hflat, acts)
            fresh = True
            live[:] = False
            for s in range(m):
                hard, _, dsoft, hm, sm = _values(acts, s)
                excess = hard - hinge
                dh = np.float32(two_h * excess * hard * (1.0 - hard)) if excess > 0.0 else _F32(0)
                ds = np.float32(lam_s * dsoft)
                for t in range(2):
                    seed[t, s, 0] = dh if t == hm else np.float32(0.0)
                    seed[t, s, 1] = ds if t == sm else np.float32(0.0)
                    if seed[t, s, 0] != 0.0 or seed[t, s, 1] != 0.0:
                        live[t] = True
            if not live[0] and not live[1] and two_a == 0.0:
                break  # every gradient is 0: the points stay put for the remaining steps
            fresh = False
            for t in range(2):
                gat = ga[t]
                if not live[t]:
                    for s in range(m):
                        for i in range(a_dim):
                            gat[s, i] = np.float32(0.0)
                    continue
                g = seed[t][:m]
                for l in range(top, 1, -1):  # down to layer 1's (masked) output
                    gh = grads[l - 1][t][:m]
                    np.dot(g, w[l][t], gh)
                    act = acts[l - 1][t]
                    for s in range(m):
                        for j in range(gh.shape[1]):
                            if act[s, j] <= 0.0:
                                gh[s, j] = 0.0
                    g = gh
                # layer 1 to the action: d directly, the boundary units through their
                # ReLU and layer-0 action weights
                nbt = nb[t]
                cols = nbt + a_dim
                gx = gflat[t][: m * cols].reshape(m, cols)
                np.dot(g, wcat[t][:cols].T, gx)
                x = hflat[t][: m * cols].reshape(m, cols)
                for s in range(m):
                    for i in range(a_dim):
                        gat[s, i] = gx[s, nbt + i]
                    for q in range(nbt):
                        if x[s, q] > 0.0:
                            gq = gx[s, q]
                            for i in range(a_dim):
                                gat[s, i] += gq * w0b[t, i, q]
            for s in range(m):
                norm2 = np.float32(0.0)
                for i in range(a_dim):
                    gi = ((ga[0, s, i] + ga[1, s, i]) + np.float32(two_a) * (
                        pts[s, i] - nom[r, i])) * free[i]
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
        if not fresh:
            _forward_split(pts, m, nom_r, wt, wb, st, hflat, acts)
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
