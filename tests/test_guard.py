"""Tests of the runtime guardrail cascade (thesis Sec. 4.5.1-4.5.2, Eqs. 4.12-4.22)."""

from __future__ import annotations

import dataclasses
import inspect
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import guardrl.runtime.guard as guard_module
from guardrl.errors import ConfigError, InvalidInputError
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.networks import NumpyRecovery, NumpyTwinCritic
from guardrl.runtime.records import Decision, RecoveryLock, Tier, Triggers
from guardrl.runtime.rules import accept_correction, project_to_trust_region, sample_trust_region
from guardrl.runtime.timing import time_decisions
from guardrl.training.critic import CriticConfig, SafetyCritic

F_DIM, A_DIM, HIDDEN = 3, 2, 16
OFFSET = 2.0  # hidden units carry a + OFFSET > 0, so ReLU is the identity on the box
LOW = np.array([-1.0, -1.0])
HIGH = np.array([1.0, 1.0])
PHI = np.array([0.1, -0.2, 0.3], dtype=np.float32)
ZERO = np.zeros(A_DIM, dtype=np.float32)
REC_RESIDUAL = np.array([0.3, -0.2])  # tanh(net) * scale of the stand-in Recovery


# --------------------------------------------------------------------------------------
# Fixtures: hand-set critics and a stand-in Recovery Actor
# --------------------------------------------------------------------------------------


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def soft_raw(s: float) -> float:
    """Raw output whose softplus is ``s``."""
    return math.log(math.expm1(s))


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def set_member(
    qnet: nn.Module,
    hard: tuple[float, float, float],
    soft: tuple[float, float, float],
) -> None:
    """Make ``qnet`` output hard logit = h0 + h1 a0 + h2 a1 and raw soft = s0 + s1 a0 + s2 a1."""
    lin0, lin1, lin2 = linears(qnet)
    with torch.no_grad():
        for lin in (lin0, lin1, lin2):
            lin.weight.zero_()
            lin.bias.zero_()
        lin0.weight[0, F_DIM] = 1.0
        lin0.weight[1, F_DIM + 1] = 1.0
        lin0.bias[:2] = OFFSET
        lin1.weight[0, 0] = 1.0
        lin1.weight[1, 1] = 1.0
        for row, (c, w0, w1) in enumerate((hard, soft)):
            lin2.weight[row, 0] = w0
            lin2.weight[row, 1] = w1
            lin2.bias[row] = c - OFFSET * (w0 + w1)


def make_critic(
    risk: float = 0.1,
    slope: tuple[float, float] = (0.0, 0.0),
    soft: float = 1.0,
    soft_slope: tuple[float, float] = (0.0, 0.0),
    risk2: float | None = None,
) -> SafetyCritic:
    """Twin whose hard risk at a = 0 is ``risk`` (member 2: ``risk2``), slopes in logit space."""
    critic = SafetyCritic(CriticConfig(feature_dim=F_DIM, action_dim=A_DIM, hidden_dim=HIDDEN))
    s = (soft_raw(soft), *soft_slope)
    set_member(critic.q.q1, (logit(risk), *slope), s)
    set_member(critic.q.q2, (logit(risk if risk2 is None else risk2), *slope), s)
    return critic


class StandInRecovery(nn.Module):
    """Same interface as the Recovery Actor: ``net``, ``scale``, ``low``/``high`` buffers."""

    def __init__(self, scale: float = 0.5, random: bool = False, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.net = nn.Sequential(
            nn.Linear(F_DIM, 8), nn.ReLU(), nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, A_DIM)
        )
        self.scale = scale
        self.register_buffer("low", torch.tensor(LOW, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(HIGH, dtype=torch.float32))
        if not random:
            with torch.no_grad():
                for lin in linears(self.net):
                    lin.weight.zero_()
                    lin.bias.zero_()
                target = torch.tensor(REC_RESIDUAL / scale, dtype=torch.float32)
                linears(self.net)[-1].bias.copy_(torch.atanh(target))

    def forward(self, phi: torch.Tensor, a_nom: torch.Tensor) -> torch.Tensor:
        return torch.clamp(a_nom + torch.tanh(self.net(phi)) * self.scale, self.low, self.high)


def make_guard(critic: SafetyCritic, **overrides: object) -> Guardrail:
    reference = overrides.pop("reference", None)
    cfg = GuardConfig(**overrides)  # type: ignore[arg-type]
    recovery = StandInRecovery() if cfg.recovery else None
    return Guardrail(critic, cfg, LOW, HIGH, recovery=recovery, reference=reference)  # type: ignore[arg-type]


def random_critic(seed: int, hidden_layers: int = 2, gain: float = 1.0) -> SafetyCritic:
    critic = SafetyCritic(
        CriticConfig(
            feature_dim=F_DIM, action_dim=A_DIM, hidden_dim=HIDDEN,
            hidden_layers=hidden_layers, seed=seed,
        )
    )
    with torch.no_grad():
        for p in critic.q.parameters():
            p.mul_(gain)
    return critic


# --------------------------------------------------------------------------------------
# Records and configuration
# --------------------------------------------------------------------------------------


def test_tier_codes_and_labels() -> None:
    assert [t.label for t in Tier] == ["nominal", "gated", "soft", "soft_rejected", "recovery",
                                       "invalid"]
    assert len({int(t) for t in Tier}) == 6
    assert Tier(int(Tier.SOFT)) is Tier.SOFT


def test_config_defaults_follow_table_b3() -> None:
    cfg = GuardConfig()
    assert (cfg.approach_threshold, cfg.hard_high, cfg.hard_low) == (0.01, 0.40, 0.30)
    assert (cfg.soft_threshold, cfg.uncertainty_threshold, cfg.recovery_threshold) == (
        7.0, 0.30, 0.50,
    )
    assert (cfg.recovery_enter, cfg.recovery_exit, cfg.recovery_max_lock) == (0.25, 0.35, 20)
    assert (cfg.candidates, cfg.refine, cfg.projection_steps) == (64, 4, 8)
    assert (cfg.trust_radius, cfg.step_size, cfg.hinge_ratio) == (0.50, 0.08, 0.9)
    assert (cfg.hard_loss_weight, cfg.soft_loss_weight, cfg.action_weight) == (12.0, 0.10, 1.0)
    assert (cfg.score_soft_weight, cfg.score_distance_weight) == (0.1, 4.0)
    assert (cfg.feasibility_margin, cfg.merit_threshold, cfg.merit_penalty) == (
        0.0005, 0.002, 0.1,
    )
    assert cfg.soft_correction and cfg.recovery and cfg.seed == 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.hard_high = 0.5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("hard_high", 1.5),
        ("hard_low", 0.45),  # above hard_high
        ("soft_threshold", -1.0),
        ("uncertainty_threshold", float("nan")),
        ("recovery_threshold", -0.1),
        ("recovery_exit", 0.2),  # below recovery_enter
        ("recovery_max_lock", 0),
        ("recovery_braking", -1.0),
        ("candidates", 0),
        ("refine", 65),  # more than candidates
        ("projection_steps", -1),
        ("trust_radius", 0.0),
        ("step_size", -0.1),
        ("hinge_ratio", 1.2),
        ("hard_loss_weight", -1.0),
        ("merit_penalty", float("inf")),
        ("soft_correction", 1),
        ("candidates", 2.5),
        ("seed", -1),
        ("approach_threshold", "fast"),
    ],
)
def test_config_validation_names_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=rf"GuardConfig\.{field}"):
        GuardConfig(**{field: value})  # type: ignore[arg-type]


