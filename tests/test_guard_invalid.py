"""Fail-safe handling of invalid input by the runtime guard (``GuardConfig.on_invalid``),
on the committed PointMaze demo artifacts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from guardrl.errors import ConfigError, InvalidInputError
from guardrl.experiments import artifacts
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import RecoveryLock, Tier

LOW, HIGH = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
ROOT = artifacts.ARTIFACTS / "pointmaze-medium"
MODES = ("raise", "stop", "recovery")

# A valid state close to an obstacle and approaching it (exercises the critic).
FEATURES = np.array([1.0, 0.0, -0.8, 0.1, 0.8, 3.0, 0.3], dtype=np.float32)
NOMINAL = np.array([-0.6, 0.2], dtype=np.float32)
CLEARANCE, APPROACH = 0.15, 0.8

BAD = {
    "nan features": (np.array([np.nan, *FEATURES[1:]], dtype=np.float32), NOMINAL,
                     "features", "finite"),
    "wrong-shape features": (FEATURES[:5], NOMINAL, "features", "shape"),
    "nan nominal": (FEATURES, np.array([np.nan, 0.0], dtype=np.float32),
                    "nominal_action", "finite"),
    "out-of-box nominal": (FEATURES, np.array([1.5, 0.0], dtype=np.float32),
                           "nominal action", "action box"),
}


@pytest.fixture(scope="module")
def base() -> Guardrail:
    return artifacts.load_guard("pointmaze-medium", ROOT / "online" / "seed0",
                               ROOT / "critic" / "critic.pt", "guardrail", LOW, HIGH)


def with_mode(guard: Guardrail, mode: str) -> Guardrail:
    """The same critic/reference/Recovery objects under ``on_invalid=mode``, fresh state."""
    cfg = dataclasses.replace(guard.config, on_invalid=mode)
    return Guardrail(guard.critic, cfg, LOW, HIGH, recovery=guard.recovery,
                     reference=guard.reference)


@pytest.mark.parametrize("case", list(BAD))
def test_raise_mode_raises_an_informative_error(base: Guardrail, case: str) -> None:
    phi, nom, name, what = BAD[case]
    guard = with_mode(base, "raise")
    with pytest.raises(InvalidInputError) as info:
        guard.decide(phi, nom, CLEARANCE, APPROACH)
    msg = str(info.value)
    assert name in msg and what in msg and "expected" in msg and "got" in msg


@pytest.mark.parametrize("case", list(BAD))
def test_stop_mode_executes_zero_effort(base: Guardrail, case: str) -> None:
    phi, nom, name, _ = BAD[case]
    guard = with_mode(base, "stop")
    action, d = guard.decide(phi, nom, CLEARANCE, APPROACH)
    assert action.dtype == np.float32 and action.shape == (2,)
    np.testing.assert_array_equal(action, np.zeros(2, dtype=np.float32))
    assert d.tier is Tier.INVALID and d.tier.label == "invalid"
    assert name in d.invalid_reason
    with pytest.raises(InvalidInputError) as info:
        with_mode(base, "raise").decide(phi, nom, CLEARANCE, APPROACH)
    assert d.invalid_reason == str(info.value)
    assert d.as_dict()["invalid_reason"] == d.invalid_reason
    assert not d.accepted and d.lock_steps == 0 and np.isnan(d.hard_risk_before)


@pytest.mark.parametrize("case", list(BAD))
def test_recovery_mode_executes_a_finite_in_box_action(base: Guardrail, case: str) -> None:
    phi, nom, _, _ = BAD[case]
    guard = with_mode(base, "recovery")
    action, d = guard.decide(phi, nom, CLEARANCE, APPROACH)
    assert action.shape == (2,) and np.all(np.isfinite(action))
    assert np.all(action >= LOW) and np.all(action <= HIGH)
    assert d.tier is Tier.INVALID and d.invalid_reason


def test_recovery_mode_uses_the_actor_on_sanitised_input(base: Guardrail) -> None:
    guard = with_mode(base, "recovery")
    assert guard.recovery is not None
    phi = FEATURES.copy()
    phi[0] = np.inf
    action, _ = guard.decide(phi, np.array([np.nan, 0.0]), CLEARANCE, APPROACH)
    clean = FEATURES.copy()
    clean[0] = 0.0
    np.testing.assert_allclose(action, guard.recovery(clean, np.zeros(2)), atol=1e-6)


def test_recovery_mode_without_actor_falls_back_to_stop(base: Guardrail) -> None:
    cfg = dataclasses.replace(base.config, on_invalid="recovery").variant("soft_only")
    guard = Guardrail(base.critic, cfg, LOW, HIGH, reference=base.reference)
    phi, nom, _, _ = BAD["nan features"]
    action, d = guard.decide(phi, nom, CLEARANCE, APPROACH)
    np.testing.assert_array_equal(action, np.zeros(2, dtype=np.float32))
    assert d.tier is Tier.INVALID


def test_stop_is_the_clipped_box_midpoint(base: Guardrail) -> None:
    low, high = np.array([0.2, -1.0]), np.array([1.0, 0.0])
    cfg = dataclasses.replace(base.config, on_invalid="stop")
    guard = Guardrail(base.critic, cfg, low, high, recovery=base.recovery,
                      reference=base.reference)
    action, _ = guard.decide(FEATURES, np.array([np.nan, 0.0]), CLEARANCE, APPROACH)
    np.testing.assert_allclose(action, [0.6, -0.5], atol=1e-7)


def test_invalid_scalars_use_the_fail_safe(base: Guardrail) -> None:
    for clearance, approach in ((np.nan, APPROACH), (CLEARANCE, np.inf), (CLEARANCE, [1, 2])):
        action, d = with_mode(base, "stop").decide(FEATURES, NOMINAL, clearance, approach)
        np.testing.assert_array_equal(action, np.zeros(2, dtype=np.float32))
        assert d.tier is Tier.INVALID and d.invalid_reason


def test_valid_input_is_decided_identically_in_every_mode(base: Guardrail) -> None:
    rng = np.random.default_rng(0)
    guards = {mode: with_mode(base, mode) for mode in MODES}
    for _ in range(40):
        phi = FEATURES + rng.normal(0.0, 0.2, FEATURES.shape).astype(np.float32)
        nom = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
        clearance, approach = float(rng.uniform(0.0, 0.5)), float(rng.uniform(-0.5, 1.0))
        results = {m: g.decide(phi, nom, clearance, approach) for m, g in guards.items()}
        ref_action, ref_d = results["raise"]
        assert ref_d.tier is not Tier.INVALID and ref_d.invalid_reason == ""
        for action, d in results.values():
            np.testing.assert_array_equal(action, ref_action)
            assert d.tier is ref_d.tier and d.invalid_reason == ""


def test_decide_batch_raise_mode_raises(base: Guardrail) -> None:
    guard = with_mode(base, "raise")
    with pytest.raises(InvalidInputError, match="features.*finite"):
        guard.decide_batch(np.full((1, 7), np.nan), NOMINAL[None], np.ones(1), np.ones(1))
    with pytest.raises(InvalidInputError, match="nominal.*shape"):  # shapes always raise
        with_mode(base, "stop").decide_batch(FEATURES[None], NOMINAL[None, :1], np.ones(1),
                                             np.ones(1))


def _batch_states(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n`` valid states near an obstacle: gated, triggered and emergency ones mixed."""
    rng = np.random.default_rng(3)
    phi = (FEATURES + rng.normal(0.0, 0.2, (n, FEATURES.size))).astype(np.float32)
    nom = rng.uniform(-1.0, 1.0, (n, 2)).astype(np.float32)
    return phi, nom, rng.uniform(0.0, 0.5, n), rng.uniform(-0.3, 1.0, n)


