"""The deployable guard: everything ``guardrl.load`` and :class:`GuardedEnv` need, and nothing
that trains (no torch outside :mod:`~guardrl.runtime.reference` and
:mod:`~guardrl.runtime.onnx_export`).

Public names, imported on first use: :class:`GuardConfig`, :class:`Guardrail`,
:class:`Decision`, :class:`Tier`, :class:`RecoveryLock`, :class:`GuardedEnv`,
:func:`guarded_step`, :func:`load` and :class:`DecisionLog` (the audit log).
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_PUBLIC = {
    "GuardConfig": "config", "VARIANTS": "config", "Decision": "records", "Tier": "records",
    "Triggers": "records", "RecoveryLock": "records", "Guardrail": "guard",
    "GuardedEnv": "wrappers", "guarded_step": "step", "load": "bundle",
    "DecisionLog": "audit",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        return getattr(import_module(f"guardrl.runtime.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module 'guardrl.runtime' has no attribute {name!r}")
