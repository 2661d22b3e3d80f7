"""TensorBoard event files beside every training CSV (guardrl.logger): the scalars read back
with TensorBoard's own reader equal the CSV rows, and a resumed run purges the steps it
redoes instead of duplicating them."""

from __future__ import annotations

import csv
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from guardrl.logger import CSVLogger


def read_events(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` as TensorBoard shows the folder (purges applied), by
    its event reader; the reader of ``tensorboard --load_fast=false`` must agree."""
    from tensorboard.backend.event_processing import plugin_event_accumulator
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.util.tensor_util import make_ndarray

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    out = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    server = plugin_event_accumulator.EventAccumulator(str(log_dir), size_guidance={"tensors": 0})
    server.Reload()
    assert {tag: [(e.step, float(make_ndarray(e.tensor_proto))) for e in server.Tensors(tag)]
            for tag in server.Tags()["tensors"]} == out
    return out


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def assert_events_match_csv(log_dir: Path, csv_path: Path, tags: set[str]) -> None:
    """Every CSV column is a tag with the CSV's steps and values (float32 in the events)."""
    events, rows = read_events(log_dir), read_csv(csv_path)
    assert rows and tags <= set(events)
    assert set(events) == set(rows[0]) - {"step"}
    for tag, points in events.items():
        expected = [(int(r["step"]), float(r[tag])) for r in rows if r[tag] != ""]
        assert [s for s, _ in points] == [s for s, _ in expected], tag
        for (_, value), (_, want) in zip(points, expected, strict=True):
            assert math.isfinite(value) and value == pytest.approx(want, rel=1e-6, abs=1e-12)


def test_logger_writes_events_and_a_resumed_logger_purges_redone_steps(tmp_path: Path) -> None:
    path = tmp_path / "metrics.csv"
    with CSVLogger(path) as first:
        for step in (1, 2, 3):
            first(step, {"losses/q": float(step), "charts/collision_rate": 0.5 * step})
    assert first.tensorboard_dir == tmp_path / "tb" / "metrics"
    # as if another process had written it in this very second: a new file named now by this
    # process sorts before it, so the logger must wait for the next second to name its own
    (old,) = (tmp_path / "tb" / "metrics").iterdir()
    old = old.rename(old.with_name(
        f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.99999999.0"))
    with CSVLogger(path) as resumed:  # a rerun after an interruption at step 3
        resumed(2, {"losses/q": 20.0, "charts/collision_rate": 0.25})  # resumed from step 1
        resumed(4, {"losses/q": 40.0, "charts/collision_rate": 0.75})
    files = sorted(p.name for p in (tmp_path / "tb" / "metrics").iterdir())
    assert len(files) == 2 and files[0] == old.name
    events = read_events(tmp_path / "tb" / "metrics")
    assert events["losses/q"] == [(1, 1.0), (2, 20.0), (4, 40.0)]
    assert events["charts/collision_rate"] == [(1, 0.5), (2, 0.25), (4, 0.75)]
    assert_events_match_csv(tmp_path / "tb" / "metrics", path, {"losses/q"})


def test_rewind_in_one_logger_purges_too_and_tensorboard_false_writes_no_events(
        tmp_path: Path) -> None:
    with CSVLogger(tmp_path / "a.csv") as log:
        for step, value in ((10, 1.0), (20, 2.0), (15, 3.0), (30, 4.0)):
            log(step, {"losses/bc_mse": value})
    assert read_events(tmp_path / "tb" / "a")["losses/bc_mse"] == [(10, 1.0), (15, 3.0),
                                                                   (30, 4.0)]
    off = CSVLogger(tmp_path / "b.csv", tensorboard=False)
    off(1, {"losses/q": 1.0})
    assert read_csv(tmp_path / "b.csv") == [{"step": "1", "losses/q": "1.0"}]
    assert not (tmp_path / "tb" / "b").exists()


def test_critic_and_bc_training_write_their_losses_as_events(tmp_path: Path) -> None:
    """The offline critic's trainer and behaviour cloning, each logging to a CSVLogger."""
    from guardrl.nominal.bc import BCConfig, train_bc
    from guardrl.training.critic import CriticTrainer, SafetyCritic
    from tests.test_critic import random_arrays, small_config

    cfg = small_config(batch_size=8, hidden_dim=8)
    with CSVLogger(tmp_path / "critic_metrics.csv") as logger:
        CriticTrainer(SafetyCritic(cfg)).fit(random_arrays(64), steps=12, log_every=5,
                                             log_fn=logger, progress=False)
    assert_events_match_csv(tmp_path / "tb" / "critic_metrics", tmp_path / "critic_metrics.csv",
                            {"losses/q_loss", "losses/v_loss", "charts/hard_risk_mean",
                             "charts/soft_cost_mean", "charts/hard_target_mean"})
    assert [s for s, _ in read_events(tmp_path / "tb" / "critic_metrics")["losses/q_loss"]] == [
        5, 10, 12]

    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(40, 4)).astype(np.float32), rng.uniform(-1, 1, (40, 2))
    with CSVLogger(tmp_path / "nominal" / "metrics.csv") as logger:
        train_bc(obs, act.astype(np.float32), -np.ones(2), np.ones(2),
                 BCConfig(hidden_dim=8, epochs=3, batch_size=16), progress=False, log_fn=logger)
    assert_events_match_csv(tmp_path / "nominal" / "tb" / "metrics",
                            tmp_path / "nominal" / "metrics.csv",
                            {"losses/bc_mse", "losses/bc_nll"})


@pytest.mark.slow
def test_resumed_critic_training_logs_each_step_once(tmp_path: Path) -> None:
    """The resumable critic stage (``fit_resumable``, which logs every 500 updates),
    interrupted after logging step 1000 but before checkpointing it: the rerun redoes 1000
    and the events show it once, with the rerun's values."""
    from guardrl.training.critic import CriticTrainer, SafetyCritic
    from guardrl.training.trainer import fit_resumable
    from tests.test_critic import random_arrays, small_config

    cfg = small_config(steps=1500, batch_size=8, hidden_dim=8)
    arrays, ckpt, csv_path = random_arrays(64), tmp_path / "ckpt.pt", tmp_path / "critic.csv"

    class Interrupt(Exception):
        pass

    def interrupted(step: int, values: dict[str, float]) -> None:
        first(step, values)
        if step == 1000:
            raise Interrupt

    first = CSVLogger(csv_path)
    with pytest.raises(Interrupt):
        fit_resumable(CriticTrainer(SafetyCritic(cfg)), arrays, 0, interrupted, False, ckpt)
    first.close()
    with CSVLogger(csv_path) as resumed:
        fit_resumable(CriticTrainer(SafetyCritic(cfg)), arrays, 0, resumed, False, ckpt)
    tags = {"losses/q_loss", "losses/v_loss", "charts/hard_risk_mean", "charts/soft_cost_mean"}
    assert_events_match_csv(tmp_path / "tb" / "critic", csv_path, tags)
    assert [s for s, _ in read_events(tmp_path / "tb" / "critic")["losses/q_loss"]] == [
        500, 1000, 1500]


def test_importing_guardrl_and_the_logger_does_not_import_tensorboard() -> None:
    code = ("import sys, guardrl, guardrl.logger; "
            "assert not any(m.startswith('tensorboard') for m in sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_pipeline_stages_write_events_beside_their_csv(tiny_guard_run: Path) -> None:
    """The BC nominal, the offline critic and the online guard of the shared tiny run (the
    session fixture ``make test`` builds anyway for tests/test_online.py; ~5 s alone)."""
    assert_events_match_csv(tiny_guard_run / "nominal" / "tb" / "metrics",
                            tiny_guard_run / "nominal" / "metrics.csv",
                            {"losses/bc_mse", "losses/bc_nll"})
    assert_events_match_csv(tiny_guard_run / "critic" / "tb" / "critic_metrics",
                            tiny_guard_run / "critic" / "critic_metrics.csv",
                            {"losses/q_loss", "losses/v_loss", "charts/hard_risk_mean"})
    online = tiny_guard_run / "online" / "seed0"
    assert_events_match_csv(online / "tb" / "metrics", online / "metrics.csv",
                            {"losses/q", "losses/v", "charts/collision_rate",
                             "charts/soft_per_step", "charts/recovery_per_step"})
