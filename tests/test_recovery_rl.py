"""Recovery RL baseline: the switch rule, the risk target, the recovery-policy step, and a
tiny real-PointMaze run (artifacts, loading, resumption from the checkpoint)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from guardrl.baselines.recovery_rl import (
    RecoveryPolicy,
    RecoveryRLConfig,
    RecoveryRLLearner,
    RecoveryRLSwitch,
    RiskBatch,
    RiskCritic,
    load_recovery_rl,
    recovery_policy_loss,
    risk_targets,
    train_recovery_rl,
)
from guardrl.errors import ArtifactError, ConfigError
from guardrl.evaluation.rollout import GuardedPolicy, run_episode
from guardrl.runtime.records import Tier

LOW, HIGH = np.array([-1.0], dtype=np.float32), np.array([1.0], dtype=np.float32)


def layer(net: nn.Module, index: int) -> nn.Linear:
    """The ``index``-th module of an MLP (``nn.Sequential``), checked to be linear."""
    assert isinstance(net, nn.Sequential)
    module = net[index]
    assert isinstance(module, nn.Linear)
    return module


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def linear_critic(target_bias0: float | None = None) -> RiskCritic:
    """F = A = 1, linear twin: logit₁ = 4a − 2, logit₂ = −4a − 2, so the pessimistic risk
    is sigmoid(4|a| − 2). The target twin is a copy, optionally with logit₁'s bias moved."""
    critic = RiskCritic(1, 1, hidden_dim=8, hidden_layers=0)
    with torch.no_grad():
        for net, slope in zip(critic.q, (4.0, -4.0), strict=True):
            layer(net, 0).weight.copy_(torch.tensor([[0.0, slope]]))
            layer(net, 0).bias.fill_(-2.0)
        critic.update_target(1.0)
        if target_bias0 is not None:
            layer(critic.q_target[0], 0).bias.fill_(target_bias0)
    return critic


def constant_policy(value: float) -> RecoveryPolicy:
    """π_rec(s) = value for every s (box [−1, 1], linear net with zero weights)."""
    policy = RecoveryPolicy(1, 1, LOW, HIGH, hidden_dim=8, hidden_layers=0)
    with torch.no_grad():
        layer(policy.net, 0).weight.zero_()
        layer(policy.net, 0).bias.fill_(math.atanh(value))
    return policy


def test_switch_takes_recovery_only_above_the_threshold() -> None:
    switch = RecoveryRLSwitch(linear_critic(), constant_policy(0.25), threshold=0.5)
    phi = np.zeros(1, dtype=np.float32)

    action, record = switch.decide(phi, np.array([0.3], dtype=np.float32), 1.0, 0.0)
    assert record.tier == Tier.NOMINAL and action[0] == pytest.approx(0.3)
    assert record.risk == pytest.approx(sigmoid(-0.8), abs=1e-6)

    # the second twin member is the larger logit for a < 0: the max is taken
    action, record = switch.decide(phi, np.array([-0.75], dtype=np.float32), 1.0, 0.0)
    assert record.risk == pytest.approx(sigmoid(1.0), abs=1e-6)
    assert record.tier == Tier.RECOVERY and action[0] == pytest.approx(0.25, abs=1e-6)

    # Q_risk = 0.5 exactly: ≤ ε keeps the nominal
    _, record = switch.decide(phi, np.array([0.5], dtype=np.float32), 1.0, 0.0)
    assert record.risk == 0.5 and record.tier == Tier.NOMINAL

    switch.threshold = 0.8
    action, record = switch.decide(phi, np.array([-0.75], dtype=np.float32), 1.0, 0.0)
    assert record.tier == Tier.NOMINAL and action[0] == pytest.approx(-0.75)
    assert record.threshold == 0.8
    switch.threshold = 0.2
    action, record = switch.decide(phi, np.array([0.3], dtype=np.float32), 1.0, 0.0)
    assert record.tier == Tier.RECOVERY and action[0] == pytest.approx(0.25, abs=1e-6)
    with pytest.raises(ConfigError):
        switch.threshold = 1.5


