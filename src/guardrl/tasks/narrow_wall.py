"""Narrow Wall: the Large maze with one unseen thin wall (thesis Sec. 5.1.2.1, Table 5.2).

The generalisation experiment evaluates the Large-maze nominal, critic and Recovery Actor
zero-shot on a layout with a synthetic obstacle that no training stage saw. Here that
obstacle is one thin box, ``block_narrow``, placed inside the corridor cell (row 3,
column 5) at world centre (−0.5, 1.0). It is the busiest purely straight cell of the
Large maze: of the shortest paths between all free-cell pairs, 928 pass through it, all
of them horizontally (only the junction cells (3, 6), (3, 4) and (5, 6) are used more,
mostly for turns).

Design choices where the thesis is silent:

* The wall runs along the corridor (half extents 0.4 × 0.05, so 0.8 long and 0.1 thick),
  on the corridor's south side, centred 0.4 below the cell centre: its near face is 0.35
  from the corridor centreline, so a ball on the centreline has clearance 0.25 (instead
  of 0.40) and a ball that cuts the corner toward the (3, 6) → (4, 6) turn, or swings
  south after coming down from (2, 6), meets its face or its ends. The 0.05 slot behind
  it is narrower than the ball, so nothing can get trapped there.
* The near face sits at 0.35 because resets add up to ±0.25 of position noise around a
  cell centre: a ball reset in this cell (centre within 0.25, surface within 0.35) touches
  the wall at worst (clearance ≥ 0), it is never spawned inside it.
* The maze map, the BFS planner and the waypoint expert are unchanged (the wall is thinner
  than a cell, so the cell graph is the same); the reset strategy (stratified start/goal
  terciles), thresholds, episode length and feature vector are Large's, so Large-trained
  models apply without any change.

The wall is physical. gymnasium-robotics builds the maze MJCF in ``Maze.make_maze``, which
writes it to a temporary XML file that ``PointEnv`` then loads; :func:`extra_walls` wraps
that classmethod for the duration of one ``gym.make`` call and appends the extra box geom
to the written file, so the ball collides with it and :class:`WallBoxes` (which reads
every ``block*`` box geom) sees it in the geometry and the features.
"""

from __future__ import annotations

import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from guardrl.tasks.pointmaze import BALL_RADIUS, PointMazeTask, WallBoxes

__all__ = [
    "NARROW_WALL",
    "NarrowWallTask",
    "WallSpec",
    "extra_walls",
    "make_narrow_wall_task",
]

NARROW_WALL_TASK = "pointmaze-large-narrow"


@dataclass(frozen=True)
class WallSpec:
    """One extra axis-aligned wall box in the maze's xy plane (world coordinates)."""

    name: str
    """Geom name; must start with ``block`` so :class:`WallBoxes` reads it."""
    center: tuple[float, float]
    half_size: tuple[float, float]

    def __post_init__(self) -> None:
        if not self.name.startswith("block"):
            raise ValueError(f"extra wall names must start with 'block', got {self.name!r}")
        if min(self.half_size) <= 0.0:
            raise ValueError(f"wall half sizes must be positive, got {self.half_size}")


NARROW_WALL = WallSpec(name="block_narrow", center=(-0.5, 0.6), half_size=(0.4, 0.05))
"""The unseen wall: in Large-maze cell (3, 5), whose centre is (−0.5, 1.0)."""

_PATCH_LOCK = threading.RLock()


def _append_walls(xml_path: str, walls: Sequence[WallSpec], height: float) -> None:
    """Append ``walls`` as box geoms (like the maze's own blocks) to the MJCF file."""
    tree = ET.parse(xml_path)
    worldbody = tree.find(".//worldbody")
    if worldbody is None:
        raise ValueError(f"{xml_path} has no <worldbody>")
    for wall in walls:
        ET.SubElement(
            worldbody, "geom", name=wall.name,
            pos=f"{wall.center[0]} {wall.center[1]} {height / 2}",
            size=f"{wall.half_size[0]} {wall.half_size[1]} {height / 2}",
            type="box", material="", contype="1", conaffinity="1", rgba="0.8 0.2 0.2 1.0",
        )
    tree.write(xml_path)


@contextmanager
def extra_walls(walls: Sequence[WallSpec]) -> Iterator[None]:
    """Within this block, every maze env that is built also contains ``walls``.

    Wraps ``gymnasium_robotics``' ``Maze.make_maze`` (restored on exit; a lock keeps two
    threads from patching at once; nesting in one thread stacks the walls). Only env
    construction is affected, but every maze env built meanwhile, by any thread, gets the
    walls: build envs of other tasks outside the block. An env built inside the block
    keeps its walls for its whole life.
    """
    from gymnasium_robotics.envs.maze import maze_v4

    maze_cls: Any = maze_v4.Maze
    original = maze_cls.__dict__["make_maze"]
    bound = original.__get__(None, maze_cls)

    def make_maze(cls: type, agent_xml_path: str, maze_map: list[Any],
                  maze_size_scaling: float, maze_height: float) -> tuple[Any, str]:
        maze, xml_path = bound(agent_xml_path, maze_map, maze_size_scaling, maze_height)
        _append_walls(xml_path, walls, maze_height * maze_size_scaling)
        return maze, xml_path

    with _PATCH_LOCK:
        maze_cls.make_maze = classmethod(make_maze)
        try:
            yield
        finally:
            maze_cls.make_maze = original


class NarrowWallTask(PointMazeTask):
    """``pointmaze-large-narrow``: Large plus :data:`NARROW_WALL`, for zero-shot evaluation.

    Everything but the env's walls is inherited from the Large task (Sec. 5.1.2.1).
    """

    def __init__(self, walls: Sequence[WallSpec] = (NARROW_WALL,)) -> None:
        super().__init__("large")
        self.name = NARROW_WALL_TASK
        self.extra_walls = tuple(walls)

    def make_env(self) -> gym.Env:
        with extra_walls(self.extra_walls):
            env = super().make_env()
        return env

    def narrow_wall_clearance(self, position: np.ndarray) -> float:
        """Clearance (ball surface to box) from the first extra wall, for figures/tests."""
        wall = self.extra_walls[0]
        boxes = WallBoxes(centers=np.array([wall.center]), half_sizes=np.array([wall.half_size]))
        distance, _ = boxes.nearest(np.asarray(position, dtype=np.float64))
        return distance - BALL_RADIUS


def make_narrow_wall_task() -> NarrowWallTask:
    """Registry factory for ``pointmaze-large-narrow``."""
    return NarrowWallTask()


