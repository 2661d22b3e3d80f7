"""Float32 numpy copies of the twin critic (Eqs. 4.6-4.7) and the Recovery Actor (Eq. 4.22)
that the guard decides with: preallocated buffers, compiled kernels, hand-written backprop.

Torch is only used to *read* weights from modules (:meth:`NumpyTwinCritic.from_critic`,
:meth:`NumpyRecovery.from_module`); :meth:`NumpyTwinCritic.weights` and
:meth:`NumpyRecovery.weights` give the arrays back (the bundle writes them).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from scipy.special import expit

from guardrl.errors import InvalidInputError
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.kernels import forward_rows, soft_correct_rows

if TYPE_CHECKING:  # torch is imported only to read weights from modules (cold-start cost)
    from torch import nn

_F32 = np.float32


@functools.cache
def _all_free(a_dim: int) -> np.ndarray:
    """The ``free`` mask of a soft correction that moves every action component."""
    return np.ones(a_dim, dtype=_F32)


def _linear_stack(net: object, what: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Weights (out, in) and biases of an ``nn.Sequential`` of Linear/ReLU (Linear last)."""
    from torch import nn

    if not isinstance(net, nn.Sequential):
        raise InvalidInputError(f"{what}: expected an nn.Sequential, got {type(net).__name__}")
    modules = list(net)
    if not modules or not isinstance(modules[0], nn.Linear) or not isinstance(
        modules[-1], nn.Linear
    ):
        kinds = [type(m).__name__ for m in modules]
        raise InvalidInputError(f"{what}: expected Linear, (ReLU, Linear)*; got {kinds}")
    weights: list[np.ndarray] = []
    biases: list[np.ndarray] = []
    for i, m in enumerate(modules):
        if isinstance(m, nn.Linear):
            if i > 0 and not isinstance(modules[i - 1], nn.ReLU):
                raise InvalidInputError(f"{what}: layer {i} (Linear) must follow a ReLU")
            weights.append(m.weight.detach().cpu().numpy().astype(_F32))
            if m.bias is None:
                biases.append(np.zeros(m.out_features, dtype=_F32))
            else:
                biases.append(m.bias.detach().cpu().numpy().astype(_F32))
        elif isinstance(m, nn.ReLU):
            if not isinstance(modules[i - 1], nn.Linear):
                raise InvalidInputError(f"{what}: layer {i} (ReLU) must follow a Linear")
        else:
            raise InvalidInputError(
                f"{what}: layer {i} is {type(m).__name__}, expected only Linear and ReLU"
            )
    return weights, biases


class _TwinViews(NamedTuple):
    x: np.ndarray
    acts: list[np.ndarray]
    acts_t: tuple[np.ndarray, ...]
    grads: list[np.ndarray]
    masks: list[np.ndarray]
    seed: np.ndarray
    ga: np.ndarray
    gsum: np.ndarray
    coef: np.ndarray
    sel: np.ndarray
    rmin: np.ndarray
    hard: np.ndarray
    soft: np.ndarray
    dis: np.ndarray