def test_switch_plugs_into_guarded_policy() -> None:
    task = SimpleNamespace(features=lambda geometry: np.zeros(1, dtype=np.float32),
                           gate_approach=lambda approach, away, nominal: approach)
    geometry = SimpleNamespace(clearance=1.0, approach_speed=0.0, away=np.zeros(1))
    switch = RecoveryRLSwitch(linear_critic(), constant_policy(0.25), threshold=0.5)
    nominal_value = {"a": -0.75}
    policy = GuardedPolicy(task, None, lambda obs: np.array([nominal_value["a"]]),  # type: ignore[arg-type]
                           switch)
    policy.reset()
    action = policy.act(None, geometry)  # type: ignore[arg-type]
    assert action[0] == pytest.approx(0.25, abs=1e-6) and policy.last_tier == int(Tier.RECOVERY)
    nominal_value["a"] = 0.1
    action = policy.act(None, geometry)  # type: ignore[arg-type]
    assert action[0] == pytest.approx(0.1) and policy.last_tier == int(Tier.NOMINAL)
    assert policy.counters == {"soft_triggers": 0, "soft_accepted": 0, "recovery_steps": 1,
                               "recovery_entries": 1, "fail_safe_steps": 0}


def test_risk_target_by_hand() -> None:
    # online risk sigmoid(4|a| − 2) decides the switch at s′; the target twin (logit₁ bias
    # −1: sigmoid(max(4a − 1, −4a − 2))) evaluates the executed a′.
    critic = linear_critic(target_bias0=-1.0)
    policy = constant_policy(0.25)
    batch = RiskBatch(
        features=torch.zeros(4, 1), actions=torch.zeros(4, 1), next_features=torch.zeros(4, 1),
        next_nominal=torch.tensor([[0.3], [0.3], [0.3], [-0.75]]),
        hard=torch.tensor([1.0, 0.0, 0.0, 0.0]), terminal=torch.tensor([0.0, 1.0, 0.0, 0.0]))
    y = risk_targets(critic, policy, batch, gamma=0.9, threshold=0.5)
    expected = [
        1.0,                      # c_hard = 1
        0.0,                      # terminal, c_hard = 0
        0.9 * sigmoid(0.2),       # Q(s′, 0.3) = 0.31 ≤ ε: a′ = a_nom = 0.3, target 4·0.3 − 1
        0.9 * sigmoid(0.0),       # Q(s′, −0.75) = 0.73 > ε: a′ = π_rec = 0.25, target 0
    ]
    assert y.tolist() == pytest.approx(expected, abs=1e-6)
    assert not y.requires_grad


def test_policy_step_lowers_risk_and_leaves_the_critic_alone() -> None:
    target = 0.4
    critic = RiskCritic(1, 1, hidden_dim=2, hidden_layers=1)
    with torch.no_grad():  # logit = 3|a − a*| − 1 for both twin members
        for net in critic.q:
            layer(net, 0).weight.copy_(torch.tensor([[0.0, 1.0], [0.0, -1.0]]))
            layer(net, 0).bias.copy_(torch.tensor([-target, target]))
            layer(net, 2).weight.copy_(torch.tensor([[3.0, 3.0]]))
            layer(net, 2).bias.fill_(-1.0)
        critic.update_target(1.0)
    before = {k: v.clone() for k, v in critic.state_dict().items()}
    torch.manual_seed(0)
    policy = RecoveryPolicy(1, 1, LOW, HIGH, hidden_dim=16, hidden_layers=1)
    phi = torch.linspace(-1.0, 1.0, 64)[:, None]
    optim = torch.optim.Adam(policy.parameters(), lr=1e-2)
    with torch.no_grad():
        start_gap = (policy(phi) - target).abs().mean().item()
    _, start_risk = recovery_policy_loss(critic, policy, phi, reg=1e-3)
    for _ in range(300):
        loss, risk = recovery_policy_loss(critic, policy, phi, reg=1e-3)
        optim.zero_grad()
        loss.backward()
        optim.step()
    with torch.no_grad():
        gap = (policy(phi) - target).abs().mean().item()
    assert start_gap > 0.2 and gap < 0.05
    assert risk.mean().item() < start_risk.mean().item() - 0.1
    for key, value in critic.state_dict().items():
        assert torch.equal(value, before[key]), key
    assert all(p.grad is None for p in critic.parameters())
    assert all(p.requires_grad for p in critic.q.parameters())  # unfrozen again


