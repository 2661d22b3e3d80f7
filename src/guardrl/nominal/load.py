"""One way to load a frozen nominal, whatever trained it.

:func:`nominal_factory` reads a nominal checkpoint, dispatches on its ``format``
(behaviour cloning, :mod:`guardrl.nominal.bc`; SAC + HER, :mod:`guardrl.nominal.sac_her`)
and returns a factory ``env -> policy``: the frozen nominal bound to an env, a
``guardrl.nominal.Policy`` with ``batch`` and ``sample`` as the online learner needs.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from guardrl.errors import ArtifactError
from guardrl.nominal import bc, sac_her
from guardrl.nominal.bc import read_nominal_checkpoint
from guardrl.tasks.base import Task

NOMINAL_CHECKPOINT = Path("nominal") / "actor.pt"
"""Where a run folder keeps its frozen nominal, whatever its format."""


def nominal_factory(task: Task, checkpoint: Path) -> Callable[[Any], Any]:
    """A factory ``env -> frozen nominal`` from the checkpoint at ``checkpoint``."""
    payload = read_nominal_checkpoint(checkpoint)
    found = payload.get("format")
    if found == bc.CHECKPOINT_FORMAT:
        actor, _ = bc.actor_from_payload(payload, checkpoint)
        return lambda env: bc.make_nominal(task, env, actor)
    if found == sac_her.CHECKPOINT_FORMAT:
        policy, meta = sac_her.load_sac_her(payload, checkpoint)
        nominal = sac_her.make_sac_her_nominal(task, policy, meta)
        return lambda env: nominal
    raise ArtifactError(f"{checkpoint}: unknown nominal checkpoint format {found!r}; expected "
                        f"{bc.CHECKPOINT_FORMAT!r} or {sac_her.CHECKPOINT_FORMAT!r}")


def run_nominal_factory(task: Task, run_dir: Path) -> Callable[[Any], Any]:
    """:func:`nominal_factory` of a run folder's ``nominal/actor.pt``."""
    return nominal_factory(task, Path(run_dir) / NOMINAL_CHECKPOINT)


def load_nominal(task: Task, checkpoint: Path, env: Any) -> Any:
    """The frozen nominal saved at ``checkpoint``, bound to ``env`` (a :class:`Policy`)."""
    return nominal_factory(task, checkpoint)(env)