def test_config_variants_are_switches() -> None:
    base = GuardConfig(hard_high=0.5)
    soft_only = base.variant("soft_only")
    rec_only = base.variant("recovery_only")
    assert (soft_only.soft_correction, soft_only.recovery) == (True, False)
    assert (rec_only.soft_correction, rec_only.recovery) == (False, True)
    assert base.variant("guardrail") == base and soft_only.hard_high == 0.5
    with pytest.raises(ConfigError, match="variant"):
        base.variant("shield")


def test_decision_copy_and_as_dict() -> None:
    d = Decision(Tier.SOFT, 0.5, 1.0, 0.3, 0.9, 0.01, Triggers(True, False, True), True,
                 1e-4, 0)
    c = d.copy()
    c.hard_risk_after = 0.0
    assert d.hard_risk_after == 0.3 and c is not d
    out = d.as_dict()
    assert out["tier"] == "soft" and out["triggers"] == {"c1": True, "c2": False, "c3": True}
    assert set(out) == {
        "tier", "hard_risk_before", "soft_cost_before", "hard_risk_after", "soft_cost_after",
        "disagreement", "triggers", "accepted", "seconds", "lock_steps",
    }
    assert not hasattr(d, "__dict__")  # slots


# --------------------------------------------------------------------------------------
# Numpy networks against torch
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("hidden_layers", [1, 2, 3])
def test_numpy_evaluate_matches_torch(hidden_layers: int) -> None:
    critic = random_critic(seed=3 + hidden_layers, hidden_layers=hidden_layers, gain=2.0)
    twin = NumpyTwinCritic.from_critic(critic)
    rng = np.random.default_rng(hidden_layers)
    for _ in range(3):
        phi = rng.normal(size=F_DIM).astype(np.float32)
        acts = rng.uniform(-1.5, 1.5, size=(17, A_DIM)).astype(np.float32)
        hard, soft, dis = twin.evaluate(phi, acts)
        with torch.no_grad():
            ref = critic.evaluate(torch.tensor(phi).expand(17, F_DIM), torch.tensor(acts))
        for got, want in zip((hard, soft, dis), ref, strict=True):
            np.testing.assert_allclose(got, want.numpy(), atol=1e-5, rtol=0)
        assert hard.dtype == np.float32 and hard.shape == (17,)
    # row-wise pairs, more rows than the initial capacity (buffers grow)
    phis = rng.normal(size=(300, F_DIM)).astype(np.float32)
    acts = rng.uniform(-1, 1, size=(300, A_DIM)).astype(np.float32)
    hard, soft, dis = twin.evaluate_pairs(phis, acts)
    with torch.no_grad():
        ref = critic.evaluate(torch.tensor(phis), torch.tensor(acts))
    for got, want in zip((hard, soft, dis), ref, strict=True):
        np.testing.assert_allclose(got, want.numpy(), atol=1e-5, rtol=0)


def test_numpy_twin_reads_target_and_refreshes_in_place() -> None:
    critic = random_critic(seed=7)
    with torch.no_grad():
        for p in critic.q_target.parameters():
            p.add_(0.3)
    target = NumpyTwinCritic.from_critic(critic, source="q_target")
    online = NumpyTwinCritic.from_critic(critic)
    rng = np.random.default_rng(0)
    phi = rng.normal(size=F_DIM).astype(np.float32)
    acts = rng.uniform(-1, 1, size=(5, A_DIM)).astype(np.float32)
    with torch.no_grad():
        t_hard, t_soft = critic.target_values(torch.tensor(phi).expand(5, F_DIM),
                                              torch.tensor(acts))
    np.testing.assert_allclose(target.evaluate(phi, acts)[0], t_hard.numpy(), atol=1e-5)
    np.testing.assert_allclose(target.evaluate(phi, acts)[1], t_soft.numpy(), atol=1e-5)
    before = online.evaluate(phi, acts)[0]
    arrays = [*online._w, *online._wt, *online._b]
    with torch.no_grad():
        for p in critic.q.parameters():
            p.mul_(1.7)
    online.refresh(critic)
    assert all(a is b for a, b in zip(arrays, [*online._w, *online._wt, *online._b],
                                      strict=True))
    after = online.evaluate(phi, acts)[0]
    with torch.no_grad():
        want = critic.hard_risk(torch.tensor(phi).expand(5, F_DIM), torch.tensor(acts))
    np.testing.assert_allclose(after, want.numpy(), atol=1e-5)
    assert not np.allclose(before, after)
    with pytest.raises(InvalidInputError, match="expected layer shapes"):
        online.refresh(random_critic(seed=1, hidden_layers=3))


