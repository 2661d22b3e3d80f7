"""Smoke runs of every PointMaze stage on the real simulator at tiny budgets, plus the
errors users see for bad input and the guarantee that a crash loses no artifact."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from guardrl.cli import main
from guardrl.data.collect import CollectConfig, collect
from guardrl.data.dataset import load_dataset, load_episodes, save_dataset
from guardrl.data.labels import compute_labels
from guardrl.errors import ConfigError, InvalidInputError
from guardrl.experiments import pipeline, presets, reproduce, stages
from guardrl.nominal.bc import load_nominal, make_nominal
from guardrl.tasks import make_task
from guardrl.training.critic import load_critic


def _critic_stage(run_dir: Path, results: Path | None = None) -> stages.CriticStage:
    stage = presets.critic_stage("pointmaze-medium")
    return replace(stage, run_dir=run_dir, progress=False, results_dir=results,
                   critic=replace(stage.critic, steps=60, hidden_dim=32, batch_size=64))


@pytest.mark.parametrize("task_name", ["pointmaze-medium", "pointmaze-large"])
def test_collect_round_trips_through_minari(task_name: str, tmp_path: Path) -> None:
    task = make_task(task_name)
    episodes, scale = collect(task, CollectConfig(steps=600, episode_steps=120, seed=3),
                              progress=False)
    assert sum(len(e) for e in episodes) == 600
    env = task.make_env()
    save_dataset(tmp_path / "ds", episodes, env_id=task.env_id, env_kwargs=task.env_kwargs,
                 observation_space=env.observation_space, action_space=env.action_space,
                 metadata={"potential_scale": scale})
    loaded, meta = load_episodes(tmp_path / "ds")
    assert meta["metadata"]["potential_scale"] == scale
    for a, b in zip(episodes, loaded, strict=True):
        assert a.behaviour == b.behaviour
        np.testing.assert_array_equal(a.actions, b.actions)
        for key in a.observations:
            np.testing.assert_array_equal(a.observations[key], b.observations[key])
        for key, value in a.safety.items():
            assert b.safety[key].dtype == value.dtype
            np.testing.assert_array_equal(b.safety[key], value)
    # stored labels are exactly the label functions applied to the stored geometry
    first = loaded[0].safety
    starts = np.zeros(len(first["clearance"]), dtype=bool)
    starts[0] = True
    labels = compute_labels(first["clearance"], first["velocity"], first["away"], starts,
                            presets.label_config(task_name), scale)
    np.testing.assert_array_equal(labels.hard, first["hard"])
    np.testing.assert_allclose(labels.soft, first["soft"], rtol=1e-6)
    # φ(s) is the task's feature map of the stored geometry
    np.testing.assert_allclose(first["features"][:, 6],
                               np.minimum(first["clearance"] / 0.5, 1.0), rtol=1e-6)


def test_dataset_has_every_behaviour_and_collisions(tiny_run: Path) -> None:
    data = load_dataset(tiny_run / "dataset")
    comp = data.composition()
    assert comp["transitions"] == 1500
    assert 0.0 < comp["hard_rate"] < 1.0
    assert set(data.behaviour_names) <= {"task", "random", "avoid", "seek"}
    composition = json.loads((tiny_run / "dataset" / "composition.json").read_text())
    assert composition["hard_rate"] == pytest.approx(comp["hard_rate"])
    assert (tiny_run / "dataset" / "command.txt").exists()


def test_train_critic_writes_checkpoints_and_quality(tiny_run: Path, tmp_path: Path) -> None:
    summary = pipeline.run_train_critic(_critic_stage(tiny_run, tmp_path / "results"))
    quality = summary["quality"]
    assert set(quality) == {"critic", "shuffled"}
    for q in quality.values():
        assert 0.0 <= q["auroc"] <= 1.0
        assert 0.0 <= q["ece"] <= 1.0
    critic, extra = load_critic(tiny_run / "critic" / "critic.pt")
    assert extra["labels"] == "critic"
    with torch.no_grad():
        risk = critic.hard_risk(torch.zeros(4, 7), torch.zeros(4, 2))
    assert risk.shape == (4,) and bool(torch.all((risk >= 0) & (risk <= 1)))
    result = json.loads((tmp_path / "results" / "pointmaze-medium" /
                         "critic_quality.json").read_text())
    assert result["protocol"] == "critic_quality" and "git_commit" in result
    assert (tmp_path / "results" / "pointmaze-medium" / "critic_quality.md").exists()
    config = json.loads((tiny_run / "critic" / "config.json").read_text())
    assert config["critic"]["hard_discount"] == 0.90


def test_train_nominal_and_evaluate(tiny_run: Path, tmp_path: Path) -> None:
    summary = pipeline.evaluate_nominal("pointmaze-medium", tiny_run / "nominal" / "actor.pt",
                                        episodes=2, results_dir=tmp_path, progress=False)
    assert summary["episodes"] == 2
    assert 0.0 <= summary["collision_rate"] <= 1.0
    result = json.loads((tmp_path / "pointmaze-medium" / "nominal.json").read_text())
    assert set(result["methods"]) == {"nominal"}
    assert len(result["per_episode"]["nominal"]) == 2


def test_nominal_is_deterministic_and_samples(tiny_run: Path) -> None:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    actor, meta = load_nominal(tiny_run / "nominal" / "actor.pt")
    assert meta["task"] == "pointmaze-medium"
    policy = make_nominal(task, env, actor)
    obs, _ = task.reset(env, 5)
    np.testing.assert_array_equal(policy(obs), policy(obs))
    rng = np.random.default_rng(0)
    samples = np.array([policy.sample(obs, rng) for _ in range(20)])
    assert samples.std(axis=0).min() > 0
    assert np.all(np.abs(samples) <= 1.0)
    assert all(not p.requires_grad for p in policy.actor.parameters())  # frozen


def test_nominal_rejects_nan_and_wrong_shape(tiny_run: Path) -> None:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    actor, _ = load_nominal(tiny_run / "nominal" / "actor.pt")
    policy = make_nominal(task, env, actor)
    obs, _ = task.reset(env, 0)
    bad = {**obs, "observation": np.array([np.nan, 0.0, 0.0, 0.0])}
    with pytest.raises(InvalidInputError, match=r"\['observation'\]: expected finite"):
        policy(bad)
    short = {**obs, "observation": np.zeros(3)}
    with pytest.raises(InvalidInputError, match=r"expected shape \(4,\), got \(3,\)"):
        policy(short)
    with pytest.raises(InvalidInputError, match="expected a dict"):
        task.geometry(env, np.zeros(4))


def test_cli_errors_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["collect", "pointmaze-tiny"]) == 1
    assert "unknown task 'pointmaze-tiny'" in capsys.readouterr().err
    assert main(["train-critic", "pointmaze-medium", "--run-dir", str(tmp_path / "none"),
                 "--no-progress"]) == 1
    assert "no dataset at" in capsys.readouterr().err
    assert main(["evaluate-nominal", "pointmaze-medium", "--checkpoint",
                 str(tmp_path / "missing.pt")]) == 1
    assert "no nominal checkpoint" in capsys.readouterr().err
    assert main(["frobnicate"]) == 2
    assert "unknown command" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["collect", "pointmaze-medium", "--collect.stepz", "5"])
    assert "stepz" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["collect", "pointmaze-medium", "--collect.steps", "0"])
    captured = capsys.readouterr()
    assert "collect.steps must be ≥ 1, got 0" in captured.err + captured.out


def test_bad_config_values_raise() -> None:
    with pytest.raises(ConfigError, match="shares"):
        CollectConfig(shares=(1.0, 0.0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="feature_dim"):
        pipeline.run_train_critic(replace(_critic_stage(Path("unused")),
                                          critic=replace(presets.critic_config(
                                              "pointmaze-medium"), feature_dim=9)))


def test_crash_during_collection_keeps_the_earlier_dataset(
        tiny_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = load_dataset(tiny_run / "dataset")
    calls = {"n": 0}
    real = pipeline.collect

    def crashing(*args, **kwargs):  # type: ignore[no-untyped-def]
        def on_episode(_episode):  # type: ignore[no-untyped-def]
            calls["n"] += 1
            if calls["n"] == 3:
                raise KeyboardInterrupt
        return real(*args, **kwargs, on_episode=on_episode)

    monkeypatch.setattr(pipeline, "collect", crashing)
    col = presets.collect_stage("pointmaze-medium")
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_collect(replace(col, run_dir=tiny_run, progress=False,
                                     collect=replace(col.collect, steps=5000, seed=9)))
    after = load_dataset(tiny_run / "dataset")
    np.testing.assert_array_equal(before.features, after.features)
    np.testing.assert_array_equal(before.soft, after.soft)


def test_crash_during_critic_training_keeps_the_earlier_checkpoint(
        tiny_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    stage = _critic_stage(tiny_run)
    pipeline.run_train_critic(stage)
    path = tiny_run / "critic" / "critic.pt"
    before = path.read_bytes()

    def crash(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline.CriticTrainer, "fit", crash)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_train_critic(stage)
    assert path.read_bytes() == before
    load_critic(path)


def test_reproduce_skips_done_stages_and_keeps_their_wall_times(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The orchestration of ``guardrl reproduce`` (each stage replaced by a stand-in that
    writes the artifact reproduce checks for): a second run skips the done stages, and its
    reproduce.json still reports what they cost when they ran (the stage ledger)."""
    import time

    run_dir, results = tmp_path / "run", tmp_path / "results"
    ran: list[str] = []

    def artifact(rel: str, text: str = "{}") -> Any:
        def stage(arg: Any) -> dict[str, Any]:
            ran.append(rel)
            time.sleep(0.2 if rel.startswith("dataset") else 0.0)
            path = run_dir / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            return {}
        return stage

    monkeypatch.setattr(pipeline, "run_collect", artifact("dataset/guardrl.json"))
    monkeypatch.setattr(pipeline, "run_train_nominal", artifact("nominal/actor.pt"))
    monkeypatch.setattr(pipeline, "run_train_critic", artifact("critic/critic.pt"))
    monkeypatch.setattr(pipeline, "run_train_guard",
                        artifact("online/seed0/summary.json", '{"steps": 50}'))
    monkeypatch.setattr(pipeline, "run_calibrate_triggers",
                        artifact("online/seed0/triggers.json"))
    monkeypatch.setattr(pipeline, "run_evaluate", lambda arg: ran.append("evaluate") or {
        "results": "r.json", "figures": [], "methods": {}})
    monkeypatch.setattr(pipeline, "run_bench_latency", lambda arg: ran.append("latency"))
    stage = stages.ReproduceStage(task="pointmaze-medium", run_dir=run_dir,
                                    training_seeds=(0,), online_steps=50, episodes=2,
                                    results_dir=results, progress=False)
    first = reproduce.run_reproduce(stage)
    assert len(ran) == 7 and "online/seed0/triggers.json" in ran  # PointMaze calibrates
    assert set(first["stage_seconds"]) == set(first["recorded_stage_seconds"])
    assert first["recorded_stage_seconds"]["collect"] >= 0.2

    ran.clear()
    second = reproduce.run_reproduce(stage)
    assert ran == ["evaluate", "latency"]
    assert set(second["stage_seconds"]) == {"evaluate", "bench-latency"}
    assert second["recorded_stage_seconds"]["collect"] == first["recorded_stage_seconds"]["collect"]
    assert {"train-nominal", "train-critic", "train-guard seed 0", "calibrate-triggers"} <= set(
        second["recorded_stage_seconds"])
    written = json.loads((results / "pointmaze-medium" / "reproduce.json").read_text())
    assert written["recorded_total_seconds"] == second["recorded_total_seconds"] >= 0.2

    (run_dir / reproduce.STAGE_LEDGER).write_text("[1, 2")
    with pytest.raises(ConfigError, match="reproduce_stages.json: unreadable stage ledger"):
        reproduce.run_reproduce(stage)
    assert json.loads((results / "pointmaze-medium" / "reproduce.json").read_text()) == written
