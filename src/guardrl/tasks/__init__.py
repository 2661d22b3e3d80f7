"""Task adapters, one module per task family, and the registry that names them."""

from __future__ import annotations

from collections.abc import Callable

from guardrl.errors import UnknownTaskError
from guardrl.tasks.base import Geometry, SafetyThresholds, Task

_REGISTRY: dict[str, Callable[[], Task]] = {}
_builtin_loaded = False


def register(name: str, factory: Callable[[], Task]) -> None:
    """Register a task factory under ``name`` (a later registration of a name replaces it).

    ``factory()`` must return a fresh :class:`Task`; it is called by :func:`make_task`.
    """
    _load_builtin()  # first: a registration before them would keep the built-ins out
    _REGISTRY[name] = factory


def task_names() -> list[str]:
    """All registered task names."""
    _load_builtin()
    return sorted(_REGISTRY)


def make_task(name: str) -> Task:
    """The task adapter registered as ``name``; raises :class:`UnknownTaskError`."""
    _load_builtin()
    if name not in _REGISTRY:
        known = ", ".join(sorted(_REGISTRY))
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {known}")
    return _REGISTRY[name]()


def _load_builtin() -> None:
    global _builtin_loaded
    if _builtin_loaded:
        return
    from guardrl.tasks import metaworld, narrow_wall, pointmaze

    _builtin_loaded = True  # before the register calls below, which come back here

    register("pointmaze-medium", lambda: pointmaze.PointMazeTask("medium"))
    register("pointmaze-large", lambda: pointmaze.PointMazeTask("large"))
    # the Large maze plus a thin wall absent from training (Sec. 5.1.2.1), zero-shot only
    register("pointmaze-large-narrow", narrow_wall.make_narrow_wall_task)
    register("metaworld-pick-place-wall", metaworld.make_task)

    def panda_reach_obstacle() -> Task:
        from guardrl.tasks.panda import PandaReachObstacleTask  # imports pybullet lazily

        return PandaReachObstacleTask()

    register("panda-reach-obstacle", panda_reach_obstacle)


__all__ = ["Geometry", "SafetyThresholds", "Task", "make_task", "register", "task_names"]