def test_loss_gradient_matches_autograd() -> None:
    cfg = GuardConfig()
    critic = random_critic(seed=11, gain=3.0)
    twin = NumpyTwinCritic.from_critic(critic)
    rng = np.random.default_rng(5)
    for trial in range(4):
        phi = rng.normal(size=F_DIM).astype(np.float32)
        a_nom = rng.uniform(-0.5, 0.5, size=A_DIM).astype(np.float32)
        acts = (a_nom + rng.uniform(-0.5, 0.5, size=(9, A_DIM))).astype(np.float32)
        hard_nom = float(twin.evaluate(phi, a_nom[None])[0][0])
        hinge = (0.3 if trial % 2 else cfg.hinge_ratio) * hard_nom
        loss, grad = twin.loss_gradient(phi, acts, a_nom, hinge, cfg.hard_loss_weight,
                                        cfg.soft_loss_weight, cfg.action_weight)
        a = torch.tensor(acts, requires_grad=True)
        hard, soft, _ = critic.evaluate(torch.tensor(phi).expand(9, F_DIM), a)
        want = (
            cfg.hard_loss_weight * torch.relu(hard - hinge) ** 2
            + cfg.soft_loss_weight * soft
            + cfg.action_weight * ((a - torch.tensor(a_nom)) ** 2).sum(dim=1)
        )
        want.sum().backward()
        assert a.grad is not None
        np.testing.assert_allclose(loss, want.detach().numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(grad, a.grad.numpy(), atol=1e-4, rtol=0)
        assert np.abs(grad).max() > 1e-3  # the comparison is not between zeros
    critic.zero_grad(set_to_none=True)


def test_numpy_recovery_matches_torch() -> None:
    actor = StandInRecovery(scale=0.7, random=True, seed=4)
    with torch.no_grad():
        for p in actor.net.parameters():
            p.mul_(3.0)
    rec = NumpyRecovery.from_module(actor)
    rng = np.random.default_rng(2)
    phi = rng.normal(size=(20, F_DIM)).astype(np.float32)
    nom = rng.uniform(-1, 1, size=(20, A_DIM)).astype(np.float32)
    with torch.no_grad():
        want = actor(torch.tensor(phi), torch.tensor(nom)).numpy()
    np.testing.assert_allclose(rec(phi, nom), want, atol=1e-5)
    np.testing.assert_allclose(rec(phi[0], nom[0]), want[0], atol=1e-5)
    assert np.any(np.abs(want) == 1.0)  # the clamp is exercised
    actor.scale = 0.1
    rec.refresh(actor)
    with torch.no_grad():
        want = actor(torch.tensor(phi), torch.tensor(nom)).numpy()
    np.testing.assert_allclose(rec(phi, nom), want, atol=1e-5)

    class Bad(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = nn.Sequential(nn.Linear(F_DIM, 4), nn.Tanh(), nn.Linear(4, A_DIM))
            self.scale = 1.0

    with pytest.raises(InvalidInputError, match="Tanh"):
        NumpyRecovery.from_module(Bad())


# --------------------------------------------------------------------------------------
# Branches of the cascade
# --------------------------------------------------------------------------------------


def test_gated_branch_skips_the_critic(monkeypatch: pytest.MonkeyPatch) -> None:
    guard = make_guard(make_critic(risk=0.9))

    def boom(*_: object, **__: object) -> None:
        raise AssertionError("critic evaluated on the gated path")

    monkeypatch.setattr(guard.critic, "_forward", boom)
    nom = np.array([0.2, -0.4])
    for speed in (0.01, 0.0, -3.0):
        action, d = guard.decide(PHI, nom, 0.1, speed)
        assert d.tier is Tier.GATED
        np.testing.assert_allclose(action, nom, atol=1e-7)
        assert all(math.isnan(v) for v in (d.hard_risk_before, d.soft_cost_before,
                                           d.hard_risk_after, d.soft_cost_after,
                                           d.disagreement))
        assert d.triggers == Triggers(False, False, False) and not d.accepted
        assert d.seconds > 0.0


def test_nominal_branch_when_nothing_triggers() -> None:
    guard = make_guard(make_critic(risk=0.1, soft=1.0))
    nom = np.array([0.5, 0.5])
    action, d = guard.decide(PHI, nom, 1.0, 0.5)
    assert d.tier is Tier.NOMINAL
    np.testing.assert_allclose(action, nom, atol=1e-7)
    assert d.hard_risk_before == pytest.approx(0.1, abs=1e-5)
    assert d.soft_cost_before == pytest.approx(1.0, abs=1e-5)
    assert d.hard_risk_after == d.hard_risk_before
    assert d.triggers == Triggers(False, False, False)


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        (dict(risk=0.45, soft=1.0), Triggers(True, False, False)),
        (dict(risk=0.35, soft=8.0), Triggers(False, True, False)),
        (dict(risk=0.35, risk2=0.02, soft=1.0), Triggers(False, False, True)),
        (dict(risk=0.35, soft=6.0), Triggers(False, False, False)),
    ],
)
def test_each_trigger_alone(kwargs: dict[str, float], expected: Triggers) -> None:
    critic = make_critic(**kwargs)
    for soft_correction in (True, False):
        guard = make_guard(critic, soft_correction=soft_correction)
        _, d = guard.decide(PHI, ZERO, 1.0, 0.5)
        assert d.triggers == expected
        fired = any(expected)
        if fired and soft_correction:
            assert d.tier in (Tier.SOFT, Tier.SOFT_REJECTED)
        else:
            assert d.tier is Tier.NOMINAL


