"""guardrl: a learned, real-time safety guardrail in front of any frozen robot policy.

A task adapter computes safety geometry and the feature vector φ(s); mixed-behaviour data
are labelled with hard and soft costs; a dual-head safety critic estimates Q_H and Q_S; a
frozen nominal policy proposes actions that the guardrail keeps, corrects or replaces.
``docs/architecture.md`` describes the layers; this module is the public facade:
:func:`load` and the runtime's main types (:class:`GuardedEnv`, :class:`RecoveryLock`, ...).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from guardrl.runtime.bundle import BundledGuardrail

from guardrl._version import __version__

__all__ = ["Decision", "GuardConfig", "GuardedEnv", "Guardrail", "RecoveryLock", "Tier",
           "__version__", "load"]

_RUNTIME_NAMES = ("Decision", "GuardConfig", "GuardedEnv", "Guardrail", "RecoveryLock", "Tier")


def __getattr__(name: str) -> Any:
    """The runtime's main types, imported on first use (``guardrl.RecoveryLock``, ...)."""
    if name in _RUNTIME_NAMES:
        from guardrl import runtime

        return getattr(runtime, name)
    raise AttributeError(f"module 'guardrl' has no attribute {name!r}")


def load(path: str | os.PathLike[str], task: Any = None, max_batch: int = 256,
         on_invalid: str | None = None) -> BundledGuardrail:
    """Rebuild a guard from a bundle file (:func:`guardrl.runtime.bundle.load`; no training code).

    ``task`` (an adapter or a registered task name), when given, is checked against the
    bundle's feature spec; ``on_invalid`` overrides the bundle's bad-input policy.
    Returns a :class:`guardrl.runtime.bundle.BundledGuardrail`.
    """
    from guardrl.runtime.bundle import load as _load

    return _load(path, task=task, max_batch=max_batch, on_invalid=on_invalid)
