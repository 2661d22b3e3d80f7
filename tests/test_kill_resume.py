"""Real interruptions: each long stage is SIGKILLed at a moment when it has written a
checkpoint, then the same command is rerun; it must resume and end with the same kind of
artifacts (and, where the stage is deterministic, the same artifacts) as an
uninterrupted run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from guardrl.data.dataset import load_dataset
from guardrl.training.critic import load_critic


def _cli(args: list[str]) -> subprocess.Popen[bytes]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "guardrl.cli", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _kill_when(proc: subprocess.Popen[bytes], path: Path, timeout: float = 120.0) -> None:
    start = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, f"finished before {path.name} appeared: {proc.stderr}"
        assert time.monotonic() - start < timeout, f"{path} never appeared"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def _finish(args: list[str]) -> None:
    proc = _cli(args)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-2000:]


@pytest.mark.slow  # ~20 s; `make test-all`
def test_killed_collection_resumes_to_the_same_dataset(tmp_path: Path) -> None:
    args = ["collect", "pointmaze-medium", "--collect.steps", "45000", "--no-progress"]
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = _cli([*args, "--run-dir", str(killed)])
    _kill_when(proc, killed / "collect_partial.pt")
    assert not (killed / "dataset").exists()
    _finish([*args, "--run-dir", str(killed)])
    assert not (killed / "collect_partial.pt").exists()
    _finish([*args, "--run-dir", str(clean)])
    a, b = load_dataset(killed / "dataset"), load_dataset(clean / "dataset")
    assert len(a) == len(b) == 45000
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.soft, b.soft)


@pytest.mark.slow  # 20+ s; `make test-all`
def test_killed_critic_training_resumes(tiny_run: Path, tmp_path: Path) -> None:
    args = ["train-critic", "pointmaze-medium", "--critic.steps", "3000",
            "--critic.hidden-dim", "32", "--critic.batch-size", "64", "--no-shuffled-control",
            "--results-dir", "None", "--no-progress"]
    runs = {}
    for name in ("killed", "clean"):
        runs[name] = tmp_path / name
        shutil.copytree(tiny_run / "dataset", runs[name] / "dataset")
    proc = _cli([*args, "--run-dir", str(runs["killed"])])
    _kill_when(proc, runs["killed"] / "critic" / "critic_training.pt")
    step = torch.load(runs["killed"] / "critic" / "critic_training.pt",
                      weights_only=True)["updates"]
    assert 0 < step < 3000
    _finish([*args, "--run-dir", str(runs["killed"])])
    _finish([*args, "--run-dir", str(runs["clean"])])
    assert not (runs["killed"] / "critic" / "critic_training.pt").exists()
    resumed, _ = load_critic(runs["killed"] / "critic" / "critic.pt")
    fresh, _ = load_critic(runs["clean"] / "critic" / "critic.pt")
    phi, a = torch.randn(64, 7), torch.rand(64, 2) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(resumed.hard_risk(phi, a), fresh.hard_risk(phi, a))


@pytest.mark.slow  # ~10 s; `make test-all`
def test_killed_online_learning_resumes(tiny_guard_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    for part in ("dataset", "nominal", "critic"):
        shutil.copytree(tiny_guard_run / part, run / part)
    args = ["train-guard", "pointmaze-medium", "--run-dir", str(run), "--online.seed", "5",
            "--online.total-steps", "1500", "--online.update-after", "100",
            "--online.batch-size", "32", "--online.checkpoint-every", "1",
            "--online.recovery-pretrain", "5", "--guard.candidates", "16",
            "--recovery.hidden-dim", "16", "--no-progress"]
    checkpoint = run / "online" / "seed5" / "checkpoint.pt"
    _kill_when(_cli(args), checkpoint)
    saved = torch.load(checkpoint, weights_only=True)["counters"]["step"]
    _finish(args)
    summary = json.loads((run / "online" / "seed5" / "summary.json").read_text())
    assert summary["steps"] == 1500
    history = torch.load(checkpoint, weights_only=True)["history"]
    assert history[0]["step"] <= saved  # the episodes before the kill were kept