def test_soft_correction_accepted_moves_away_from_risk() -> None:
    # logit falls with a0: pushing a0 up lowers Q̂_H from 0.5
    guard = make_guard(make_critic(risk=0.5, slope=(-3.0, 0.0)))
    action, d = guard.decide(PHI, ZERO, 1.0, 0.5)
    assert d.tier is Tier.SOFT and d.accepted
    assert d.triggers.c1
    assert action[0] > 0.1 and np.linalg.norm(action) <= 0.5 + 1e-6
    assert d.hard_risk_before == pytest.approx(0.5, abs=1e-6)
    assert d.hard_risk_before - d.hard_risk_after >= GuardConfig().merit_threshold
    want = 1.0 / (1.0 + math.exp(3.0 * float(action[0])))
    assert d.hard_risk_after == pytest.approx(want, abs=1e-5)


def test_soft_correction_rejected_when_risk_cannot_fall() -> None:
    guard = make_guard(make_critic(risk=0.6))  # constant risk: no candidate lowers Q̂_H
    action, d = guard.decide(PHI, ZERO, 1.0, 0.5)
    assert d.tier is Tier.SOFT_REJECTED and not d.accepted
    np.testing.assert_array_equal(action, ZERO)
    assert d.hard_risk_before - d.hard_risk_after < GuardConfig().feasibility_margin


def test_acceptance_rule() -> None:
    cfg = GuardConfig()
    ok, df, dm = accept_correction(0.5, 1.0, 0.5 - 0.0004, 0.5, 0.0, cfg)
    assert not ok and df == pytest.approx(0.0004)  # Δ_F < ε_F
    ok, _, dm = accept_correction(0.5, 1.0, 0.499, 2.0, 0.01, cfg)
    assert not ok and dm < 0  # marginal Δ_F and worse merit
    ok, _, dm = accept_correction(0.5, 1.0, 0.499, 0.9, 0.01, cfg)
    assert ok and dm >= 0  # marginal Δ_F, merit not worse
    ok, _, _ = accept_correction(0.5, 1.0, 0.499, 1.0, 0.0, cfg)
    assert ok  # Δ_M = 0 counts as "not worse"
    ok, _, dm = accept_correction(0.5, 1.0, 0.49, 5.0, 0.25, cfg)
    assert ok and dm < 0  # clear hard improvement: merit not required
    batch, _, _ = accept_correction(np.array([0.5, 0.5]), np.array([1.0, 1.0]),
                                    np.array([0.4, 0.5]), np.array([1.0, 1.0]),
                                    np.array([0.1, 0.1]), cfg)
    assert batch.tolist() == [True, False]


@pytest.mark.parametrize(("soft_slope", "accepted"), [(2.0, False), (-2.0, True)])
def test_merit_rule_in_the_cascade(soft_slope: float, accepted: bool) -> None:
    # tiny hard slope: the best correction improves Q̂_H only marginally (ε_F <= Δ_F < ε_M);
    # the soft cost rises (merit worse -> reject) or falls (merit better -> accept) with a0
    critic = make_critic(risk=0.5, slope=(-0.008, 0.0), soft=3.0, soft_slope=(soft_slope, 0.0))
    guard = make_guard(critic, action_weight=0.0, soft_loss_weight=0.0)
    action, d = guard.decide(PHI, ZERO, 1.0, 0.5)
    cfg = guard.config
    delta_f = d.hard_risk_before - d.hard_risk_after
    assert cfg.feasibility_margin <= delta_f < cfg.merit_threshold
    assert d.accepted is accepted
    assert d.tier is (Tier.SOFT if accepted else Tier.SOFT_REJECTED)
    if accepted:
        delta_m = (d.soft_cost_before - d.soft_cost_after) - cfg.merit_penalty * float(
            np.sum(np.square(action))
        )
        assert delta_m >= 0 and action[0] > 0.2
    else:
        np.testing.assert_array_equal(action, ZERO)
        assert d.soft_cost_after > d.soft_cost_before


def test_emergency_recovery() -> None:
    guard = make_guard(make_critic(risk=0.6))
    nom = np.array([0.1, 0.1])
    action, d = guard.decide(PHI, nom, 0.2, 0.5)
    assert d.tier is Tier.RECOVERY and d.lock_steps == 1
    np.testing.assert_allclose(action, nom + REC_RESIDUAL, atol=1e-6)
    assert d.hard_risk_before == pytest.approx(0.6, abs=1e-6)
    assert guard.lock.active[0]
    # same state but far from obstacles (or slow): no emergency
    guard.reset()
    _, d = guard.decide(PHI, nom, 0.25, 0.5)
    assert d.tier is Tier.SOFT_REJECTED
    _, d = guard.decide(PHI, nom, 0.1, 0.0)
    assert d.tier is Tier.GATED
    # below θ_rec: the soft path runs
    guard = make_guard(make_critic(risk=0.45))
    _, d = guard.decide(PHI, nom, 0.1, 0.5)
    assert d.tier is Tier.SOFT_REJECTED
    # the actor's own box clamps the residual
    action, d = make_guard(make_critic(risk=0.9)).decide(PHI, np.array([0.9, -0.95]), 0.1, 1.0)
    np.testing.assert_allclose(action, [1.0, -1.0], atol=1e-6)


