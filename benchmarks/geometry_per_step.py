"""Per-step cost of the PointMaze adapter's geometry, outside the guard's decision.

Times, on states of real nominal rollouts (one thread): the nearest-wall query
(``WallBoxes.nearest``), the first wall on the velocity ray (``WallBoxes.first_hit``, the
imminent-obstacle view's input), the whole ``PointMazeTask.geometry`` and
``imminent_view`` (with the task's look-ahead and corner clearance). Prints the median
and p99 in microseconds per call::

    OMP_NUM_THREADS=1 python benchmarks/geometry_per_step.py pointmaze-large
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from guardrl.runtime.step import imminent_view
from guardrl.tasks import make_task
from guardrl.tasks.pointmaze import BALL_RADIUS


def _time(fn: Any, args: list[tuple[Any, ...]], repeats: int) -> dict[str, float]:
    samples = []
    for _ in range(repeats):
        for a in args:
            start = time.perf_counter_ns()
            fn(*a)
            samples.append(time.perf_counter_ns() - start)
    us = np.asarray(samples, dtype=np.float64) / 1e3
    return {"median_us": round(float(np.median(us)), 2),
            "p99_us": round(float(np.percentile(us, 99)), 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task", nargs="?", default="pointmaze-large")
    parser.add_argument("--states", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    task = make_task(args.task)
    env = task.make_env()
    expert = task.expert(env)
    obs, _ = task.reset(env, 900_000_000)
    observations = []
    while len(observations) < args.states:  # states along the scripted expert's runs
        observations.append(obs)
        obs, _, terminated, truncated, _ = env.step(expert(obs))
        if terminated or truncated:
            obs, _ = task.reset(env, 900_000_000 + len(observations))
    walls = task.walls(env)
    points = [(np.asarray(o["observation"][:2]),) for o in observations]
    rays = [(np.asarray(o["observation"][:2]), np.asarray(o["observation"][2:4]), BALL_RADIUS)
            for o in observations]
    geometries = [task.geometry(env, o) for o in observations]
    result = {
        "task": task.name, "walls": len(walls.centers), "states": len(observations),
        "nearest": _time(walls.nearest, points, args.repeats),
        "first_hit": _time(walls.first_hit, rays, args.repeats),
        "geometry": _time(lambda o: task.geometry(env, o), [(o,) for o in observations],
                          args.repeats),
        "imminent_view": _time(imminent_view, [(g, task.obstacle_lookahead,
                                                task.corner_clearance) for g in geometries],
                               args.repeats),
        "with_ahead": sum(g.ahead is not None for g in geometries) / len(geometries),
    }
    env.close()
    print(json.dumps(result, indent=1))  # noqa: T201
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
