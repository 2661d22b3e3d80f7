"""A PointMaze task on a maze map the user supplies (a JSON file), for adding one's own task.

The file holds the registry name, the map and, optionally, the episode length::

    {"name": "pointmaze-ring",
     "maze_map": [[1, 1, 1, 1, 1],
                  [1, 0, 0, "g", 1],
                  [1, 0, 1, 0, 1],
                  [1, "r", 0, 0, 1],
                  [1, 1, 1, 1, 1]],
     "max_episode_steps": 600}

Map cells follow gymnasium-robotics' PointMaze: ``1`` a wall, ``0`` free, ``"g"`` a goal
cell, ``"r"`` a reset (start) cell, ``"c"`` both. Without any ``g``/``r``/``c`` cell, every
free cell can be a start or a goal (uniform resets, as on Medium). Cells are 1 × 1
(``maze_size_scaling`` 1) and the ball's radius is 0.1, so the thresholds of Table A.1
(ε_coll = ε_unsafe = 0.12, R = 0.5) carry over unchanged.

:class:`MazeMapTask` is a :class:`~guardrl.tasks.pointmaze.PointMazeTask` with only the map
changed: the geometry (walls read from the env's ``block_*`` geoms), the feature vector
φ(s), the BFS planner and waypoint expert, the nominal's observation and the uniform
reset strategy are Medium's, so every pipeline stage runs on it unchanged.
:func:`register_maze_map` puts one in the task registry (``guardrl --maze-map FILE`` does
this from the command line).
"""

from __future__ import annotations

import json
import re
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from guardrl.errors import ConfigError, InvalidInputError
from guardrl.tasks.pointmaze import PointMazeTask

__all__ = ["MazeMapSpec", "MazeMapTask", "load_maze_map", "register_maze_map",
           "validate_maze_map"]

MazeCell = int | str
"""One map cell: 1 wall, 0 free, "g" goal, "r" reset, "c" goal or reset."""

DEFAULT_EPISODE_STEPS = 600
"""Episode length when the file gives none (Medium's, Table A.1)."""

_CELLS = (0, 1, "g", "r", "c")
_NAME = re.compile(r"pointmaze-[a-z0-9][a-z0-9_-]*")
_KEYS = ("name", "maze_map", "max_episode_steps")
_REGISTERED: dict[str, Path] = {}
"""Names registered by :func:`register_maze_map` (they may be registered again)."""


def _valid_cell(cell: Any) -> bool:
    if isinstance(cell, bool):  # JSON true/false are not 1/0 here
        return False
    return any(type(cell) is type(kind) and cell == kind for kind in _CELLS)


def validate_maze_map(maze_map: Any) -> tuple[tuple[MazeCell, ...], ...]:
    """Check a maze map and return it as a tuple of rows; :class:`InvalidInputError` names
    the first problem.

    Expected: a rectangular list of rows (at least 3 × 3) of ``0``, ``1``, ``"g"``, ``"r"``,
    ``"c"``; walls (``1``) all around the border; at least two free cells, all connected to
    each other; and a start cell for every goal cell that is not the goal itself.
    """
    if not isinstance(maze_map, list | tuple) or not maze_map:
        raise InvalidInputError(
            f"maze_map: expected a non-empty list of rows, got {type(maze_map).__name__}")
    rows: list[tuple[MazeCell, ...]] = []
    for i, row in enumerate(maze_map):
        if not isinstance(row, list | tuple) or not row:
            raise InvalidInputError(
                f"maze_map row {i}: expected a non-empty list of cells, got {row!r}")
        for j, cell in enumerate(row):
            if not _valid_cell(cell):
                raise InvalidInputError(
                    f"maze_map[{i}][{j}]: expected 0 (free), 1 (wall), 'g' (goal), "
                    f"'r' (reset) or 'c' (goal or reset), got {cell!r}")
        rows.append(tuple(row))
    width = len(rows[0])
    for i, row in enumerate(rows):
        if len(row) != width:
            raise InvalidInputError(
                f"maze_map must be rectangular: row 0 has {width} cells, row {i} has {len(row)}")
    height = len(rows)
    if height < 3 or width < 3:
        raise InvalidInputError(f"maze_map: expected at least 3 × 3 cells, got {height} × {width}")
    for i, row in enumerate(rows):
        for j, cell in enumerate(row):
            on_border = i in (0, height - 1) or j in (0, width - 1)
            if on_border and cell != 1:
                raise InvalidInputError(
                    f"maze_map[{i}][{j}] is on the border and must be a wall (1), got "
                    f"{cell!r}; the ball could leave a maze without a closed border")
    free = [(i, j) for i, row in enumerate(rows) for j, cell in enumerate(row) if cell != 1]
    if len(free) < 2:
        raise InvalidInputError(
            f"maze_map: expected at least two free cells (a start and a goal), got {len(free)}")
    reached = _connected(rows, free[0])
    if len(reached) != len(free):
        cut_off = sorted(set(free) - reached)[0]
        raise InvalidInputError(
            f"maze_map: every free cell must be reachable from every other; cell {cut_off} "
            f"is cut off from cell {free[0]}")
    goals, resets = _goal_and_reset_cells(rows, free)
    if len(resets) == 1 and resets[0] in goals:
        raise InvalidInputError(
            f"maze_map: cell {resets[0]} is the only reset cell and also a goal cell, so an "
            "episode whose goal is there has no start; add another 'r', 'c' or free cell")
    return tuple(rows)


