"""A task of one's own: the maze-map example (examples/custom_maze/ring.json) is validated,
registered, solved by the expert and run through every pipeline stage by the CLI, on the
real simulator at tiny budgets."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import guardrl.tasks as tasks_module
from guardrl.cli import main
from guardrl.errors import ConfigError, InvalidInputError
from guardrl.evaluation.rollout import run_episode
from guardrl.tasks import custom_maze, make_task, task_names
from guardrl.tasks.custom_maze import (
    MazeMapSpec,
    MazeMapTask,
    load_maze_map,
    register_maze_map,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "custom_maze" / "ring.json"
RING = "pointmaze-ring"


@pytest.fixture(scope="module", autouse=True)
def _restore_registry() -> Iterator[None]:
    """Leave the task registry as this module found it (other tests list the tasks), and
    train the tiny networks on one thread (two threads on busy cores are several times
    slower here)."""
    task_names()  # load the built-ins before the snapshot
    registry, registered = dict(tasks_module._REGISTRY), dict(custom_maze._REGISTERED)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    tasks_module._REGISTRY.clear()
    tasks_module._REGISTRY.update(registry)
    custom_maze._REGISTERED.clear()
    custom_maze._REGISTERED.update(registered)


def _write(tmp_path: Path, data: Any, name: str = "maze.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _wall_centres(maze_map: list[list[Any]]) -> set[tuple[float, float]]:
    """Centres of the map's wall cells in world coordinates (cells 1 × 1, maze centred)."""
    height, width = len(maze_map), len(maze_map[0])
    return {(round(j + 0.5 - width / 2, 6), round(height / 2 - (i + 0.5), 6))
            for i, row in enumerate(maze_map) for j, cell in enumerate(row) if cell == 1}


def test_example_loads_and_the_env_has_its_walls() -> None:
    spec = load_maze_map(EXAMPLE)
    raw = json.loads(EXAMPLE.read_text())
    assert spec.name == RING and spec.max_episode_steps == raw["max_episode_steps"]
    assert spec.grid == raw["maze_map"]
    task = MazeMapTask(spec)
    assert task.name == RING and not task.stratified
    assert task.env_kwargs["maze_map"] == raw["maze_map"]
    env = task.make_env()
    try:
        assert env.unwrapped.maze.maze_map == raw["maze_map"]  # type: ignore[attr-defined]
        walls = task.walls(env)
        got = {(round(float(x), 6), round(float(y), 6)) for x, y in walls.centers}
        assert got == _wall_centres(raw["maze_map"])
        np.testing.assert_allclose(walls.half_sizes, 0.5)
        free = {(i, j) for i, row in enumerate(raw["maze_map"])
                for j, cell in enumerate(row) if cell != 1}
        assert set(task.planner(env).free_cells) == free
        starts = set()
        for seed in range(6):  # uniform resets: start and goal in free cells, seed-determined
            obs, _ = task.reset(env, seed)
            again, _ = task.reset(env, seed)
            np.testing.assert_array_equal(obs["observation"], again["observation"])
            start = task.planner(env).cell_of(obs["observation"][:2])
            assert start in free and task.planner(env).cell_of(obs["desired_goal"]) in free
            starts.add(start)
            assert task.features(task.geometry(env, obs)).shape == (task.feature_dim,)
        assert len(starts) > 1
        for seed in range(3):  # the scripted expert solves the example
            metrics = run_episode(task, env, task.expert(env), seed=seed)
            assert metrics.task_success and metrics.steps < spec.max_episode_steps
    finally:
        env.close()


RECT = [[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1, 1]]