def test_speed_aware_entry_widens_delta_enter_by_the_stopping_distance() -> None:
    nom = np.array([0.1, 0.1])
    cfg = GuardConfig(recovery_enter=0.25, recovery_exit=0.35, recovery_braking=2.0)
    assert cfg.entry_clearance(1.2) == pytest.approx(0.25 + 1.44 / 4.0)
    assert cfg.entry_clearance(-1.0) == 0.25 and GuardConfig().entry_clearance(5.0) == 0.25
    # 0.5 from the wall at v_app 1.2: outside δ_enter, inside δ_enter + v²/(2·a) = 0.61
    fast = make_guard(make_critic(risk=0.6), recovery_braking=2.0)
    _, d = fast.decide(PHI, nom, 0.5, 1.2)
    assert d.tier is Tier.RECOVERY
    _, d = make_guard(make_critic(risk=0.6)).decide(PHI, nom, 0.5, 1.2)
    assert d.tier is Tier.SOFT_REJECTED  # the thesis's δ_enter alone
    fast.reset()
    _, d = fast.decide(PHI, nom, 0.5, 0.5)  # slow: 0.25 + 0.0625 < 0.5
    assert d.tier is Tier.SOFT_REJECTED


def test_reference_critic_decides_emergency() -> None:
    low_risk, high_risk = make_critic(risk=0.1), make_critic(risk=0.8)
    guard = make_guard(low_risk, reference=high_risk)
    _, d = guard.decide(PHI, ZERO, 0.1, 0.5)
    assert d.tier is Tier.RECOVERY and d.hard_risk_before == pytest.approx(0.1, abs=1e-6)
    guard = make_guard(high_risk, reference=low_risk)
    _, d = guard.decide(PHI, ZERO, 0.1, 0.5)
    assert d.tier is Tier.SOFT_REJECTED and d.triggers.c1
    # refresh(reference=...) swaps in new reference weights
    guard.refresh(reference=make_critic(risk=0.7))
    _, d = guard.decide(PHI, ZERO, 0.1, 0.5)
    assert d.tier is Tier.RECOVERY


def test_refresh_follows_updated_critic() -> None:
    critic = make_critic(risk=0.1)
    guard = make_guard(critic)
    assert guard.decide(PHI, ZERO, 1.0, 0.5)[1].tier is Tier.NOMINAL
    set_member(critic.q.q1, (logit(0.5), -3.0, 0.0), (soft_raw(1.0), 0.0, 0.0))
    assert guard.decide(PHI, ZERO, 0.1, 0.5)[1].tier is Tier.NOMINAL  # copy is stale
    guard.refresh(critic=critic)
    _, d = guard.decide(PHI, ZERO, 1.0, 0.5)
    assert d.tier is Tier.SOFT and d.triggers == Triggers(True, False, True)
    # the reference is tied to the critic, so it follows the refresh: Q̂_H = 0.5 >= θ_rec
    assert guard.decide(PHI, ZERO, 0.1, 0.5)[1].tier is Tier.RECOVERY
    guard.refresh(recovery=StandInRecovery(scale=0.25))
    assert guard.recovery is not None and guard.recovery.scale == 0.25


def test_hysteresis_lock_holds_until_exit_clearance() -> None:
    guard = make_guard(make_critic(risk=0.6))
    nom = np.array([0.0, 0.5])
    _, d = guard.decide(PHI, nom, 0.2, 0.5)
    assert d.tier is Tier.RECOVERY and d.lock_steps == 1
    # moving away (v_app < 0) would be gated, but the lock holds below recovery_exit
    for step, clearance in enumerate((0.26, 0.30, 0.349), start=2):
        action, d = guard.decide(PHI, nom, clearance, -1.0)
        assert d.tier is Tier.RECOVERY and d.lock_steps == step
        np.testing.assert_allclose(action, nom + REC_RESIDUAL, atol=1e-6)
        assert math.isnan(d.hard_risk_before)  # locked steps do not evaluate the critic
    action, d = guard.decide(PHI, nom, 0.35, -1.0)
    assert d.tier is Tier.GATED and d.lock_steps == 0 and not guard.lock.active[0]
    np.testing.assert_allclose(action, nom, atol=1e-7)
    # reset() clears a lock
    guard.decide(PHI, nom, 0.2, 0.5)
    assert guard.lock.active[0]
    guard.reset()
    _, d = guard.decide(PHI, nom, 0.3, -1.0)
    assert d.tier is Tier.GATED


def test_hysteresis_releases_after_max_lock() -> None:
    guard = make_guard(make_critic(risk=0.6), recovery_max_lock=3)
    tiers = [guard.decide(PHI, ZERO, 0.2, 0.5)[1]]
    tiers += [guard.decide(PHI, ZERO, 0.1, -1.0)[1] for _ in range(4)]
    assert [d.tier for d in tiers] == [Tier.RECOVERY] * 3 + [Tier.GATED] * 2
    assert [d.lock_steps for d in tiers] == [1, 2, 3, 0, 0]
    # released by max lock while the emergency still holds: a new lock starts at once
    guard.reset()
    steps = [guard.decide(PHI, ZERO, 0.1, 0.5)[1].lock_steps for _ in range(5)]
    assert steps == [1, 2, 3, 1, 2]


# --------------------------------------------------------------------------------------
# Geometry of the soft correction
# --------------------------------------------------------------------------------------


def test_projection_lands_in_ball_and_box() -> None:
    rng = np.random.default_rng(0)
    low, high = np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 2.0])
    for _ in range(200):
        center = rng.uniform(low, high)
        center[rng.integers(3)] = high[0] if rng.random() < 0.5 else low[0]
        center = np.clip(center, low, high)
        pts = center + rng.normal(scale=2.0, size=(16, 3))
        out = project_to_trust_region(pts.copy(), center, 0.5, low, high)
        assert np.all(np.linalg.norm(out - center, axis=1) <= 0.5 + 1e-12)
        assert np.all((out >= low) & (out <= high))
        inside = project_to_trust_region(center + 0.01, center, 0.5, low - 1, high + 1)
        np.testing.assert_allclose(inside, center + 0.01)  # interior points are kept