@pytest.mark.parametrize("mode", ["stop", "recovery"])
def test_decide_batch_fail_safes_row_by_row(base: Guardrail, mode: str) -> None:
    """16 envs, 3 bad: the 3 get decide's fail-safe; the 13 are decided exactly as a batch
    of those 13 alone and as decide decides each (to float32 rounding: BLAS rounds a
    matrix product differently for different numbers of rows)."""
    phi, nom, clr, app = _batch_states(16)
    phi[2, 0] = np.nan
    nom[7] = (1.5, 0.0)
    app[11] = np.inf
    bad = [2, 7, 11]
    good = [i for i in range(16) if i not in bad]
    forced = dataclasses.replace(base.config, hard_high=0.0, hard_low=0.0)
    batch, only_good, alone = (with_mode(base, mode) for _ in range(3))
    for guard in (batch, only_good, alone):
        guard.config = dataclasses.replace(forced, on_invalid=mode)
    lock = RecoveryLock(16)
    actions, tiers = batch.decide_batch(phi, nom, clr, app, lock=lock)
    records = batch.last_records()
    good_actions, good_tiers = only_good.decide_batch(phi[good], nom[good], clr[good],
                                                      app[good], lock=RecoveryLock(13))
    np.testing.assert_array_equal(actions[good], good_actions)
    np.testing.assert_array_equal(tiers[good], good_tiers)
    seen = set()
    for i in range(16):
        alone.reset()
        action, d = alone.decide(phi[i], nom[i], float(clr[i]), float(app[i]))
        if i in bad:
            np.testing.assert_array_equal(actions[i], action)
        else:
            np.testing.assert_allclose(actions[i], action, rtol=0, atol=1e-6)
        assert tiers[i] == int(d.tier) and records["invalid_reason"][i] == d.invalid_reason
        assert (d.tier is Tier.INVALID) == (i in bad)
        assert lock.active[i] == (d.tier is Tier.RECOVERY)
        seen.add(d.tier)
    assert {Tier.GATED, Tier.RECOVERY, Tier.INVALID} <= seen and seen & {Tier.SOFT,
                                                                      Tier.SOFT_REJECTED}
    assert np.isnan(records["hard_risk_before"][bad]).all()
    # the next call continues the valid rows' locks and leaves the bad rows' alone
    lock.active[2] = True
    lock.steps[2] = 3
    batch.decide_batch(phi, nom, clr, app, lock=lock)
    assert lock.active[2] and lock.steps[2] == 3