@pytest.mark.parametrize(("maze_map", "error", "message"), [
    ([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1]], InvalidInputError, "must be rectangular"),
    ([[1, 1, 1, 1], [1, 2, 0, 1], [1, 1, 1, 1]], InvalidInputError,
     r"maze_map\[1\]\[1\]: expected 0 \(free\), 1 \(wall\), 'g'"),
    ([[1, 1, 1, 1], [1, True, 0, 1], [1, 1, 1, 1]], InvalidInputError, "got True"),
    ([[1, 1, 1, 1], [1, 0, 0, 0], [1, 1, 1, 1]], InvalidInputError,
     r"maze_map\[1\]\[3\] is on the border and must be a wall"),
    ([[1, 1, 1, 1], [1, 0, 1, 1], [1, 1, 1, 1]], InvalidInputError, "at least two free cells"),
    ([[1, 1, 1, 1, 1], [1, 0, 1, 0, 1], [1, 1, 1, 1, 1]], InvalidInputError,
     r"cell \(1, 3\) is cut off"),
    ([[1, 1, 1, 1], [1, "c", "g", 1], [1, 1, 1, 1]], InvalidInputError,
     "only reset cell and also a goal cell"),
    ([[1, 1], [1, 1]], InvalidInputError, r"at least 3 × 3"),
    ("1111", InvalidInputError, "expected a non-empty list of rows"),
])
def test_bad_maps_say_what_was_expected(tmp_path: Path, maze_map: Any, error: type[Exception],
                                        message: str) -> None:
    path = _write(tmp_path, {"name": "pointmaze-bad", "maze_map": maze_map})
    with pytest.raises(error, match=message):
        load_maze_map(path)
    with pytest.raises(error, match=message):
        MazeMapSpec(name="pointmaze-bad", maze_map=maze_map)


@pytest.mark.parametrize(("content", "message"), [
    ({"name": "ring", "maze_map": RECT}, "expected 'pointmaze-' followed by"),
    ({"name": "pointmaze-../x", "maze_map": RECT}, "expected 'pointmaze-' followed by"),
    ({"name": "pointmaze-a", "maze_map": RECT, "max_episode_steps": 0},
     "max_episode_steps: expected a positive integer, got 0"),
    ({"name": "pointmaze-a", "maze_map": RECT, "max_steps": 5}, r"unknown keys \['max_steps'\]"),
    ({"maze_map": RECT}, r"missing keys \['name'\]"),
    ([RECT], "expected a JSON object"),
    ("{not json", "is not valid JSON"),
])
def test_bad_files_say_what_was_expected(tmp_path: Path, content: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_maze_map(_write(tmp_path, content))


def test_register_rejects_taken_names_and_missing_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="'pointmaze-medium' is already taken"):
        register_maze_map(_write(tmp_path, {"name": "pointmaze-medium", "maze_map": RECT}))
    with pytest.raises(ConfigError, match="does not exist"):
        register_maze_map(tmp_path / "missing.json")
    assert register_maze_map(EXAMPLE) == RING
    assert register_maze_map(EXAMPLE) == RING  # a maze-map task may be registered again
    assert RING in task_names() and "pointmaze-medium" in task_names()
    assert isinstance(make_task(RING), MazeMapTask)
    assert type(make_task("pointmaze-medium")).__name__ == "PointMazeTask"


def test_registering_first_keeps_the_builtin_tasks(monkeypatch: pytest.MonkeyPatch) -> None:
    """A registration before any lookup (a fresh process) must not hide the built-ins."""
    monkeypatch.setattr(tasks_module, "_REGISTRY", {})
    monkeypatch.setattr(tasks_module, "_builtin_loaded", False)
    spec = MazeMapSpec(name="pointmaze-mine", maze_map=RECT)
    tasks_module.register(spec.name, lambda: MazeMapTask(spec))
    assert {"pointmaze-mine", "pointmaze-medium", "pointmaze-large"} <= set(task_names())
    assert make_task("pointmaze-mine").name == "pointmaze-mine"


def test_cli_maze_map_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _write(tmp_path, {"name": "pointmaze-bad", "maze_map": [[0]]})
    assert main(["tasks", "--maze-map", str(bad)]) == 1
    assert "error: maze map file" in capsys.readouterr().err
    assert main(["collect", RING, "--maze-map"]) == 2
    assert "--maze-map expects a maze-map file" in capsys.readouterr().err
    assert main(["tasks", f"--maze-map={EXAMPLE}"]) == 0
    assert RING in capsys.readouterr().out.split()


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    """``guardrl ARGV --maze-map EXAMPLE`` in-process; its printed JSON summary."""
    capsys.readouterr()
    assert main([*argv, "--maze-map", str(EXAMPLE)]) == 0
    summary: dict[str, Any] = json.loads(capsys.readouterr().out)
    return summary