def test_candidates_are_uniform_in_the_ball() -> None:
    rng = np.random.default_rng(0)
    radius, k = 0.5, 4000
    centers = np.array([[0.0, 0.0], [1.0, -1.0]], dtype=np.float32)
    out = sample_trust_region(rng, centers, radius, LOW.astype(np.float32),
                              HIGH.astype(np.float32), np.empty((2, k, 2), dtype=np.float32))
    dist = np.linalg.norm(out - centers[:, None, :], axis=-1)
    assert np.all(dist <= radius + 1e-6) and np.all((out >= -1) & (out <= 1))
    # uniform in area: P(r <= δ/√2) = 1/2, P(r <= δ/2) = 1/4; isotropic around the centre
    assert np.mean(dist[0] <= radius / math.sqrt(2)) == pytest.approx(0.5, abs=0.03)
    assert np.mean(dist[0] <= radius / 2) == pytest.approx(0.25, abs=0.03)
    np.testing.assert_allclose(out[0].mean(axis=0), 0.0, atol=0.02)
    assert dist[0].max() > 0.49
    # a corner centre: clipped candidates stay in the box and the ball
    assert np.all(out[1, :, 0] <= 1.0) and np.all(out[1, :, 1] >= -1.0)
    # rows draw independently of how they are grouped
    a = sample_trust_region(np.random.default_rng(3), centers, radius, LOW, HIGH,
                            np.empty((2, 8, 2), dtype=np.float32))
    g = np.random.default_rng(3)
    b0 = sample_trust_region(g, centers[:1], radius, LOW, HIGH,
                             np.empty((1, 8, 2), dtype=np.float32))
    b1 = sample_trust_region(g, centers[1:], radius, LOW, HIGH,
                             np.empty((1, 8, 2), dtype=np.float32))
    np.testing.assert_array_equal(a, np.concatenate([b0, b1]))


def test_held_components_stay_at_the_centre_and_the_rest_is_uniform() -> None:
    """``free``: held components equal the centre; the free ones are uniform in their ball
    (in 2 free dimensions of 3, P(r <= δ/√2) = 1/2); no mask draws the same as all-free."""
    rng = np.random.default_rng(0)
    radius, k = 0.5, 4000
    centers = np.array([[0.1, -0.2, 0.3]], dtype=np.float32)
    low, high = -np.ones(3, dtype=np.float32), np.ones(3, dtype=np.float32)
    free = np.array([1.0, 0.0, 1.0], dtype=np.float32)
    out = sample_trust_region(rng, centers, radius, low, high,
                              np.empty((1, k, 3), dtype=np.float32), free=free)
    assert np.all(out[0, :, 1] == centers[0, 1])
    dist = np.linalg.norm(out[0] - centers[0], axis=-1)
    assert dist.max() <= radius + 1e-6
    assert np.mean(dist <= radius / math.sqrt(2)) == pytest.approx(0.5, abs=0.03)
    a = sample_trust_region(np.random.default_rng(5), centers, radius, low, high,
                            np.empty((1, 16, 3), dtype=np.float32))
    b = sample_trust_region(np.random.default_rng(5), centers, radius, low, high,
                            np.empty((1, 16, 3), dtype=np.float32), free=np.ones(3, np.float32))
    np.testing.assert_array_equal(a, b)


def test_held_component_is_never_corrected() -> None:
    """A critic whose risk falls fastest along a1: with a1 held, every accepted correction
    keeps a1 at the nominal and moves a0 instead; a held index outside the action or a
    repeated one is a ConfigError; JSON lists become tuples."""
    critic = make_critic(risk=0.5, slope=(-1.0, -3.0))
    base = dict(recovery=False, hard_high=0.0, hard_low=0.0, feasibility_margin=0.0,
                merit_threshold=0.0)
    free = make_guard(critic, **base)
    held = make_guard(critic, **base, held_action_dims=(1,))
    nom = np.array([0.0, 0.0])
    a_free, d_free = free.decide(PHI, nom, 1.0, 1.0)
    a_held, d_held = held.decide(PHI, nom, 1.0, 1.0)
    assert d_free.tier is Tier.SOFT and d_held.tier is Tier.SOFT
    assert abs(a_free[1]) > 0.1  # the unconstrained correction uses a1
    assert a_held[1] == 0.0 and a_held[0] > 0.02  # risk falls along +a0 too
    assert d_held.hard_risk_after < d_held.hard_risk_before
    with pytest.raises(ConfigError, match="outside the 2-dimensional action"):
        make_guard(critic, **base, held_action_dims=(2,))
    with pytest.raises(ConfigError, match="repeats"):
        GuardConfig(held_action_dims=(1, 1))
    with pytest.raises(ConfigError, match="held_action_dims"):
        GuardConfig(held_action_dims=(-1,))
    assert GuardConfig(held_action_dims=[0]).held_action_dims == (0,)  # type: ignore[arg-type]


