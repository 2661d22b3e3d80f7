"""Tests of the dual-head safety critic (thesis Sec. 4.3, Eqs. 4.6-4.11)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from guardrl.errors import ArtifactError, ConfigError, InvalidInputError
from guardrl.training.critic import (
    CriticConfig,
    CriticStats,
    CriticTrainer,
    SafetyCritic,
    TransitionBatch,
    auroc,
    calibration,
    expectile_loss,
    hard_target,
    load_critic,
    q_loss,
    save_critic,
    soft_target,
    v_loss,
)

F_DIM, A_DIM = 3, 2


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)


def small_config(**overrides: object) -> CriticConfig:
    base: dict[str, object] = dict(feature_dim=F_DIM, action_dim=A_DIM, hidden_dim=16, seed=1)
    base.update(overrides)
    return CriticConfig(**base)  # type: ignore[arg-type]


def random_arrays(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    feats = rng.normal(size=(n, F_DIM)).astype(np.float32)
    return {
        "features": feats,
        "actions": rng.uniform(-1, 1, size=(n, A_DIM)).astype(np.float32),
        "next_features": (feats + 0.1 * rng.normal(size=(n, F_DIM))).astype(np.float32),
        "hard": (feats[:, 0] > 0).astype(np.float32),
        "soft": np.abs(feats[:, 1]).astype(np.float32),
        "terminal": (rng.uniform(size=n) < 0.5).astype(np.float32),
    }


# ---------------------------------------------------------------- config


def test_config_defaults_follow_table_b1() -> None:
    cfg = CriticConfig(feature_dim=4, action_dim=2)
    assert (cfg.hidden_dim, cfg.hidden_layers) == (256, 2)
    assert (cfg.hard_discount, cfg.soft_discount) == (0.99, 0.95)
    assert (cfg.hard_expectile, cfg.soft_expectile) == (0.8, 0.7)
    assert (cfg.soft_weight, cfg.target_ema, cfg.hard_positive_weight) == (1.0, 0.005, 5.0)
    assert (cfg.learning_rate, cfg.batch_size, cfg.steps, cfg.seed) == (3e-4, 256, 20000, 0)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("hard_discount", 1.0),
        ("soft_discount", 0.0),
        ("hard_expectile", 1.5),
        ("soft_expectile", -0.1),
        ("hidden_dim", 0),
        ("batch_size", 0),
        ("learning_rate", 0.0),
        ("target_ema", 0.0),
        ("hard_positive_weight", -1.0),
        ("feature_dim", 2.5),
        ("soft_weight", float("nan")),
    ],
)
def test_config_rejects_out_of_range(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        small_config(**{field: value})


# ---------------------------------------------------------------- pure functions


def test_expectile_loss_hand_values() -> None:
    # (0.8 * 1 + 0.2 * 4) / 2 = 0.8
    assert expectile_loss(t(1.0, -2.0), 0.8).item() == pytest.approx(0.8)
    # (0.3 * 4 + 0.7 * 1 + 0.3 * 0) / 3
    assert expectile_loss(t(2.0, -1.0, 0.0), 0.3).item() == pytest.approx((1.2 + 0.7) / 3)


def test_hard_target_cases() -> None:
    gamma = 0.99
    # violation now -> 1 regardless of V(s') or d
    y = hard_target(t(1.0, 1.0), t(0.0, 1.0), t(0.0, 0.9), gamma)
    assert torch.allclose(y, t(1.0, 1.0))
    # terminal, no violation -> c_hard = 0
    y = hard_target(t(0.0), t(1.0), t(0.7), gamma)
    assert y.item() == pytest.approx(0.0)
    # bootstrap: 0 + 0.99 * 0.5
    y = hard_target(t(0.0), t(0.0), t(0.5), gamma)
    assert y.item() == pytest.approx(0.495)
    # clip to <= 1 even if V(s') is out of range
    y = hard_target(t(0.0), t(0.0), t(3.0), gamma)
    assert y.item() == pytest.approx(1.0)


def test_soft_target_cases() -> None:
    y = soft_target(t(0.5, 0.5), t(0.0, 1.0), t(2.0, 2.0), 0.95)
    assert torch.allclose(y, t(0.5 + 0.95 * 2.0, 0.5))


def test_q_loss_hand_computed_bce_with_positive_weight() -> None:
    logits = torch.tensor([[0.0, 1.0], [0.0, 1.0]])
    y_hard = t(1.0, 0.0)
    c_hard = t(1.0, 0.0)
    soft = torch.zeros(2, 2)
    # sample 1: weight 5, -log sigmoid(0) = log 2; sample 2: weight 1, log(1 + e)
    per_head = (5 * math.log(2.0) + math.log1p(math.e)) / 2
    loss = q_loss(logits, soft, y_hard, torch.zeros(2), 1.0, 5.0, c_hard)
    assert loss.item() == pytest.approx(2 * per_head, rel=1e-6)
    # the tuple form gives the same, and the soft MSE enters with weight beta_S per head
    loss = q_loss((logits[0], logits[1]), (soft[0], soft[1]), y_hard, t(1.0, 1.0), 0.5, 5.0, c_hard)
    assert loss.item() == pytest.approx(2 * per_head + 0.5 * 2 * 1.0, rel=1e-6)


def test_v_loss_combines_two_expectile_terms() -> None:
    loss = v_loss(t(1.0), t(0.0), t(0.0), t(2.0), 0.8, 0.7, 0.5)
    # hard: u = 1 -> 0.8 * 1; soft: u = -2 -> 0.3 * 4, weighted 0.5
    assert loss.item() == pytest.approx(0.8 + 0.5 * 1.2)


# ---------------------------------------------------------------- networks


def test_hard_risk_max_soft_cost_min_by_hand() -> None:
    critic = SafetyCritic(small_config())
    with torch.no_grad():
        for net, (hard, soft_raw) in ((critic.q.q1, (1.0, 2.0)), (critic.q.q2, (-1.0, 0.5))):
            net.head.weight.zero_()
            net.head.bias.copy_(t(hard, soft_raw))
    phi, a = torch.randn(4, F_DIM), torch.randn(4, A_DIM)
    risk, cost, dis = critic.evaluate(phi, a)
    sig = torch.sigmoid
    assert torch.allclose(risk, sig(t(1.0)).expand(4))
    assert torch.allclose(cost, torch.nn.functional.softplus(t(0.5)).expand(4))
    assert torch.allclose(dis, (sig(t(1.0)) - sig(t(-1.0))).expand(4))
    assert torch.allclose(critic.hard_risk(phi, a), risk)
    assert torch.allclose(critic.soft_cost(phi, a), cost)
    assert torch.allclose(critic.hard_disagreement(phi, a), dis)


def test_evaluate_matches_manual_computation_from_both_nets() -> None:
    critic = SafetyCritic(small_config())
    phi, a = torch.randn(32, F_DIM), torch.randn(32, A_DIM)
    with torch.no_grad():
        h1, s1 = critic.q.q1(phi, a)
        h2, s2 = critic.q.q2(phi, a)
        risk, cost, dis = critic.evaluate(phi, a)
    assert risk.shape == cost.shape == dis.shape == (32,)
    # the twin may be evaluated as one batched matmul: equal up to float rounding
    assert torch.allclose(risk, torch.sigmoid(torch.maximum(h1, h2)), atol=1e-6)
    assert torch.allclose(cost, torch.minimum(s1, s2), atol=1e-6)
    assert torch.allclose(dis, (torch.sigmoid(h1) - torch.sigmoid(h2)).abs(), atol=1e-6)
    assert bool((cost >= 0).all())
    # target starts as an exact copy
    tgt_risk, tgt_cost = critic.target_values(phi, a)
    assert torch.allclose(tgt_risk, risk) and torch.allclose(tgt_cost, cost)
    assert torch.allclose(critic.target_hard_risk(phi, a), risk)
    assert torch.allclose(critic.target_soft_cost(phi, a), cost)
    v_hard, v_soft = critic.value(phi)
    assert v_hard.shape == (32,) and bool(((v_hard > 0) & (v_hard < 1)).all())
    assert bool((v_soft >= 0).all())


def test_wrong_input_shape_raises() -> None:
    critic = SafetyCritic(small_config())
    with pytest.raises(InvalidInputError, match="phi"):
        critic.hard_risk(torch.zeros(2, F_DIM + 1), torch.zeros(2, A_DIM))
    with pytest.raises(InvalidInputError, match="a:"):
        critic.soft_cost(torch.zeros(2, F_DIM), torch.zeros(3, A_DIM))


def test_target_is_frozen_and_seed_is_deterministic() -> None:
    critic = SafetyCritic(small_config())
    assert all(not p.requires_grad for p in critic.q_target.parameters())
    other = SafetyCritic(small_config())
    for p, q in zip(critic.parameters(), other.parameters(), strict=True):
        assert torch.equal(p, q)


def test_ema_moves_target_by_exactly_tau() -> None:
    critic = SafetyCritic(small_config())
    with torch.no_grad():
        for p in critic.q.parameters():
            p.add_(1.0)
    before = [p.clone() for p in critic.q_target.parameters()]
    online = [p.clone() for p in critic.q.parameters()]
    critic.update_target(0.25)
    for old, new, src in zip(before, critic.q_target.parameters(), online, strict=True):
        assert torch.allclose(new, old + 0.25 * (src - old), atol=1e-6)
    critic.update_target(1.0)
    for new, src in zip(critic.q_target.parameters(), online, strict=True):
        assert torch.equal(new, src)


# ---------------------------------------------------------------- trainer


def test_gradients_reach_only_their_network() -> None:
    critic = SafetyCritic(small_config())
    trainer = CriticTrainer(critic, critic.config)
    batch = TransitionBatch.from_numpy(random_arrays(16))

    y_hard, y_soft = trainer.compute_targets(batch)
    assert not y_hard.requires_grad and not y_soft.requires_grad
    loss, _, _ = trainer.compute_q_loss(batch, y_hard, y_soft)
    loss.backward()
    assert all(p.grad is not None for p in critic.q.parameters())
    assert all(p.grad is None for p in critic.v.parameters())
    assert all(p.grad is None for p in critic.q_target.parameters())

    critic.zero_grad(set_to_none=True)
    trainer.compute_v_loss(batch).backward()
    assert all(p.grad is not None for p in critic.v.parameters())
    assert all(p.grad is None for p in critic.q.parameters())
    assert all(p.grad is None for p in critic.q_target.parameters())


def test_update_returns_stats_and_moves_target() -> None:
    critic = SafetyCritic(small_config())
    trainer = CriticTrainer(critic)
    batch = TransitionBatch.from_numpy(random_arrays(64), indices=np.arange(32))
    assert len(batch) == 32 and batch.features.dtype == torch.float32
    before = [p.clone() for p in critic.q_target.parameters()]
    stats = trainer.update(batch)
    assert isinstance(stats, CriticStats)
    assert all(math.isfinite(v) for v in dataclasses.astuple(stats))
    log = stats.as_log()
    assert set(log) == {
        "losses/q_loss",
        "losses/v_loss",
        "charts/hard_risk_mean",
        "charts/soft_cost_mean",
        "charts/hard_target_mean",
        "charts/soft_target_mean",
    }
    assert any(
        not torch.equal(a, b) for a, b in zip(before, critic.q_target.parameters(), strict=True)
    )


def test_trainer_learns_synthetic_hard_label() -> None:
    cfg = small_config(hidden_dim=64, learning_rate=1e-3, batch_size=128, target_ema=0.02)
    critic = SafetyCritic(cfg)
    trainer = CriticTrainer(critic, cfg)
    train, test = random_arrays(2000, seed=0), random_arrays(500, seed=1)
    logs: list[tuple[int, dict[str, float]]] = []
    stats = trainer.fit(
        train,
        steps=300,
        rng=np.random.default_rng(0),
        log_fn=lambda step, values: logs.append((step, values)),
        log_every=100,
        progress=False,
    )
    assert [s for s, _ in logs] == [100, 200, 300] and len(stats) == 3
    with torch.no_grad():
        phi, act = torch.from_numpy(test["features"]), torch.from_numpy(test["actions"])
        risk = critic.hard_risk(phi, act)
    assert auroc(risk.numpy(), test["hard"]) > 0.9


def test_fit_validates_arrays() -> None:
    trainer = CriticTrainer(SafetyCritic(small_config()))
    arrays = random_arrays(8)
    bad_shape = dict(arrays, actions=np.zeros((8, A_DIM + 1), np.float32))
    with pytest.raises(InvalidInputError, match="actions"):
        trainer.fit(bad_shape, steps=1, progress=False)
    bad_value = dict(arrays, soft=arrays["soft"].copy())
    bad_value["soft"][3] = np.nan
    with pytest.raises(InvalidInputError, match="soft"):
        trainer.fit(bad_value, steps=1, progress=False)
    missing = {k: v for k, v in arrays.items() if k != "terminal"}
    with pytest.raises(InvalidInputError, match="terminal"):
        trainer.fit(missing, steps=1, progress=False)


# ---------------------------------------------------------------- checkpoints


def test_save_load_round_trip(tmp_path: Path) -> None:
    critic = SafetyCritic(small_config())
    trainer = CriticTrainer(critic)
    trainer.fit(random_arrays(64), steps=5, progress=False)
    path = tmp_path / "critic.pt"
    save_critic(path, critic, extra={"task": "point", "feature_mean": np.zeros(3)})
    loaded, extra = load_critic(path)
    assert extra == {"task": "point", "feature_mean": [0.0, 0.0, 0.0]}
    assert loaded.config == critic.config
    phi, a = torch.randn(10, F_DIM), torch.randn(10, A_DIM)
    with torch.no_grad():
        for x, y in zip(critic.evaluate(phi, a), loaded.evaluate(phi, a), strict=True):
            assert torch.equal(x, y)
        for x, y in zip(critic.target_values(phi, a), loaded.target_values(phi, a), strict=True):
            assert torch.equal(x, y)
        for x, y in zip(critic.value(phi), loaded.value(phi), strict=True):
            assert torch.equal(x, y)
    assert all(not p.requires_grad for p in loaded.q_target.parameters())


def test_load_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.pt"
    with pytest.raises(ArtifactError, match="no critic checkpoint at .*train-critic"):
        load_critic(path)


def test_load_truncated_file(tmp_path: Path) -> None:
    good = tmp_path / "critic.pt"
    save_critic(good, SafetyCritic(small_config()))
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(good.read_bytes()[:100])
    with pytest.raises(ArtifactError, match="truncated or not a torch file"):
        load_critic(bad)


def test_load_foreign_file(tmp_path: Path) -> None:
    path = tmp_path / "foreign.pt"
    torch.save({"foo": 1}, path)
    with pytest.raises(ArtifactError, match="not a guardrl critic checkpoint.*no 'format' key"):
        load_critic(path)
    torch.save({"format": "other.thing"}, path)
    with pytest.raises(ArtifactError, match="'other.thing'"):
        load_critic(path)


# ---------------------------------------------------------------- metrics


def test_auroc_hand_cases() -> None:
    labels = np.array([0, 0, 1, 1])
    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), labels) == 1.0
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), labels) == 0.0
    assert auroc(np.full(4, 0.5), labels) == 0.5
    # one positive tied with one negative, above the other negative: (1 + 0.5) / 2
    assert auroc(np.array([0.1, 0.5, 0.5]), np.array([0, 0, 1])) == pytest.approx(0.75)
    with pytest.raises(InvalidInputError, match="both classes"):
        auroc(np.array([0.1, 0.2]), np.array([1, 1]))


def test_calibration_of_calibrated_data_is_small() -> None:
    rng = np.random.default_rng(0)
    probs = rng.uniform(size=50_000)
    labels = (rng.uniform(size=probs.size) < probs).astype(np.float64)
    table = calibration(probs, labels, n_bins=10)
    assert table["ece"] < 0.02
    assert sum(table["counts"]) == probs.size and len(table["counts"]) == 10
    assert len(table["bin_edges"]) == 11
    # a constant over-confident predictor has ECE equal to its gap
    table = calibration(np.full(100, 0.9), np.r_[np.ones(50), np.zeros(50)], n_bins=5)
    assert table["ece"] == pytest.approx(0.4)
    assert math.isnan(table["mean_predicted"][0]) and table["counts"][4] == 100