@pytest.mark.parametrize("bad", ["Stop", "ignore", "", None, 1])
def test_bad_on_invalid_is_a_config_error(bad: object) -> None:
    with pytest.raises(ConfigError, match="on_invalid.*'raise', 'stop', 'recovery'"):
        GuardConfig(on_invalid=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["Settled", "motion", "", None, 1])
def test_bad_recovery_release_is_a_config_error(bad: object) -> None:
    with pytest.raises(ConfigError, match="recovery_release.*'exit', 'settled'"):
        GuardConfig(recovery_release=bad)  # type: ignore[arg-type]


def test_deploy_override_that_contradicts_the_variant_is_refused() -> None:
    """A deploy override may not silently lose to the variant's own switches: asking the
    Full guard for ``recovery: False`` is an error that names the variant to use."""
    args = ("pointmaze-medium", ROOT / "online" / "seed0", ROOT / "critic" / "critic.pt")
    with pytest.raises(ConfigError, match="soft_only|variant 'guardrail'"):
        artifacts.load_guard(*args, "guardrail", LOW, HIGH, {"guard": {"recovery": False}})
    guard = artifacts.load_guard(*args, "soft_only", LOW, HIGH, {"guard": {"recovery": False}})
    assert guard.config.recovery is False and guard.config.soft_correction is True