@pytest.mark.parametrize("projection_steps", [0, 8])
def test_soft_actions_stay_in_trust_region_and_box(projection_steps: int) -> None:
    critic = random_critic(seed=21, gain=4.0)
    guard = Guardrail(critic, GuardConfig(recovery=False, hard_high=0.0, hard_low=0.0,
                                          feasibility_margin=0.0, merit_threshold=0.0,
                                          projection_steps=projection_steps),
                      LOW, HIGH)
    rng = np.random.default_rng(1)
    edges = [np.array([1.0, 1.0]), np.array([-1.0, 0.3]), np.array([0.999, -1.0])]
    n_soft = 0
    for i in range(120):
        nom = edges[i % 3] if i < 30 else rng.uniform(LOW, HIGH)
        phi = rng.normal(size=F_DIM)
        action, d = guard.decide(phi, nom, 1.0, 1.0)
        assert d.tier in (Tier.SOFT, Tier.SOFT_REJECTED)
        assert np.linalg.norm(action - nom) <= guard.config.trust_radius + 1e-5
        assert np.all(action >= LOW) and np.all(action <= HIGH)
        n_soft += d.tier is Tier.SOFT
        if d.tier is Tier.SOFT:
            assert d.hard_risk_after <= d.hard_risk_before
    assert n_soft > 30


# --------------------------------------------------------------------------------------
# Variants, batches and locks
# --------------------------------------------------------------------------------------


def _mixed_states(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    phi = rng.normal(size=(n, F_DIM))
    nom = rng.uniform(-1, 1, size=(n, A_DIM))
    clearance = rng.uniform(0.0, 0.6, size=n)
    approach = rng.uniform(-0.3, 0.7, size=n)
    return phi, nom, clearance, approach


def test_variants_do_not_cross() -> None:
    critic = make_critic(risk=0.55, slope=(-2.0, 1.0))
    phi, nom, clearance, approach = _mixed_states(200, seed=3)
    seen: dict[str, set[Tier]] = {}
    for name in ("guardrail", "soft_only", "recovery_only"):
        cfg = GuardConfig().variant(name)
        rec = StandInRecovery() if cfg.recovery else None
        guard = Guardrail(critic, cfg, LOW, HIGH, recovery=rec)
        seen[name] = {guard.decide(*row)[1].tier for row in zip(phi, nom, clearance, approach,
                                                                 strict=True)}
    assert {Tier.SOFT, Tier.RECOVERY, Tier.GATED} <= seen["guardrail"]
    assert Tier.RECOVERY not in seen["soft_only"] and Tier.SOFT in seen["soft_only"]
    assert not {Tier.SOFT, Tier.SOFT_REJECTED} & seen["recovery_only"]
    assert Tier.RECOVERY in seen["recovery_only"]


def test_decide_batch_equals_repeated_decide() -> None:
    critic = make_critic(risk=0.55, slope=(-2.0, 1.0))
    phi, nom, clearance, approach = _mixed_states(40, seed=8)
    single = make_guard(critic)
    batched = make_guard(critic)
    actions, tiers = batched.decide_batch(phi, nom, clearance, approach)
    assert actions.shape == (40, A_DIM) and tiers.shape == (40,)
    records = batched.last_records()
    for i in range(40):
        single.reset()  # lock=None means no hysteresis
        action, d = single.decide(phi[i], nom[i], clearance[i], approach[i])
        assert int(d.tier) == tiers[i]
        np.testing.assert_allclose(action, actions[i], atol=1e-5)
        assert records["accepted"][i] == d.accepted
        np.testing.assert_allclose(records["hard_risk_before"][i], d.hard_risk_before,
                                   atol=1e-6, equal_nan=True)
    assert {int(Tier.SOFT), int(Tier.RECOVERY), int(Tier.GATED)} <= set(tiers.tolist())
    # the batch larger than max_batch grows the buffers and agrees with itself
    small = Guardrail(critic, GuardConfig(), LOW, HIGH, recovery=StandInRecovery(),
                      max_batch=4)
    a2, t2 = small.decide_batch(phi, nom, clearance, approach)
    np.testing.assert_array_equal(t2, tiers)
    np.testing.assert_allclose(a2, actions, atol=1e-5)


def test_decide_batch_lock_matches_per_env_guards() -> None:
    critic = make_critic(risk=0.6)
    cfg = GuardConfig(soft_correction=False, recovery_max_lock=4)  # Recovery-only
    n_envs, steps = 5, 8
    rng = np.random.default_rng(4)
    guards = [Guardrail(critic, cfg, LOW, HIGH, recovery=StandInRecovery())
              for _ in range(n_envs)]
    vec = Guardrail(critic, cfg, LOW, HIGH, recovery=StandInRecovery())
    lock = RecoveryLock(n_envs)
    saw_locked_gate = False
    for _ in range(steps):
        phi, nom = rng.normal(size=(n_envs, F_DIM)), rng.uniform(-1, 1, (n_envs, A_DIM))
        clearance, approach = rng.uniform(0.0, 0.5, n_envs), rng.uniform(-0.5, 0.5, n_envs)
        actions, tiers = vec.decide_batch(phi, nom, clearance, approach, lock=lock)
        for i, g in enumerate(guards):
            action, d = g.decide(phi[i], nom[i], clearance[i], approach[i])
            assert int(d.tier) == tiers[i]
            np.testing.assert_allclose(action, actions[i], atol=1e-6)
            assert lock.steps[i] == d.lock_steps and lock.active[i] == g.lock.active[0]
            saw_locked_gate |= d.tier is Tier.RECOVERY and approach[i] <= cfg.approach_threshold
    assert saw_locked_gate  # hysteresis overrode the gate at least once
    lock.reset(0)
    assert not lock.active[0] and lock.steps[0] == 0


# --------------------------------------------------------------------------------------
# Inputs and isolation from torch
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.zeros(4), ZERO, 1.0, 0.5), r"features: expected shape \(3,\), got \(4,\)"),
        ((PHI, np.zeros(3), 1.0, 0.5), r"nominal_action: expected shape \(2,\), got \(3,\)"),
        ((np.array([0.0, np.nan, 0.0]), ZERO, 1.0, 0.5), "features: expected finite"),
        ((PHI, np.array([0.0, np.inf]), 1.0, 0.5), "nominal_action: expected finite"),
        ((PHI, np.array([0.0, 1.01]), 1.0, 0.5), r"action box .* got \[1\.01\]"),
        ((PHI, ZERO, float("nan"), 0.5), "clearance: expected a finite scalar"),
        ((PHI, ZERO, 1.0, np.array([0.5, 0.5])), r"approach_speed: .* shape \(2,\)"),
        ((PHI, ZERO, 1.0, "fast"), "approach_speed: expected a finite scalar"),
    ],
)
def test_decide_rejects_bad_inputs(args: tuple[object, ...], match: str) -> None:
    guard = make_guard(make_critic())
    with pytest.raises(InvalidInputError, match=match):
        guard.decide(*args)  # type: ignore[arg-type]


