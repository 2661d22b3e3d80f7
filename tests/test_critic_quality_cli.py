"""``guardrl critic-quality``: re-report a trained critic's held-out quality without
retraining it, the same report ``guardrl train-critic`` writes, and clear errors that touch
nothing when the checkpoint or the dataset is missing."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from guardrl.cli import main
from guardrl.errors import ArtifactError
from guardrl.experiments import pipeline, presets

TASK = "pointmaze-medium"
REPORT_KEYS = {"checkpoint", "train_transitions", "heldout_transitions", "event_horizon",
               "wall_clock_seconds", "quality"}


@pytest.fixture(scope="module")
def trained(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A run folder with ``tiny_run``'s dataset and a tiny critic + shuffled control, whose
    train-critic report went to the returned results folder."""
    root = tmp_path_factory.mktemp("critic_quality")
    run_dir, results = root / "run", root / "results"
    shutil.copytree(tiny_run / "dataset", run_dir / "dataset")
    stage = presets.critic_stage(TASK)
    pipeline.run_train_critic(replace(
        stage, run_dir=run_dir, progress=False, results_dir=results, holdout_fraction=0.3,
        critic=replace(stage.critic, steps=60, hidden_dim=32, batch_size=64, seed=3)))
    return run_dir, results


def _same_numbers(a: dict, b: dict) -> bool:  # NaN-aware (auroc_from_safe may be NaN)
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_rereport_equals_what_train_critic_wrote(trained: tuple[Path, Path], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    run_dir, results = trained
    written = json.loads((results / TASK / "critic_quality.json").read_text())
    in_run = json.loads((run_dir / "critic" / "quality.json").read_text())
    assert set(written["quality"]) == {"critic", "shuffled"}

    assert main(["critic-quality", TASK, "--run-dir", str(run_dir),
                 "--results-dir", str(tmp_path)]) == 0
    capsys.readouterr()
    again = json.loads((tmp_path / TASK / "critic_quality.json").read_text())
    assert set(again) == set(written) and REPORT_KEYS <= set(again)
    assert again["protocol"] == "critic_quality" and again["task"] == TASK
    for key in ("checkpoint", "train_transitions", "heldout_transitions", "event_horizon"):
        assert again[key] == written[key], key  # the recorded holdout 0.3 and seed 3
    assert _same_numbers(again["quality"], written["quality"])
    assert (tmp_path / TASK / "critic_quality.md").is_file()
    rewritten = json.loads((run_dir / "critic" / "quality.json").read_text())
    assert set(rewritten) == set(in_run) == REPORT_KEYS
    assert _same_numbers(rewritten["quality"], in_run["quality"])


def test_missing_checkpoint_or_dataset_names_it_and_touches_nothing(
        trained: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    run_dir, _ = trained
    results = tmp_path / "results"
    (results / TASK).mkdir(parents=True)
    existing = results / TASK / "critic_quality.json"
    existing.write_text('{"earlier": "report"}\n')

    no_critic = tmp_path / "no_critic"
    shutil.copytree(run_dir / "dataset", no_critic / "dataset")
    stage = replace(presets.critic_quality_stage(TASK), run_dir=no_critic, results_dir=results)
    missing = no_critic / "critic" / "critic.pt"
    with pytest.raises(ArtifactError, match=re.escape(str(missing))):
        pipeline.run_critic_quality(stage)
    assert main(["critic-quality", TASK, "--run-dir", str(no_critic),
                 "--results-dir", str(results)]) == 1
    assert str(missing) in capsys.readouterr().err
    assert not (no_critic / "critic").exists()

    no_data = tmp_path / "no_data"
    shutil.copytree(run_dir / "critic", no_data / "critic")
    before = (no_data / "critic" / "quality.json").read_bytes()
    with pytest.raises(ArtifactError, match=re.escape(str(no_data / "dataset"))):
        pipeline.run_critic_quality(replace(stage, run_dir=no_data))
    assert (no_data / "critic" / "quality.json").read_bytes() == before
    assert existing.read_text() == '{"earlier": "report"}\n'
    assert sorted(p.name for p in (results / TASK).iterdir()) == ["critic_quality.json"]