class NumpyTwinCritic:
    """Float32 numpy copy of a critic's twin Q networks with batched forward and backprop.

    Each member is the MLP of :class:`guardrl.training.critic.QNet` on ``[phi, a]`` with outputs
    ``(hard logit, raw soft)``; the soft value is ``softplus(raw)``. Both members run as one
    stacked matmul per layer. Work buffers are allocated for ``capacity`` rows and grow only
    when a call needs more; the public methods return fresh arrays.
    """

    def __init__(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        feature_dim: int,
        action_dim: int,
        capacity: int = 256,
    ) -> None:
        """``weights[l]``: (2, out_l, in_l) torch-oriented; ``biases[l]``: (2, out_l)."""
        if not weights or len(weights) != len(biases):
            raise InvalidInputError(
                f"NumpyTwinCritic: expected as many weight as bias arrays (>= 1), "
                f"got {len(weights)} and {len(biases)}"
            )
        self.feature_dim = int(feature_dim)
        self.action_dim = int(action_dim)
        d_in = self.feature_dim + self.action_dim
        shapes: list[tuple[int, int]] = []
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            w = np.asarray(w)
            b = np.asarray(b)
            if w.ndim != 3 or w.shape[0] != 2 or w.shape[2] != d_in or b.shape != (2, w.shape[1]):
                raise InvalidInputError(
                    f"NumpyTwinCritic layer {l}: expected weight (2, ·, {d_in}) and bias "
                    f"(2, out), got {w.shape} and {b.shape}"
                )
            shapes.append((w.shape[1], w.shape[2]))
            d_in = w.shape[1]
        if d_in != 2:
            raise InvalidInputError(
                f"NumpyTwinCritic: expected 2 outputs (hard logit, soft), got {d_in}"
            )
        self.shapes = tuple(shapes)
        """Per layer ``(out, in)``."""
        self._w = [np.empty((2, o, i), dtype=_F32) for o, i in shapes]
        self._wt = [np.empty((2, i, o), dtype=_F32) for o, i in shapes]
        self._b = [np.empty((2, 1, o), dtype=_F32) for o, _ in shapes]
        # The hot path runs on bias-augmented copies: the input row carries a constant 1
        # and every hidden layer an extra unit that outputs exactly 1 (weight 1 from the
        # incoming constant, 0 from everything else), so each matmul also adds the bias.
        # (Adding a broadcast bias makes numpy run a buffered, allocating loop.)
        last = len(shapes) - 1
        self._wta = [np.zeros((2, i + 1, o + (l < last)), dtype=_F32)
                     for l, (o, i) in enumerate(shapes)]
        self._wa = [np.zeros((2, o + (l < last), i + 1), dtype=_F32)
                    for l, (o, i) in enumerate(shapes)]
        self._w0a = np.empty((2, shapes[0][0] + (last > 0), self.action_dim), dtype=_F32)
        # The compiled soft correction fuses the bias into its loops instead, on plain
        # 256-wide products (kernels.soft_correct_rows): biases as (2, out) per layer.
        self._bp = [np.empty((2, o), dtype=_F32) for o, _ in shapes]
        self._soft_bufs: tuple[Any, ...] | None = None
        self._load(weights, biases)
        self._widths = [o + (l < last) for l, (o, _) in enumerate(shapes)]
        self._soft_rows = np.empty((0, self.action_dim), dtype=_F32)
        self._soft_vals = np.empty((3, 0), dtype=np.float64)
        self._capacity = 0
        self._alloc(max(1, int(capacity)))

    # -- construction ------------------------------------------------------------------
    @classmethod
    def from_critic(
        cls,
        critic: nn.Module,
        source: str = "q",
        capacity: int = 256,
        action_dim: int | None = None,
    ) -> NumpyTwinCritic:
        """Copy the twin ``critic.<source>`` (``"q"`` online, ``"q_target"`` EMA target).

        ``critic`` may also be a twin itself (a module with ``q1`` and ``q2``). Feature and
        action sizes come from ``critic.config`` unless ``action_dim`` is given.
        """
        weights, biases = _twin_arrays(critic, source)
        config = getattr(critic, "config", None)
        if action_dim is None:
            if config is None or not hasattr(config, "action_dim"):
                raise InvalidInputError(
                    "NumpyTwinCritic.from_critic: critic has no config.action_dim; pass action_dim"
                )
            action_dim = int(config.action_dim)
        feature_dim = weights[0].shape[2] - action_dim
        if feature_dim < 0:
            raise InvalidInputError(
                f"NumpyTwinCritic.from_critic: input size {weights[0].shape[2]} is smaller "
                f"than action_dim {action_dim}"
            )
        out = cls(weights, biases, feature_dim, action_dim, capacity=capacity)
        out._source = source
        return out

    _source: str = "q"

    def weights(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Copies of the float32 arrays this twin decides with: weights (2, out, in) and
        biases (2, out) per layer (the inverse of the constructor; the bundle stores them)."""
        return ([np.array(w, dtype=_F32) for w in self._w],
                [np.array(b[:, 0, :], dtype=_F32) for b in self._b])

    def refresh(self, critic: nn.Module, source: str | None = None) -> None:
        """Re-copy weights from ``critic`` into the existing arrays (no reallocation).

        Raises :class:`InvalidInputError` when the architecture differs from the copy.
        """
        weights, biases = _twin_arrays(critic, source or self._source)
        got = tuple((w.shape[1], w.shape[2]) for w in weights)
        if got != self.shapes:
            raise InvalidInputError(
                f"NumpyTwinCritic.refresh: expected layer shapes {self.shapes}, got {got}"
            )
        self._load(weights, biases)

    def _load(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray]) -> None:
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            np.copyto(self._w[l], w, casting="unsafe")
            np.copyto(self._wt[l], np.swapaxes(np.asarray(w), 1, 2), casting="unsafe")
            np.copyto(self._b[l][:, 0, :], b, casting="unsafe")
            np.copyto(self._bp[l], b, casting="unsafe")
            o, i = self._w[l].shape[1:]
            aug = self._wta[l]
            aug[:, :i, :o] = self._wt[l]
            aug[:, i, :o] = self._b[l][:, 0, :]
            if aug.shape[2] > o:  # the constant unit of a hidden layer
                aug[:, :i, o] = 0.0
                aug[:, i, o] = 1.0
            np.copyto(self._wa[l], np.swapaxes(aug, 1, 2))
        f = self.feature_dim
        np.copyto(self._w0a, self._wa[0][:, :, f : f + self.action_dim])
        self._wta_t = tuple(self._wta)
        self._plain = (tuple(self._wt), tuple(self._bp), tuple(self._w))

    def _alloc(self, capacity: int) -> None:
        d = self.feature_dim + self.action_dim + 1  # [phi, a, 1]
        a = self.action_dim
        self._capacity = capacity
        c = capacity

        def buf(*shape: int, dtype: Any = _F32) -> np.ndarray:
            return np.empty((*shape,), dtype=dtype)

        self._bx = buf(c * d)
        self._bx.reshape(c, d)[:, d - 1] = 1.0  # the constant input of every row (any n)
        self._bacts = [buf(2 * c * w) for w in self._widths]
        self._bgrads = [buf(2 * c * w) for w in self._widths[:-1]]
        self._bmasks = [buf(2 * c * w) for w in self._widths[:-1]]
        self._bflat = {name: buf(size * c) for name, size in (
            ("seed", 4), ("ga", 2 * a), ("gsum", a), ("coef", 2), ("rmin", 1),
            ("hard", 1), ("soft", 1), ("dis", 1))}
        self._bsel = buf(2 * c, dtype=bool)
        self._views: dict[int, _TwinViews] = {}

    def _view(self, n: int) -> _TwinViews:
        v = self._views.get(n)
        if v is not None:
            return v
        if n > self._capacity:
            self._alloc(max(n, 2 * self._capacity))
        d = self.feature_dim + self.action_dim + 1
        a = self.action_dim
        ws = self._widths
        f = self._bflat

        def part(name: str, *shape: int) -> np.ndarray:
            return f[name][: int(np.prod(shape))].reshape(shape)

        acts = [b[: 2 * n * w].reshape(2, n, w) for b, w in zip(self._bacts, ws, strict=True)]
        grads = [b[: 2 * n * w].reshape(2, n, w) for b, w in zip(self._bgrads, ws, strict=False)]
        v = _TwinViews(
            x=self._bx[: n * d].reshape(n, d),
            acts=acts,
            acts_t=tuple(acts),
            grads=grads,
            masks=[b[: 2 * n * w].reshape(2, n, w) for b, w in zip(self._bmasks, ws, strict=False)],
            seed=part("seed", 2, n, 2),
            ga=part("ga", 2, n, a),
            gsum=part("gsum", n, a),
            coef=part("coef", n, 2),
            sel=self._bsel[: 2 * n].reshape(n, 2),
            rmin=part("rmin", n),
            hard=part("hard", n),
            soft=part("soft", n),
            dis=part("dis", n),
        )
        if len(self._views) < 512:
            self._views[n] = v
        return v

    # -- internal hot path -------------------------------------------------------------
    def _load_inputs(self, phi: np.ndarray, actions: np.ndarray) -> int:
        """Write ``[phi_r, actions_rm]`` rows; ``phi`` (R, F), ``actions`` (R, M, A)."""
        r, m = actions.shape[0], actions.shape[1]
        n = r * m
        x = self._view(n).x.reshape(r, m, -1)
        x[:, :, : self.feature_dim] = phi[:, None, :]
        x[:, :, self.feature_dim : self.feature_dim + self.action_dim] = actions
        return n

    def _forward(
        self, n: int, disagreement: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Forward pass over the first ``n`` loaded rows; returns buffer views.

        ``Q̂_H = sigmoid(max_i q_Hi)`` (Eq. 4.6), ``Q̂_S = min_i softplus(raw_i) =
        softplus(min_i raw_i)`` (Eq. 4.7, softplus is monotone) and ``û_H =
        |sigmoid(q_H1) - sigmoid(q_H2)|`` (compiled: :func:`guardrl.runtime.kernels.forward_rows`;
        ``disagreement`` is accepted for symmetry and always computed).
        """
        v = self._view(n)
        forward_rows(v.x, n, self._wta_t, v.acts_t, v.hard, v.soft, v.dis, v.rmin)
        return v.hard, v.soft, v.dis

    def _backward(self, n: int, d_hard: np.ndarray | float, d_soft: float) -> np.ndarray:
        """Action gradient of ``d_hard · Q̂_H + d_soft · Q̂_S`` after :meth:`_forward` (n rows).

        The hard term backpropagates through the member with the larger logit (Eq. 4.6),
        the soft term through the member with the smaller soft value (Eq. 4.7), exactly as
        autograd does through ``max``/``min`` (ties go to the first member). Returns a
        (n, A) buffer view.
        """
        v = self._view(n)
        out = v.acts[-1]
        coef, sel, seed = v.coef, v.sel, v.seed
        np.subtract(1.0, v.hard, out=coef[:, 0])
        coef[:, 0] *= v.hard  # sigmoid'(max logit)
        coef[:, 0] *= d_hard
        expit(v.rmin, out=coef[:, 1])  # softplus'(min raw) = sigmoid
        coef[:, 1] *= d_soft
        np.greater_equal(out[0, :, 0], out[1, :, 0], out=sel[:, 0])
        np.less_equal(out[0, :, 1], out[1, :, 1], out=sel[:, 1])
        np.multiply(coef, sel, out=seed[0])
        np.subtract(coef, seed[0], out=seed[1])
        g = seed
        for l in range(len(v.acts) - 1, 0, -1):
            gh = v.grads[l - 1]
            np.matmul(g, self._wa[l], out=gh)
            mask = v.masks[l - 1]
            np.sign(v.acts[l - 1], out=mask)  # ReLU' as 0/1 floats (activations are >= 0)
            np.multiply(gh, mask, out=gh)
            g = gh
        np.matmul(g, self._w0a, out=v.ga)
        return np.add(v.ga[0], v.ga[1], out=v.gsum)

    def _soft_correction(
        self,
        phi: np.ndarray,
        nominal: np.ndarray,
        hard_nominal: np.ndarray,
        candidates: np.ndarray,
        config: GuardConfig,
        low: np.ndarray,
        high: np.ndarray,
        free: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The numerics of one chunk of soft corrections (Eqs. 4.18-4.20), compiled.

        ``phi`` (R, F), ``nominal`` (R, A), ``hard_nominal`` (R,) = Q̂_H(a_nom) and
        ``candidates`` (R, K, A) from :func:`sample_trust_region`. Returns views of
        ``(a_soft (R, A), Q̂_H (R,), Q̂_S (R,), ||a_soft - a_nom||² (R,))``: the refined
        candidate with the lowest Q̂_H (ties: the Eq. 4.18 score) after
        ``config.projection_steps`` steps of Eq. 4.19 on Eq. 4.20 for the
        ``config.refine`` best-scoring candidates (those below Q̂_H(a_nom) first). See
        :func:`guardrl.runtime.kernels.soft_correct_rows`. ``free`` (A,) float32 masks the
        held components out of the descent (None: every component moves).
        """
        r, k, a_dim = candidates.shape
        if free is None:
            free = _all_free(a_dim)
        m = min(config.refine, k)
        st, hflat, gflat, acts, grads, seed, ga, pts = self._soft_work(k)
        out = self._soft_out(r)
        wt, wb, w = self._plain
        soft_correct_rows(
            np.ascontiguousarray(phi, dtype=_F32), np.ascontiguousarray(nominal, dtype=_F32),
            np.ascontiguousarray(hard_nominal, dtype=np.float64), candidates,
            wt, wb, w, st, hflat, gflat, acts, grads, seed, ga, pts,
            out[0], out[1], out[2], out[3],
            float(config.score_soft_weight), float(config.score_distance_weight), m,
            int(config.projection_steps), float(config.hinge_ratio),
            2.0 * config.hard_loss_weight, float(config.soft_loss_weight),
            2.0 * config.action_weight, float(config.step_size), float(config.trust_radius),
            np.ascontiguousarray(low, dtype=_F32), np.ascontiguousarray(high, dtype=_F32),
            free,
        )
        return out

    @property
    def boundary_units(self) -> tuple[int, int]:
        """Layer-0 units per twin member that needed their ReLU per action in the last
        state the soft correction refined (the others are affine or zero over its trust
        ball; see :func:`guardrl.runtime.kernels.soft_correct_rows`); (0, 0) before any."""
        if self._soft_bufs is None:
            return (0, 0)
        nb = self._soft_bufs[0][-1]
        return (int(nb[0]), int(nb[1]))

    def _soft_work(self, k: int) -> tuple[Any, ...]:
        """Work buffers of :func:`soft_correct_rows` for K candidates (grown, never shrunk)."""
        bufs = self._soft_bufs
        if bufs is None or bufs[-1].shape[0] < k:
            if len(self.shapes) < 2:
                raise InvalidInputError("soft correction needs a critic with at least one "
                                        "hidden layer")
            widths = [o for o, _ in self.shapes]
            a, w0, w1 = self.action_dim, widths[0], widths[1]

            def f32(*shape: int) -> np.ndarray:
                return np.zeros(shape, dtype=_F32)

            state = (f32(2, w0), f32(2, w0), f32(2, a, w0), f32(2, w0 + a, w1), f32(2, w1),
                     f32(2, 1 + a, w1), np.zeros(2, dtype=np.int64))
            bufs = (state, f32(2, k * (w0 + a)), f32(2, k * (w0 + a)),
                    tuple(f32(2, k, o) for o in widths), tuple(f32(2, k, o) for o in widths[:-1]),
                    f32(2, k, 2), f32(2, k, a), f32(k, a))
            self._soft_bufs = bufs
        return bufs

    def _soft_out(self, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if r > self._soft_rows.shape[0]:
            self._soft_rows = np.empty((r, self.action_dim), dtype=_F32)
            self._soft_vals = np.empty((3, r), dtype=np.float64)
        return (self._soft_rows[:r], self._soft_vals[0, :r], self._soft_vals[1, :r],
                self._soft_vals[2, :r])

    def _evaluate_grouped(
        self, phi: np.ndarray, actions: np.ndarray, disagreement: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate ``actions`` (R, M, A) at ``phi`` (R, F); returns (R*M,) buffer views."""
        return self._forward(self._load_inputs(phi, actions), disagreement)

    def _loss_gradient_grouped(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        nominal: np.ndarray,
        hinge: np.ndarray,
        hard_weight: float,
        soft_weight: float,
        action_weight: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Eq. 4.20 and its action gradient for groups; see :meth:`loss_gradient`.

        Shapes: ``phi`` (R, F), ``actions`` (R, M, A), ``nominal`` (R, A), ``hinge`` (R,)
        (the hinge level ``κ Q̂_H(a_nom)``). Returns fresh ``loss`` (R, M), ``grad``
        (R, M, A), ``hard`` (R, M), ``soft`` (R, M).
        """
        r, m = actions.shape[0], actions.shape[1]
        n = self._load_inputs(phi, actions)
        hard, soft, _ = self._forward(n)
        hard_rm = hard.reshape(r, m).copy()
        soft_rm = soft.reshape(r, m).copy()
        excess = np.maximum(hard_rm - hinge[:, None], 0.0)
        diff = actions - nominal[:, None, :]
        grad = self._backward(n, (2.0 * hard_weight * excess).reshape(n), soft_weight)
        grad3 = grad.reshape(r, m, -1) + (2.0 * action_weight) * diff
        loss = (
            hard_weight * np.square(excess)
            + soft_weight * soft_rm
            + action_weight * np.sum(np.square(diff), axis=-1)
        )
        return loss, grad3, hard_rm, soft_rm

    # -- public API --------------------------------------------------------------------
    def _check(self, phi: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi = np.asarray(phi, dtype=_F32)
        actions = np.asarray(actions, dtype=_F32)
        if phi.shape != (self.feature_dim,):
            raise InvalidInputError(
                f"phi: expected shape ({self.feature_dim},), got {phi.shape}"
            )
        if actions.ndim != 2 or actions.shape[1] != self.action_dim:
            raise InvalidInputError(
                f"actions: expected shape (N, {self.action_dim}), got {actions.shape}"
            )
        return phi, actions

    def evaluate(
        self, phi: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Q̂_H, Q̂_S, û_H)`` (Eqs. 4.6-4.7) of ``actions`` (N, A) at ``phi`` (F,), each (N,)."""
        phi, actions = self._check(phi, actions)
        hard, soft, dis = self._evaluate_grouped(phi[None, :], actions[None, :, :])
        return hard.copy(), soft.copy(), dis.copy()

    def evaluate_pairs(
        self, phi: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Q̂_H, Q̂_S, û_H)`` of row-wise pairs ``phi`` (N, F), ``actions`` (N, A)."""
        phi = np.asarray(phi, dtype=_F32)
        actions = np.asarray(actions, dtype=_F32)
        n = phi.shape[0] if phi.ndim == 2 else -1
        if phi.ndim != 2 or phi.shape[1] != self.feature_dim:
            raise InvalidInputError(
                f"phi: expected shape (N, {self.feature_dim}), got {phi.shape}"
            )
        if actions.shape != (n, self.action_dim):
            raise InvalidInputError(
                f"actions: expected shape ({n}, {self.action_dim}), got {actions.shape}"
            )
        hard, soft, dis = self._evaluate_grouped(phi, actions[:, None, :])
        return hard.copy(), soft.copy(), dis.copy()

    def loss_gradient(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        nominal: np.ndarray,
        hinge: float,
        hard_weight: float,
        soft_weight: float,
        action_weight: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Projection objective (Eq. 4.20) and its gradient by hand-written backprop.

        ``L(a) = λ_H max(0, Q̂_H(a) - h)² + λ_S Q̂_S(a) + λ_a ||a - a_nom||²`` with
        ``h = hinge = κ Q̂_H(a_nom)`` held constant. ``phi`` (F,), ``actions`` (N, A),
        ``nominal`` (A,). Returns ``(loss (N,), grad (N, A))``.
        """
        phi, actions = self._check(phi, actions)
        nom = np.asarray(nominal, dtype=_F32)
        if nom.shape != (self.action_dim,):
            raise InvalidInputError(
                f"nominal: expected shape ({self.action_dim},), got {nom.shape}"
            )
        loss, grad, _, _ = self._loss_gradient_grouped(
            phi[None, :],
            actions[None, :, :],
            nom[None, :],
            np.array([hinge], dtype=_F32),
            hard_weight,
            soft_weight,
            action_weight,
        )
        return loss[0], grad[0]


def _twin_arrays(critic: nn.Module, source: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Stacked (2, out, in) weights and (2, out) biases of a twin's members."""
    twin: Any = critic if hasattr(critic, "q1") else getattr(critic, source, None)
    if twin is None or not hasattr(twin, "q1") or not hasattr(twin, "q2"):
        raise InvalidInputError(
            f"critic: expected a SafetyCritic (with .{source}.q1/.q2) or a twin with .q1/.q2, "
            f"got {type(critic).__name__}"
        )
    w1, b1 = _linear_stack(getattr(twin.q1, "net", None), "critic twin member q1")
    w2, b2 = _linear_stack(getattr(twin.q2, "net", None), "critic twin member q2")
    if [w.shape for w in w1] != [w.shape for w in w2]:
        raise InvalidInputError(
            f"critic: twin members differ in shape: {[w.shape for w in w1]} vs "
            f"{[w.shape for w in w2]}"
        )
    weights = [np.stack([a, b]) for a, b in zip(w1, w2, strict=True)]
    biases = [np.stack([a, b]) for a, b in zip(b1, b2, strict=True)]
    return weights, biases


class NumpyRecovery:
    """Float32 numpy copy of a Recovery Actor (Eq. 4.22).

    ``a_rec = clip(a_nom + tanh(net(phi)) · scale, low, high)`` where ``net`` is an MLP of
    Linear/ReLU layers. Any module with ``.net`` (``nn.Sequential`` of Linear/ReLU) and
    ``.scale`` works; ``low``/``high`` buffers are read when present (else unbounded).
    """

    def __init__(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        scale: float,
        low: np.ndarray | None = None,
        high: np.ndarray | None = None,
        capacity: int = 256,
    ) -> None:
        """``weights[l]``: (out, in) torch-oriented; ReLU between consecutive layers."""
        if not weights or len(weights) != len(biases):
            raise InvalidInputError(
                f"NumpyRecovery: expected as many weight as bias arrays (>= 1), "
                f"got {len(weights)} and {len(biases)}"
            )
        shapes = tuple((int(np.shape(w)[0]), int(np.shape(w)[1])) for w in weights)
        for l in range(1, len(shapes)):
            if shapes[l][1] != shapes[l - 1][0]:
                raise InvalidInputError(
                    f"NumpyRecovery layer {l}: expected input size {shapes[l - 1][0]}, "
                    f"got {shapes[l][1]}"
                )
        self.shapes = shapes
        """Per layer ``(out, in)``."""
        self.feature_dim = shapes[0][1]
        self.action_dim = shapes[-1][0]
        self._wt = [np.empty((i, o), dtype=_F32) for o, i in shapes]
        self._b = [np.empty(o, dtype=_F32) for o, _ in shapes]
        self.scale = 0.0
        self.low = np.full(self.action_dim, -np.inf, dtype=_F32)
        self.high = np.full(self.action_dim, np.inf, dtype=_F32)
        self._load(weights, biases, scale, low, high)
        self._capacity = 0
        self._alloc(max(1, int(capacity)))

    @classmethod
    def from_module(cls, actor: nn.Module, capacity: int = 256) -> NumpyRecovery:
        """Copy ``actor.net``, ``actor.scale`` and (if present) ``actor.low``/``actor.high``."""
        weights, biases = _linear_stack(_actor_net(actor), "recovery.net")
        low, high = _actor_box(actor)
        return cls(weights, biases, _actor_scale(actor), low, high, capacity=capacity)

    def weights(self) -> dict[str, Any]:
        """Copies of what this actor decides with: ``weights`` (out, in) and ``biases`` per
        layer, the residual ``scale`` and the action box ``low`` / ``high`` (float32)."""
        return {
            "weights": [np.array(w.T, dtype=_F32) for w in self._wt],
            "biases": [np.array(b, dtype=_F32) for b in self._b],
            "scale": float(self.scale),
            "low": np.array(self.low, dtype=_F32),
            "high": np.array(self.high, dtype=_F32),
        }

    def refresh(self, actor: nn.Module) -> None:
        """Re-copy weights, scale and box from ``actor`` into the existing arrays."""
        weights, biases = _linear_stack(_actor_net(actor), "recovery.net")
        got = tuple((w.shape[0], w.shape[1]) for w in weights)
        if got != self.shapes:
            raise InvalidInputError(
                f"NumpyRecovery.refresh: expected layer shapes {self.shapes}, got {got}"
            )
        low, high = _actor_box(actor)
        self._load(weights, biases, _actor_scale(actor), low, high)

    def _load(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        scale: float,
        low: np.ndarray | None,
        high: np.ndarray | None,
    ) -> None:
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            np.copyto(self._wt[l], np.asarray(w).T, casting="unsafe")
            np.copyto(self._b[l], b, casting="unsafe")
        scale = float(scale)
        if not math.isfinite(scale):
            raise InvalidInputError(f"recovery.scale: expected a finite number, got {scale}")
        self.scale = scale
        for name, value, dst in (("low", low, self.low), ("high", high, self.high)):
            if value is not None:
                arr = np.asarray(value, dtype=_F32).reshape(-1)
                if arr.shape != (self.action_dim,):
                    raise InvalidInputError(
                        f"recovery.{name}: expected shape ({self.action_dim},), got {arr.shape}"
                    )
                np.copyto(dst, arr)

    def _alloc(self, capacity: int) -> None:
        self._capacity = capacity
        self._bufs = [np.empty((capacity, o), dtype=_F32) for o, _ in self.shapes]

    def _act(self, phi: np.ndarray, nominal: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Eq. 4.22 for rows ``phi`` (n, F), ``nominal`` (n, A), written into ``out``."""
        n = phi.shape[0]
        if n > self._capacity:
            self._alloc(max(n, 2 * self._capacity))
        h = phi
        last = len(self._wt) - 1
        for l, buf in enumerate(self._bufs):
            z = buf[:n]
            np.matmul(h, self._wt[l], out=z)
            z += self._b[l]
            if l < last:
                np.maximum(z, 0.0, out=z)
            h = z
        np.tanh(h, out=h)
        h *= self.scale
        np.add(nominal, h, out=out)
        np.clip(out, self.low, self.high, out=out)
        return out

    def __call__(self, phi: np.ndarray, nominal: np.ndarray) -> np.ndarray:
        """``a_rec`` for ``phi`` (F,) / (N, F) and ``nominal`` (A,) / (N, A); a fresh array."""
        p = np.asarray(phi, dtype=_F32)
        a = np.asarray(nominal, dtype=_F32)
        single = p.ndim == 1
        p2 = p.reshape(1, -1) if single else p
        a2 = a.reshape(1, -1) if single else a
        if p2.ndim != 2 or p2.shape[1] != self.feature_dim:
            raise InvalidInputError(
                f"phi: expected shape ({self.feature_dim},) or (N, {self.feature_dim}), "
                f"got {p.shape}"
            )
        if a2.shape != (p2.shape[0], self.action_dim):
            raise InvalidInputError(
                f"nominal: expected shape {(p2.shape[0], self.action_dim)}, got {a.shape}"
            )
        out = np.empty_like(a2)
        self._act(p2, a2, out)
        return out[0] if single else out


def _actor_net(actor: nn.Module) -> nn.Module:
    from torch import nn

    net = getattr(actor, "net", None)
    if not isinstance(net, nn.Module):
        raise InvalidInputError(
            f"recovery: expected a module with .net (nn.Sequential), got {type(actor).__name__}"
        )
    return net


def _actor_scale(actor: nn.Module) -> float:
    scale = getattr(actor, "scale", None)
    if scale is None:
        raise InvalidInputError(f"recovery: {type(actor).__name__} has no .scale")
    return float(scale)


def _actor_box(actor: nn.Module) -> tuple[np.ndarray | None, np.ndarray | None]:
    out: list[np.ndarray | None] = []
    for name in ("low", "high"):
        value = getattr(actor, name, None)
        if value is None:
            out.append(None)
        elif hasattr(value, "detach"):
            out.append(value.detach().cpu().numpy().astype(_F32))
        else:
            out.append(np.asarray(value, dtype=_F32))
    return out[0], out[1]