def test_decide_accepts_box_tolerance() -> None:
    action, d = make_guard(make_critic()).decide(PHI, np.array([1.0 + 5e-7, -1.0]), 1.0, 0.5)
    assert d.tier is Tier.NOMINAL and np.all(action <= HIGH)


def test_decide_batch_rejects_bad_inputs() -> None:
    guard = make_guard(make_critic())
    phi, nom, clr, app = _mixed_states(6, seed=0)
    with pytest.raises(InvalidInputError, match=r"features: expected shape \(B, 3\), got \(6, 2\)"):
        guard.decide_batch(phi[:, :2], nom, clr, app)
    with pytest.raises(InvalidInputError, match=r"nominal: expected shape \(6, 2\), got \(5, 2\)"):
        guard.decide_batch(phi, nom[:5], clr, app)
    bad = clr.copy()
    bad[2] = np.nan
    with pytest.raises(InvalidInputError, match=r"clearance: expected finite .*\[\[2\]\]"):
        guard.decide_batch(phi, nom, bad, app)
    outside = nom.copy()
    outside[3, 1] = -1.5
    with pytest.raises(InvalidInputError, match=r"action box.*\[\[3, 1\]\]"):
        guard.decide_batch(phi, outside, clr, app)
    with pytest.raises(InvalidInputError, match="RecoveryLock of length 6, got 2"):
        guard.decide_batch(phi, nom, clr, app, lock=RecoveryLock(2))


def test_guard_construction_errors() -> None:
    critic = make_critic()
    with pytest.raises(ConfigError, match="GuardConfig.recovery is True"):
        Guardrail(critic, GuardConfig(), LOW, HIGH)
    with pytest.raises(InvalidInputError, match=r"action_low: expected shape \(2,\), got \(3,\)"):
        Guardrail(critic, GuardConfig(recovery=False), np.zeros(3), HIGH)
    with pytest.raises(InvalidInputError, match="action_low <= action_high"):
        Guardrail(critic, GuardConfig(recovery=False), HIGH, LOW)
    with pytest.raises(InvalidInputError, match="expected a SafetyCritic"):
        Guardrail(nn.Linear(2, 2), GuardConfig(recovery=False), LOW, HIGH)

    class WrongSize(StandInRecovery):
        def __init__(self) -> None:
            super().__init__()
            self.net = nn.Sequential(nn.Linear(F_DIM + 1, 4), nn.ReLU(), nn.Linear(4, A_DIM))

    with pytest.raises(InvalidInputError, match=r"recovery: expected \(input, output\)"):
        Guardrail(critic, GuardConfig(), LOW, HIGH, recovery=WrongSize())


def test_decide_never_touches_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    critic = make_critic(risk=0.55, slope=(-2.0, 1.0))
    reference = make_critic(risk=0.7)
    actor = StandInRecovery()
    guard = Guardrail(critic, GuardConfig(), LOW, HIGH, recovery=actor, reference=reference)
    modules = (critic, reference, actor)
    before = [{k: v.clone() for k, v in m.state_dict().items()} for m in modules]

    def forbidden(*_: object, **__: object) -> None:
        raise AssertionError("torch called inside decide")

    for name in ("tensor", "as_tensor", "from_numpy", "matmul", "sigmoid", "tanh"):
        monkeypatch.setattr(torch, name, forbidden)
    monkeypatch.setattr(nn.Module, "__call__", forbidden)
    phi, nom, clearance, approach = _mixed_states(30, seed=6)
    tiers = {guard.decide(*row)[1].tier for row in zip(phi, nom, clearance, approach,
                                                        strict=True)}
    guard.decide_batch(phi, nom, clearance, approach, lock=RecoveryLock(30))
    monkeypatch.undo()
    assert {Tier.SOFT, Tier.RECOVERY} <= tiers
    for module, state in zip(modules, before, strict=True):
        for p in module.parameters():
            assert p.grad is None
        for k, v in module.state_dict().items():
            assert torch.equal(v, state[k]), k


def test_guard_module_has_no_training_imports() -> None:
    source = Path(inspect.getfile(guard_module)).read_text()
    for banned in ("torch.optim", "import optim", "CriticTrainer", "guardrl.training.recovery",
                   ".backward(", "print("):
        assert banned not in source, banned


def test_time_decisions_reports_each_tier() -> None:
    guard = make_guard(make_critic(risk=0.55, slope=(-2.0, 1.0)))
    phi, nom, clearance, approach = _mixed_states(60, seed=2)
    stats = time_decisions(guard, phi, nom, clearance, approach, reset_each=True)
    assert {"gated", "soft", "all"} <= set(stats)
    assert stats["all"]["count"] == 60.0
    assert sum(v["count"] for k, v in stats.items() if k != "all") == 60.0
    for v in stats.values():
        assert 0.0 < v["median_us"] <= v["p99_us"]
    assert stats["soft"]["median_us"] > stats["gated"]["median_us"]


def test_trace_codes_do_not_collide() -> None:
    from guardrl.evaluation.perturb import FORCED_TIER

    assert FORCED_TIER not in {int(t) for t in Tier}