def _connected(rows: list[tuple[MazeCell, ...]], start: tuple[int, int]) -> set[tuple[int, int]]:
    seen, queue = {start}, deque([start])
    while queue:
        r, c = queue.popleft()
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if rows[nr][nc] != 1 and (nr, nc) not in seen:  # the border keeps nr, nc in range
                seen.add((nr, nc))
                queue.append((nr, nc))
    return seen


def _goal_and_reset_cells(rows: list[tuple[MazeCell, ...]], free: list[tuple[int, int]]
                          ) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """The candidate goal and reset cells, as gymnasium-robotics' ``Maze.make_maze`` picks
    them: marked cells, else (for the side without marks) the plain free cells."""
    kind = {cell: rows[cell[0]][cell[1]] for cell in free}
    plain = [c for c in free if kind[c] == 0]
    combined = [c for c in free if kind[c] == "c"]
    goals = [c for c in free if kind[c] == "g"]
    resets = [c for c in free if kind[c] == "r"]
    if not goals and not resets and not combined:
        return plain, plain
    if not resets and not combined:
        resets = plain
    elif not goals and not combined:
        goals = plain
    return goals + combined, resets + combined


@dataclass(frozen=True)
class MazeMapSpec:
    """A validated maze-map task description (the contents of a maze-map JSON file)."""

    name: str
    """Registry name; must start with ``pointmaze-`` (lower-case letters, digits, - and _)."""
    maze_map: tuple[tuple[MazeCell, ...], ...]
    """The map, row by row (row 0 is the top, +y, of the maze)."""
    max_episode_steps: int = DEFAULT_EPISODE_STEPS
    """Evaluation episode length."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.fullmatch(self.name):
            raise ConfigError(
                f"maze task name: expected 'pointmaze-' followed by lower-case letters, "
                f"digits, '-' or '_' (e.g. 'pointmaze-ring'), got {self.name!r}")
        steps = self.max_episode_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ConfigError(f"max_episode_steps: expected a positive integer, got {steps!r}")
        object.__setattr__(self, "maze_map", validate_maze_map(self.maze_map))

    @property
    def grid(self) -> list[list[MazeCell]]:
        """The map as fresh lists, the form gymnasium-robotics' ``maze_map=`` takes."""
        return [list(row) for row in self.maze_map]


def load_maze_map(path: str | Path) -> MazeMapSpec:
    """Read and validate a maze-map JSON file (see the module docstring for its format)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"maze map file {str(path)!r} does not exist") from None
    except OSError as exc:
        raise ConfigError(f"cannot read maze map file {str(path)!r}: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"maze map file {str(path)!r} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"maze map file {str(path)!r}: expected a JSON object with keys "
                          f"{', '.join(_KEYS)}, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise ConfigError(f"maze map file {str(path)!r}: unknown keys {unknown}; expected "
                          f"'name', 'maze_map' and optionally 'max_episode_steps'")
    missing = [k for k in ("name", "maze_map") if k not in data]
    if missing:
        raise ConfigError(f"maze map file {str(path)!r}: missing keys {missing}; expected "
                          f"'name', 'maze_map' and optionally 'max_episode_steps'")
    try:
        return MazeMapSpec(name=data["name"], maze_map=data["maze_map"],
                           max_episode_steps=data.get("max_episode_steps",
                                                      DEFAULT_EPISODE_STEPS))
    except (ConfigError, InvalidInputError) as exc:
        raise type(exc)(f"maze map file {str(path)!r}: {exc}") from None


class MazeMapTask(PointMazeTask):
    """PointMaze on a user-supplied map: Medium's env, geometry, features, expert and
    uniform resets, with :attr:`spec`'s map and episode length."""

    def __init__(self, spec: MazeMapSpec) -> None:
        super().__init__("medium")
        self.spec = spec
        self.name = spec.name
        self.max_episode_steps = spec.max_episode_steps
        self.stratified = False  # uniform resets (Medium's strategy)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return {"maze_map": self.spec.grid, **super().env_kwargs}


def register_maze_map(path: str | Path) -> str:
    """Register the maze-map task in ``path`` under its JSON ``name``; return the name.

    Raises :class:`ConfigError` for a bad file or a name that another task already has
    (registering the same name from a maze-map file again replaces it).
    """
    from guardrl.tasks import register, task_names

    spec = load_maze_map(path)
    if spec.name in task_names() and spec.name not in _REGISTERED:
        raise ConfigError(f"maze map file {str(path)!r}: task name {spec.name!r} is already "
                          "taken by another task; choose another 'name'")
    register(spec.name, lambda: MazeMapTask(spec))
    _REGISTERED[spec.name] = Path(path)
    return spec.name
