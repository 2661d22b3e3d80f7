"""Replay transitions (n-step soft returns, bootstrap states) and Recovery Actor losses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from guardrl.data.replay import FIELDS, ReplayBuffer, concat_batches, episode_transitions
from guardrl.training.recovery import (
    RecoveryActor,
    RecoveryConfig,
    escape_residual,
    imitation_loss,
    safe_loss,
    wall_loss,
)


def _states(T: int) -> dict[str, np.ndarray]:
    return {
        "features": np.arange((T + 1) * 2, dtype=np.float32).reshape(T + 1, 2),
        "nominal": np.full((T + 1, 2), 0.5, dtype=np.float32),
        "clearance": np.linspace(0.4, 0.0, T + 1),
        "approach": np.linspace(-1, 1, T + 1),
        "away": np.tile([1.0, 0.0], (T + 1, 1)),
        "hard": np.array([0, 0, 1, 1][: T + 1], dtype=np.float32),
        "soft": np.array([1.0, 2.0, 4.0, 8.0][: T + 1]),
    }


def test_nstep_return_and_bootstrap_truncated_episode() -> None:
    tr = episode_transitions(_states(3), np.zeros((3, 2)), terminated=False, n_step=2,
                             soft_discount=0.5)
    # t=0: 1 + 0.5*2, bootstrap s_2 with 0.25; t=1: 2 + 0.5*4, s_3; t=2: only 4, s_3 with 0.5
    np.testing.assert_allclose(tr["nstep_return"], [2.0, 4.0, 4.0])
    np.testing.assert_allclose(tr["nstep_discount"], [0.25, 0.25, 0.5])
    np.testing.assert_array_equal(tr["nstep_features"], _states(3)["features"][[2, 3, 3]])
    np.testing.assert_array_equal(tr["terminal"], [0, 0, 0])
    np.testing.assert_array_equal(tr["next_features"], _states(3)["features"][1:])
    np.testing.assert_array_equal(tr["hard"], [0, 0, 1])
    assert set(tr) == set(FIELDS)


def test_terminated_episode_does_not_bootstrap_past_the_end() -> None:
    tr = episode_transitions(_states(3), np.zeros((3, 2)), terminated=True, n_step=2,
                             soft_discount=0.5)
    np.testing.assert_allclose(tr["nstep_discount"], [0.25, 0.0, 0.0])
    np.testing.assert_array_equal(tr["terminal"], [0, 0, 1])


def test_replay_ring_buffer_and_state_round_trip() -> None:
    tr = episode_transitions(_states(3), np.ones((3, 2)), terminated=False, n_step=1,
                             soft_discount=0.9)
    buffer = ReplayBuffer(capacity=4)
    buffer.add(tr)
    buffer.add(tr)
    assert len(buffer) == 4 and buffer.cursor == 2
    rebuilt = ReplayBuffer.from_state(buffer.state())
    for key in FIELDS:
        np.testing.assert_array_equal(rebuilt.data[key][:4], buffer.data[key][:4])
    batch = concat_batches(buffer.sample(3, np.random.default_rng(0)),
                           rebuilt.sample(2, np.random.default_rng(1)))
    assert batch["features"].shape == (5, 2)
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(3).sample(1, np.random.default_rng(0))


def test_recovery_actor_is_residual_and_clipped() -> None:
    actor = RecoveryActor(3, 2, RecoveryConfig(hidden_dim=8), np.array([-1.0, -1.0]),
                          np.array([1.0, 1.0]))
    nominal = torch.tensor([[0.3, -0.2]])
    # zero-initialised head: the initial residual is zero
    torch.testing.assert_close(actor(torch.zeros(1, 3), nominal), nominal)
    with torch.no_grad():
        actor.net[-1].bias.fill_(10.0)
    out = actor(torch.zeros(1, 3), nominal)
    torch.testing.assert_close(out, torch.tensor([[1.0, 0.8]]))  # 0.3+1 clipped, -0.2+1


def test_recovery_losses_hand_values() -> None:
    residual = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    away = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    weight = torch.tensor([1.0, 0.0])
    assert wall_loss(residual, away, weight).item() == pytest.approx(-1.0, abs=1e-6)
    escape = escape_residual(torch.tensor([[0.5, 0.0], [0.0, 0.0]]), away, 1.0,
                             torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(escape, torch.tensor([[0.5, 0.0], [1.0, 0.0]]))
    assert imitation_loss(residual, escape, torch.tensor([1.0, 1.0])).item() == pytest.approx(
        (0.25 + 2.0) / 2, abs=1e-6)
    hard, soft = torch.tensor([0.5, 1.0]), torch.tensor([2.0, 0.0])
    assert safe_loss(hard, soft, torch.tensor([1.0, 3.0]), 0.2).item() == pytest.approx(
        (0.9 + 3.0) / 4, abs=1e-6)


def test_recovery_loss_gradient_reaches_the_actor() -> None:
    from guardrl.training.critic import CriticConfig, SafetyCritic
    from guardrl.training.recovery import recovery_loss

    critic = SafetyCritic(CriticConfig(feature_dim=3, action_dim=2, hidden_dim=8))
    actor = RecoveryActor(3, 2, RecoveryConfig(hidden_dim=8, safe_warmup=0),
                          np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    loss, stats = recovery_loss(actor, critic, torch.randn(16, 3), torch.zeros(16, 2),
                                torch.tensor([[1.0, 0.0]] * 16), torch.full((16,), 0.1),
                                actor_config(), update=10)
    loss.backward()
    assert actor.net[-1].weight.grad is not None and actor.net[-1].weight.grad.abs().sum() > 0
    assert {"losses/recovery", "losses/recovery_safe"} <= set(stats)


def actor_config() -> RecoveryConfig:
    return RecoveryConfig(hidden_dim=8, safe_warmup=0)


def test_csv_logger_widens_its_header_when_new_metrics_appear(tmp_path: Path) -> None:
    import csv

    from guardrl.logger import CSVLogger

    log = CSVLogger(tmp_path / "m.csv")
    log(1, {"charts/a": 1.0})
    log(2, {"charts/a": 2.0, "losses/q": 0.5})
    log(3, {"charts/a": 3.0, "losses/q": 0.25})
    rows = list(csv.DictReader((tmp_path / "m.csv").open()))
    assert [r["step"] for r in rows] == ["1", "2", "3"]
    assert rows[0]["losses/q"] == "" and rows[2]["losses/q"] == "0.25"


def test_csv_logger_continues_a_resumed_run_and_rewinds_a_restarted_one(tmp_path: Path) -> None:
    import csv

    from guardrl.logger import CSVLogger

    first = CSVLogger(tmp_path / "m.csv")
    for step in (1, 2, 3):
        first(step, {"losses/q": float(step)})
    resumed = CSVLogger(tmp_path / "m.csv")  # a rerun after an interruption at step 3
    resumed(2, {"losses/q": 20.0})  # it resumed from a checkpoint at step 1
    resumed(4, {"losses/q": 40.0})
    rows = list(csv.DictReader((tmp_path / "m.csv").open()))
    assert [(r["step"], r["losses/q"]) for r in rows] == [("1", "1.0"), ("2", "20.0"),
                                                        ("4", "40.0")]