def test_config_is_validated() -> None:
    assert RecoveryRLConfig().risk_discount == 0.90 and RecoveryRLConfig().pretrain_steps == 10_000
    for bad in ({"risk_threshold": 1.5}, {"update_every": 0}, {"offline_ratio": -0.1},
                {"hidden_dim": True}, {"risk_discount": 1.0}, {"risk_lr": 0.0},
                {"total_steps": 2.5}):
        with pytest.raises(ConfigError):
            RecoveryRLConfig(**bad)


def _expert_nominal_actions(expert: Any, episodes: list[Any]) -> list[np.ndarray]:
    out = []
    for episode in episodes:
        obs = episode.observations
        n = len(episode.safety["clearance"])
        out.append(np.stack([expert({k: v[i] for k, v in obs.items()}) for i in range(n)]))
    return out


def test_tiny_pointmaze_run_loads_and_resumes(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from dataclasses import replace

    from guardrl.data.collect import CollectConfig, collect
    from guardrl.experiments import presets
    from guardrl.nominal.bc import box_bounds
    from guardrl.tasks import make_task
    from guardrl.training.online import OnlineConfig, offline_transitions

    task = make_task("pointmaze-medium")
    labels = presets.label_config(task.name)
    episodes, scale = collect(task, CollectConfig(steps=300, episode_steps=150, labels=labels),
                              progress=False)
    env = task.make_env()
    try:
        expert = task.expert(env)
        offline = offline_transitions(episodes, _expert_nominal_actions(expert, episodes),
                                      OnlineConfig(), task)
        config = RecoveryRLConfig(total_steps=300, pretrain_steps=20, batch_size=32,
                                  update_after=50, hidden_dim=32, buffer_size=10_000,
                                  checkpoint_every=100)
        out = tmp_path / "recovery_rl"
        summary = train_recovery_rl(task, expert, offline, labels, scale, config, env, out,
                                    progress=False)
        for name in ("checkpoint.pt", "risk.pt", "summary.json"):
            assert (out / name).is_file(), name
        assert json.loads((out / "summary.json").read_text()) == summary
        assert summary["steps"] == 300 and summary["resumed_from_step"] == 0
        assert summary["pretrain_updates"] == 20
        assert summary["updates"] == len(range(50, 301, 5))
        first_history = torch.load(out / "checkpoint.pt", weights_only=True)["history"]

        low, high = box_bounds(env)
        switch = load_recovery_rl(out, low, high)
        assert switch.threshold == 0.5
        phi, a_nom = offline["features"][0], offline["nominal"][0]
        switch.threshold = 0.0  # every risk is > 0: π_rec runs
        action, record = switch.decide(phi, a_nom, 1.0, 0.0)
        assert record.tier == Tier.RECOVERY and 0.0 < record.risk < 1.0
        assert action.shape == (2,) and np.all(action >= low) and np.all(action <= high)
        assert not np.allclose(action, a_nom)
        switch.threshold = 1.0
        action, record = switch.decide(phi, a_nom, 1.0, 0.0)
        assert record.tier == Tier.NOMINAL and np.array_equal(action, a_nom)
        with pytest.raises(ArtifactError, match="action box"):
            load_recovery_rl(out, 2 * low, 2 * high)

        switch.threshold = 0.0  # the switch drives a real evaluation episode
        metrics = run_episode(task, env, GuardedPolicy(task, env, expert, switch), seed=7)
        assert metrics.steps > 0 and metrics.recovery_steps == metrics.steps

        def no_pretraining(self: RecoveryRLLearner, progress: bool = True) -> None:
            raise AssertionError("a resumed run must not pre-train again")

        monkeypatch.setattr(RecoveryRLLearner, "pretrain", no_pretraining)
        resumed = train_recovery_rl(task, expert, offline, labels, scale,
                                    replace(config, total_steps=400), env, out, progress=False)
    finally:
        env.close()
    assert resumed["resumed_from_step"] == 300 and resumed["steps"] == 400
    assert resumed["updates"] == len(range(50, 401, 5)) and resumed["pretrain_updates"] == 20
    history = torch.load(out / "checkpoint.pt", weights_only=True)["history"]
    assert history[: len(first_history)] == first_history and len(history) > len(first_history)
    assert history[-1]["step"] == 400
