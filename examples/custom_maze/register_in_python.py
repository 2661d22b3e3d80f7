"""Register a Task subclass of your own from Python, then run any guardrl command on it.

The registry lives in the process, so this script registers the task and then hands its
arguments to the ``guardrl`` command line in the same process:

    python examples/custom_maze/register_in_python.py tasks
    python examples/custom_maze/register_in_python.py collect pointmaze-u-careful \\
        --collect.steps 2000 --run-dir runs/pointmaze-u-careful

The task is a U-shaped maze defined in code, whose scripted expert (the demonstrator of
the behaviour-cloned nominal and the ``task`` behaviour of data collection) drives slower
and does not cut corners. Everything else (geometry, φ(s), thresholds, resets) is
PointMaze's.
"""

from __future__ import annotations

import sys
from typing import Any

from guardrl.cli import main
from guardrl.tasks import register
from guardrl.tasks.custom_maze import MazeMapSpec, MazeMapTask
from guardrl.tasks.pointmaze import WaypointExpert

U_MAZE = MazeMapSpec(
    name="pointmaze-u-careful",
    maze_map=((1, 1, 1, 1, 1),
              (1, "r", 0, 0, 1),
              (1, 1, 1, 0, 1),
              (1, "g", 0, 0, 1),
              (1, 1, 1, 1, 1)),
    max_episode_steps=500,
)


class CarefulUMazeTask(MazeMapTask):
    """The U maze with a slower expert that keeps to the corridor centres."""

    def __init__(self) -> None:
        super().__init__(U_MAZE)

    def expert(self, env: Any) -> WaypointExpert:
        return WaypointExpert(self.planner(env), max_speed=1.0, corner_cut=0.0)


register(U_MAZE.name, CarefulUMazeTask)

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
