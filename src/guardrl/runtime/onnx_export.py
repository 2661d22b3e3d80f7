"""ONNX export of a guard bundle's networks, for runtimes outside Python.

From a bundle (:mod:`guardrl.runtime.bundle`) this writes, into one folder:

``critic.onnx``
    The current critic's twin Q networks combined as the guard reads them: inputs
    ``features`` (N, F) and ``action`` (N, A), float32; outputs ``hard_risk``
    ``Q̂_H = sigmoid(max_i q_Hi)`` (Eq. 4.6), ``soft_cost`` ``Q̂_S = min_i softplus(q_Si)``
    (Eq. 4.7) and the twin ``disagreement`` ``û_H = |sigmoid(q_H1) - sigmoid(q_H2)|``, each (N,).
``reference_critic.onnx``
    The same for the reference critic of the emergency test (Eq. 4.13), when the guard
    has a separate one (otherwise ``critic.onnx`` is the reference).
``recovery.onnx``
    The Recovery Actor (Eq. 4.22): inputs ``features`` (N, F) and ``nominal_action`` (N, A);
    output ``recovery_action`` = ``clip(a_nom + tanh(net(φ)) · scale, low, high)`` (N, A).
``guard.json``
    The bundle header (guard config, feature spec, provenance) and the file names, so a
    runtime in another language can rebuild the cascade of :mod:`guardrl.runtime.guard`.

The graphs are rebuilt in torch from the bundle's float32 arrays and exported with
``torch.onnx.export`` (batch axis dynamic); their outputs match the torch critic and actor
within 1e-5 (``tests/test_onnx.py`` checks it with onnxruntime). This module is export
tooling; the runtime guard never imports it.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from guardrl.errors import ConfigError
from guardrl.io import atomic_write_bytes, atomic_write_json
from guardrl.runtime.bundle import Bundle, read_bundle

__all__ = ["OPSET", "RecoveryGraph", "TwinCriticGraph", "export_onnx"]

OPSET = 18
"""ONNX opset of the exported graphs."""


def _softplus(x: Tensor) -> Tensor:
    """``softplus(x) = max(x, 0) + log(1 + exp(-|x|))``, overflow-free for any x (the same
    formula as the guard's numpy critic)."""
    return torch.clamp(x, min=0.0) + torch.log(1.0 + torch.exp(-torch.abs(x)))


class _Mlp(nn.Module):
    """Linear/ReLU stack from torch-oriented (out, in) float32 arrays."""

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            lin = nn.Linear(w.shape[1], w.shape[0])
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(np.ascontiguousarray(w)))
                lin.bias.copy_(torch.from_numpy(np.ascontiguousarray(b)))
            layers.append(lin)
            if l < len(weights) - 1:
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.net(x)
        return out


class TwinCriticGraph(nn.Module):
    """The twin Q critic as the guard reads it: ``(Q̂_H, Q̂_S, û_H)`` (Eqs. 4.6-4.7)."""

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray]) -> None:
        """``weights[l]`` (2, out, in) and ``biases[l]`` (2, out), as in a bundle."""
        super().__init__()
        self.q1 = _Mlp([w[0] for w in weights], [b[0] for b in biases])
        self.q2 = _Mlp([w[1] for w in weights], [b[1] for b in biases])

    def forward(self, features: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x = torch.cat([features, action], dim=-1)
        out1, out2 = self.q1(x), self.q2(x)
        logit1, logit2 = out1[:, 0], out2[:, 0]
        hard_risk = torch.sigmoid(torch.maximum(logit1, logit2))
        soft_cost = torch.minimum(_softplus(out1[:, 1]), _softplus(out2[:, 1]))
        disagreement = torch.abs(torch.sigmoid(logit1) - torch.sigmoid(logit2))
        return hard_risk, soft_cost, disagreement


class RecoveryGraph(nn.Module):
    """The Recovery Actor (Eq. 4.22): ``clip(a_nom + tanh(net(φ)) · scale, low, high)``."""

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray],
                 scale: float, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.net = _Mlp(weights, biases)
        self.scale = float(scale)
        self.low: Tensor
        self.high: Tensor
        self.register_buffer("low", torch.as_tensor(np.asarray(low), dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(np.asarray(high), dtype=torch.float32))

    def forward(self, features: Tensor, nominal_action: Tensor) -> Tensor:
        residual = torch.tanh(self.net(features)) * self.scale
        return torch.minimum(torch.maximum(nominal_action + residual, self.low), self.high)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporter's progress prints and warnings (it reports failures by raising)."""
    names = ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _export_graph(module: nn.Module, inputs: tuple[str, str], outputs: Sequence[str],
                  dims: tuple[int, int], path: Path) -> None:
    batch = torch.export.Dim("batch", min=1)
    example = (torch.zeros(2, dims[0]), torch.zeros(2, dims[1]))
    with _quiet():
        program = torch.onnx.export(
            module.eval(), example, input_names=list(inputs), output_names=list(outputs),
            dynamic_shapes=({0: batch}, {0: batch}), opset_version=OPSET, dynamo=True,
            verbose=False,
        )
    if program is None:  # pragma: no cover - dynamo=True always returns a program
        raise RuntimeError("torch.onnx.export returned no program")
    atomic_write_bytes(path, program.model_proto.SerializeToString())


def export_onnx(bundle: Bundle | Path | str, out_dir: Path | str) -> dict[str, Path]:
    """Write the bundle's critic(s) and Recovery Actor as ONNX files into ``out_dir``.

    Returns ``{"critic": path, ["reference_critic": path,] ["recovery": path,] "guard": path}``.
    """
    import importlib.util

    missing = [m for m in ("onnx", "onnxscript") if importlib.util.find_spec(m) is None]
    if missing:
        raise ConfigError(f"ONNX export needs the packages {missing}; install the extra with "
                          "`pip install -e '.[onnx]'`")
    if not isinstance(bundle, Bundle):
        bundle = read_bundle(bundle)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dims = (bundle.spec.feature_dim, bundle.spec.action_dim)
    written: dict[str, Path] = {}
    critic_io = (("features", "action"), ("hard_risk", "soft_cost", "disagreement"))
    _export_graph(TwinCriticGraph(*bundle.critic), *critic_io, dims, out / "critic.onnx")
    written["critic"] = out / "critic.onnx"
    if bundle.reference is not None:
        path = out / "reference_critic.onnx"
        _export_graph(TwinCriticGraph(*bundle.reference), *critic_io, dims, path)
        written["reference_critic"] = path
    if bundle.recovery is not None:
        r = bundle.recovery
        graph = RecoveryGraph(r["weights"], r["biases"], r["scale"], r["low"], r["high"])
        path = out / "recovery.onnx"
        _export_graph(graph, ("features", "nominal_action"), ("recovery_action",), dims, path)
        written["recovery"] = path
    files: dict[str, Any] = {k: v.name for k, v in written.items()}
    header = {k: v for k, v in bundle.header.items() if k != "arrays"}  # npy index: not here
    atomic_write_json(out / "guard.json", {**header, "onnx_files": files, "onnx_opset": OPSET})
    written["guard"] = out / "guard.json"
    return written
