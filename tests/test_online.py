"""Online guardrail learning and evaluation on the real PointMaze at tiny budgets:
artifacts, resumption after an interruption, frozen nominal, variants as switches."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from guardrl.cli import main
from guardrl.experiments import artifacts, pipeline, presets, robustness
from guardrl.nominal.bc import load_nominal
from guardrl.runtime.records import Tier
from guardrl.training.online import OnlineLearner
from tests.conftest import tiny_online_stage


def test_online_run_writes_the_guard_artifacts(tiny_guard_run: Path) -> None:
    out = tiny_guard_run / "online" / "seed0"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 300
    assert summary["updates"] == (300 - 100) // 5 + 1
    for name in ("checkpoint.pt", "critic.pt", "recovery.pt", "guard.json", "config.json",
                 "command.txt", "metrics.csv"):
        assert (out / name).is_file(), name


def test_interrupted_online_run_resumes_from_its_checkpoint(
        tiny_guard_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    stage = tiny_online_stage(tiny_guard_run, total_steps=1300, seed=1)
    stage = replace(stage, online=replace(stage.online, checkpoint_every=1))  # type: ignore
    real = OnlineLearner.run_episode
    episodes = {"n": 0}

    def interrupted(self, on_step):  # type: ignore[no-untyped-def]
        episodes["n"] += 1
        if episodes["n"] < 2:
            return real(self, on_step)
        steps = {"n": 0}

        def step() -> None:  # killed 20 steps into the second episode
            on_step()
            steps["n"] += 1
            if steps["n"] == 20:
                raise KeyboardInterrupt

        return real(self, step)

    monkeypatch.setattr(OnlineLearner, "run_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_train_guard(stage)  # type: ignore[arg-type]
    checkpoint = tiny_guard_run / "online" / "seed1" / "checkpoint.pt"
    saved = torch.load(checkpoint, weights_only=True)
    assert saved["counters"]["episode"] == 1  # the first episode's end was checkpointed
    first_episode_steps = saved["counters"]["step"]
    monkeypatch.setattr(OnlineLearner, "run_episode", real)
    summary = pipeline.run_train_guard(stage)  # type: ignore[arg-type]
    assert summary["steps"] == 1300
    history = torch.load(checkpoint, weights_only=True)["history"]
    assert history[0]["step"] == first_episode_steps  # resumed, not restarted
    assert history[-1]["step"] == 1300


def test_nominal_is_never_updated(tiny_guard_run: Path) -> None:
    before, _ = load_nominal(tiny_guard_run / "nominal" / "actor.pt")
    pipeline.run_train_guard(tiny_online_stage(tiny_guard_run, total_steps=150, seed=2))
    after, _ = load_nominal(tiny_guard_run / "nominal" / "actor.pt")
    for a, b in zip(before.state_dict().values(), after.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_evaluate_rows_share_seeds_and_variants_are_switches(tiny_guard_run: Path,
                                                             tmp_path: Path) -> None:
    stage = replace(presets.evaluate_stage("pointmaze-medium"), run_dir=tiny_guard_run,
                    training_seeds=(0,), episodes=2, results_dir=tmp_path, progress=False)
    summary = pipeline.run_evaluate(stage)
    result = json.loads(Path(summary["results"]).read_text())
    assert set(result["methods"]) == {"nominal", "guardrail", "soft_only", "recovery_only",
                                      "guardrail_uncalibrated", "soft_only_uncalibrated",
                                      "guardrail_settled_release",
                                      "recovery_only_settled_release", "guardrail_nearest",
                                      "guardrail_corner0", "guardrail_trust0.5",
                                      "soft_only_trust0.5"}
    seeds = {m: [e["seed"] for e in eps[0]] for m, eps in result["per_episode"].items()}
    assert len({tuple(s) for s in seeds.values()}) == 1
    assert all(e["recovery_steps"] == 0 for e in result["per_episode"]["soft_only"][0])
    assert all(e["soft_accepted"] == 0 for e in result["per_episode"]["recovery_only"][0])
    for figure in summary["figures"]:
        assert Path(figure).stat().st_size > 10_000
    guard = artifacts.load_guard("pointmaze-medium", tiny_guard_run / "online" / "seed0",
                                tiny_guard_run / "critic" / "critic.pt", "soft_only",
                                np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    assert guard.config.recovery is False and guard.config.soft_correction is True
    _, decision = guard.decide(np.zeros(7, dtype=np.float32), np.zeros(2, dtype=np.float32),
                               1.0, -1.0)
    assert decision.tier == Tier.GATED


def test_cli_train_guard_and_evaluate_help(capsys: pytest.CaptureFixture[str]) -> None:
    for command in ("train-guard", "evaluate"):
        with pytest.raises(SystemExit) as info:
            main([command, "pointmaze-medium", "--help"])
        assert info.value.code == 0
    out = capsys.readouterr().out
    assert "--online.total-steps" in out and "--guard.trust-radius" in out
    assert "--training-seeds" in out


def test_missing_guard_gives_a_clear_error(tmp_path: Path) -> None:
    from guardrl.errors import ArtifactError

    with pytest.raises(ArtifactError, match="no trained guard"):
        artifacts.load_guard("pointmaze-medium", tmp_path, tmp_path / "c.pt", "guardrail",
                            np.array([-1.0, -1.0]), np.array([1.0, 1.0]))


def test_export_demo_round_trip(tiny_guard_run: Path, tmp_path: Path) -> None:
    out = artifacts.export_demo("pointmaze-medium", tiny_guard_run, 0, out=tmp_path)
    manifest = json.loads((out / "MANIFEST.json").read_text())
    assert set(manifest["sha256"]) == {"nominal/actor.pt", "critic/critic.pt",
                                       "online/seed0/critic.pt", "online/seed0/recovery.pt",
                                       "online/seed0/guard.json"}
    assert "online" in manifest["commands"]
    stage = replace(presets.evaluate_stage("pointmaze-medium"), run_dir=out, training_seeds=(0,),
                    episodes=1, methods=("nominal", "guardrail"), results_dir=tmp_path / "r",
                    progress=False)
    summary = pipeline.run_evaluate(stage)
    assert set(summary["methods"]) == {"nominal", "guardrail"}


def test_demo_without_artifacts_says_how_to_make_them(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(artifacts, "ARTIFACTS", tmp_path)
    assert main(["demo"]) == 1
    assert "guardrl export-demo pointmaze-medium" in capsys.readouterr().err


def test_narrow_wall_and_perturbed_evaluations_run_zero_shot(tiny_guard_run: Path,
                                                             tmp_path: Path) -> None:
    narrow = replace(presets.evaluate_stage("pointmaze-large-narrow"), run_dir=tiny_guard_run,
                     training_seeds=(0,), episodes=1, methods=("nominal", "guardrail", "dwa"),
                     results_dir=tmp_path, progress=False)
    assert narrow.protocol == "narrow_wall"
    out = pipeline.run_evaluate(narrow)
    assert Path(out["results"]).name == "narrow_wall.json"
    assert set(out["methods"]) == {"nominal", "guardrail", "dwa"}
    perturbed = replace(presets.evaluate_stage("pointmaze-medium"), run_dir=tiny_guard_run,
                        training_seeds=(0,), episodes=2, methods=("nominal", "guardrail"),
                        results_dir=tmp_path, protocol="perturbed", perturb=True,
                        progress=False)
    result = pipeline.run_evaluate(perturbed)["methods"]
    for row in result.values():
        assert "survival_10" in row


def test_robustness_stage_writes_results_table_and_figure(
        tiny_guard_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from guardrl.evaluation import faults

    # one level per fault (the full grid is tests/test_robustness.py's and the benchmark's)
    small = faults.RobustnessLevels(geometry_noise=(0.03,), observation_delay=(2,),
                                    action_noise=(0.3,))
    monkeypatch.setattr(faults.RobustnessLevels, "for_task",
                        classmethod(lambda cls, name, **overrides: small))
    stage = replace(presets.robustness_stage("pointmaze-medium"), run_dir=tiny_guard_run,
                    results_dir=tmp_path, episodes=1, progress=False)
    out = robustness.run_robustness_stage(stage)
    result = json.loads(Path(out["results"]).read_text())
    assert {"clean", "seeker", "random", "intermittent20"} <= set(result["conditions"])
    assert "git_commit" in result and Path(out["figure"]).stat().st_size > 10_000
    assert (tmp_path / "pointmaze-medium" / "robustness.md").read_text().startswith("#")