def test_every_stage_runs_on_the_example_through_the_cli(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # a default path left in would write here, not in the repo
    run, results = tmp_path / "run", tmp_path / "results"
    common = ["--run-dir", str(run), "--no-progress"]
    maze_map = json.loads(EXAMPLE.read_text())["maze_map"]

    collected = _run(capsys, "collect", RING, *common, "--collect.steps", "600",
                     "--collect.episode-steps", "150")
    assert collected["transitions"] == 600 and 0.0 < collected["hard_rate"] < 1.0
    record = json.loads((run / "dataset" / "guardrl.json").read_text())
    assert record["metadata"]["task"] == RING
    assert record["env_kwargs"]["maze_map"] == maze_map  # the dataset knows its maze

    nominal = _run(capsys, "train-nominal", RING, *common, "--bc.demo-episodes", "3",
                   "--bc.epochs", "2", "--eval-episodes", "0", "--results-dir", str(results))
    assert nominal["demo_success_rate"] == 1.0 and (run / "nominal" / "actor.pt").is_file()
    evaluated = _run(capsys, "evaluate-nominal", RING, "--checkpoint",
                     str(run / "nominal" / "actor.pt"), "--episodes", "2",
                     "--results-dir", str(results))
    assert evaluated["episodes"] == 2 and 0.0 <= evaluated["collision_rate"] <= 1.0
    assert (results / RING / "nominal.json").is_file()

    critic = _run(capsys, "train-critic", RING, *common, "--critic.steps", "50",
                  "--critic.hidden-dim", "32", "--no-shuffled-control",
                  "--results-dir", str(results))
    assert 0.0 <= critic["quality"]["critic"]["auroc"] <= 1.0
    assert (run / "critic" / "critic.pt").is_file()
    assert (results / RING / "critic_quality.json").is_file()

    guard = _run(capsys, "train-guard", RING, *common, "--online.total-steps", "300",
                 "--online.update-after", "100", "--online.batch-size", "32",
                 "--online.recovery-pretrain", "5", "--online.checkpoint-every", "100",
                 "--guard.candidates", "16", "--recovery.hidden-dim", "16")
    assert guard["steps"] == 300 and guard["updates"] > 0
    assert (run / "online" / "seed0" / "summary.json").is_file()

    summary = _run(capsys, "evaluate", RING, *common, "--training-seeds", "0",
                   "--episodes", "2", "--methods", "nominal", "guardrail",
                   "--results-dir", str(results))
    written = json.loads((results / RING / "guardrail.json").read_text())
    assert written["task"] == RING and set(written["methods"]) == {"nominal", "guardrail"}
    for method in ("nominal", "guardrail"):
        row = summary["methods"][method]
        assert row["episodes"] == 2
        assert 0.0 <= row["task_success"] <= 1.0 and 0.0 <= row["collision_rate"] <= 1.0
        assert 0 < row["mean_steps"] <= json.loads(EXAMPLE.read_text())["max_episode_steps"]
        assert len(written["per_episode"][method]) == 1  # one list per training seed
        assert len(written["per_episode"][method][0]) == 2
    seeds = {m: [e["seed"] for e in written["per_episode"][m][0]] for m in summary["methods"]}
    assert seeds["nominal"] == seeds["guardrail"]  # identical held-out episodes
    assert all(Path(f).is_file() for f in summary["figures"])
    figure = json.loads((results / RING / "guardrail_figure_data.json").read_text())
    got = {(round(x, 6), round(y, 6)) for x, y in figure["walls"]["centers"]}
    assert got == _wall_centres(maze_map)  # the figures draw this maze's walls
