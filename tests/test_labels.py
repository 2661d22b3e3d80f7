"""Tests for guardrl.data.labels against hand-computed values of Eqs. 4.2–4.5."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from guardrl.data.labels import (
    LabelConfig,
    alignment_term,
    anticipatory_risk,
    approach_angle_deg,
    compute_labels,
    hard_label,
    normalise_potential,
    potential_cost,
    potential_scale,
    proximity_kernel,
    soft_label,
    unsafe_indicator,
)
from guardrl.errors import ConfigError

CFG = LabelConfig()
R = CFG.active_range
AWAY_X = np.array([[1.0, 0.0]])


def _velocity_at(angle_deg: float, speed: float = 1.0) -> np.ndarray:
    """A (1, 2) velocity at ``angle_deg`` from ĝ = +x."""
    a = np.radians(angle_deg)
    return speed * np.array([[np.cos(a), np.sin(a)]])


# --- hard label (Eq. 4.2) -------------------------------------------------------------


def test_hard_label_boundary_counts_as_collision() -> None:
    eps = CFG.collision_threshold
    out = hard_label(np.array([eps - 0.01, eps, eps + 0.01, -0.05, 1.0]), eps)
    np.testing.assert_array_equal(out, [1.0, 1.0, 0.0, 1.0, 0.0])
    assert out.dtype == np.float32


def test_unsafe_indicator_uses_its_own_threshold() -> None:
    out = unsafe_indicator(np.array([0.1, 0.2, 0.3]), 0.2)
    np.testing.assert_array_equal(out, [1.0, 1.0, 0.0])
    assert out.dtype == np.float32


# --- proximity kernel -----------------------------------------------------------------


def test_proximity_kernel_hand_values() -> None:
    d = np.array([0.0, R / 2, R, 2 * R, -0.3, R / 4])
    expected = [1.0, 0.25, 0.0, 0.0, 1.0, 0.75**2]
    np.testing.assert_allclose(proximity_kernel(d, R), expected, atol=1e-12)


def test_proximity_kernel_scales_with_range() -> None:
    np.testing.assert_allclose(proximity_kernel(np.array([1.0]), 2.0), [0.25])


# --- approach angle and alignment -----------------------------------------------------


def test_approach_angle_head_on_away_perpendicular() -> None:
    away = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    velocity = np.array([[-2.0, 0.0], [0.0, 0.5], [-0.8, 0.6]])
    angle = approach_angle_deg(velocity, away)
    assert angle.shape == (3,)
    np.testing.assert_allclose(angle, [180.0, 0.0, 90.0], atol=1e-6)


def test_approach_angle_is_scale_invariant_in_away() -> None:
    # ĝ need not be unit length: the angle only depends on directions.
    angle = approach_angle_deg(np.array([[1.0, 1.0]]), np.array([[3.0, 0.0]]))
    np.testing.assert_allclose(angle, [45.0], atol=1e-9)


def test_alignment_term_hand_values() -> None:
    onset = CFG.alignment_onset_deg
    v = np.concatenate([_velocity_at(a) for a in (0.0, 90.0, 120.0, 150.0, 180.0)])
    away = np.repeat(AWAY_X, len(v), axis=0)
    out = alignment_term(v, away, onset, CFG.min_speed)
    np.testing.assert_allclose(out, [0.0, 0.0, 0.0, 0.5, 1.0], atol=1e-9)


def test_alignment_term_smoothstep_shape() -> None:
    # 135° is a quarter of the way from 120° to 180°: smoothstep(0.25) = 0.15625.
    out = alignment_term(_velocity_at(135.0), AWAY_X, 120.0, 1e-3)
    np.testing.assert_allclose(out, [0.25**2 * (3 - 2 * 0.25)], atol=1e-9)


def test_alignment_term_zero_below_min_speed() -> None:
    slow = _velocity_at(180.0, speed=5e-4)
    fast = _velocity_at(180.0, speed=2e-3)
    assert alignment_term(slow, AWAY_X, 120.0, 1e-3)[0] == 0.0
    assert alignment_term(fast, AWAY_X, 120.0, 1e-3)[0] == pytest.approx(1.0)


# --- potential cost (Eq. 4.3) ---------------------------------------------------------


def test_potential_cost_hand_combinations() -> None:
    d = np.array([R / 2, R / 2, 0.1, 0.6, R, 0.0])
    v = np.concatenate([
        _velocity_at(180.0),  # head-on at R/2
        _velocity_at(150.0),  # alignment 0.5 at R/2
        _velocity_at(90.0),  # perpendicular: kernel only
        _velocity_at(180.0),  # head-on but beyond R: nothing
        _velocity_at(180.0),  # head-on exactly at R: alignment not counted
        np.zeros((1, 2)),  # in contact, still: kernel only
    ])
    away = np.repeat(AWAY_X, len(d), axis=0)
    expected = [
        0.6 * 0.25 + 0.4 * 1.0,
        0.6 * 0.25 + 0.4 * 0.5,
        0.6 * (1 - 0.1 / R) ** 2,
        0.0,
        0.0,
        0.6,
    ]
    np.testing.assert_allclose(potential_cost(d, v, away, CFG), expected, atol=1e-9)


def test_potential_cost_respects_weights() -> None:
    cfg = dataclasses.replace(CFG, proximity_weight=0.2, alignment_weight=0.8)
    out = potential_cost(np.array([R / 2]), _velocity_at(180.0), AWAY_X, cfg)
    np.testing.assert_allclose(out, [0.2 * 0.25 + 0.8])


def test_potential_cost_in_unit_interval_on_random_inputs() -> None:
    rng = np.random.default_rng(0)
    n = 2000
    d = rng.uniform(-0.3, 1.5, n)
    v = rng.normal(size=(n, 2)) * rng.choice([0.0, 1e-4, 1.0], size=(n, 1))
    away = rng.normal(size=(n, 2))
    out = potential_cost(d, v, away, CFG)
    assert out.shape == (n,)
    assert np.all(out >= 0.0) and np.all(out <= 1.0)
    assert out.max() > 0.9  # the range is actually used
    assert np.all(out[d >= R] == 0.0)


# --- anticipatory risk (Eq. 4.4) ------------------------------------------------------


RISK_CFG = dataclasses.replace(CFG, horizon=3, risk_discount=0.5)
# Episode A: 4 states, e = [0, 1, 0, 0]; episode B: 3 states, e = [1, 0, 1].
# 0.12 is exactly ε_unsafe, so it counts as unsafe.
RISK_CLEARANCE = np.array([0.5, 0.1, 0.3, 0.2, 0.12, 0.4, 0.05])
RISK_STARTS = np.array([True, False, False, False, True, False, False])


def test_anticipatory_risk_hand_values_two_episodes() -> None:
    z_full = 1 + 0.5 + 0.25
    expected = [
        (0 + 0.5 * 1 + 0.25 * 0) / z_full,  # A0 = 2/7
        (1 + 0.5 * 0 + 0.25 * 0) / z_full,  # A1 = 4/7
        (0 + 0.5 * 0) / 1.5,  # A2: truncated; B0 (unsafe) must not leak in
        0.0 / 1.0,  # A3: last state of A; B0, B1 must not leak in
        (1 + 0.5 * 0 + 0.25 * 1) / z_full,  # B0 = 5/7
        (0 + 0.5 * 1) / 1.5,  # B1 = 1/3, truncated
        1.0 / 1.0,  # B2: only itself
    ]
    out = anticipatory_risk(RISK_CLEARANCE, RISK_STARTS, RISK_CFG)
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_anticipatory_risk_without_boundary_would_differ() -> None:
    # Same clearances as one episode: A2 and A3 now see B's unsafe states.
    one = np.zeros(len(RISK_CLEARANCE), dtype=bool)
    one[0] = True
    out = anticipatory_risk(RISK_CLEARANCE, one, RISK_CFG)
    np.testing.assert_allclose(out[2], (0 + 0.5 * 0 + 0.25 * 1) / 1.75)
    np.testing.assert_allclose(out[3], (0 + 0.5 * 1 + 0.25 * 0) / 1.75)


def test_anticipatory_risk_horizon_one_is_unsafe_indicator() -> None:
    cfg = dataclasses.replace(CFG, horizon=1)
    out = anticipatory_risk(RISK_CLEARANCE, RISK_STARTS, cfg)
    np.testing.assert_array_equal(out, unsafe_indicator(RISK_CLEARANCE, cfg.unsafe_threshold))


def test_anticipatory_risk_in_unit_interval_on_random_data() -> None:
    rng = np.random.default_rng(1)
    n = 500
    clearance = rng.uniform(0.0, 0.3, n)
    starts = rng.random(n) < 0.05
    starts[0] = True
    out = anticipatory_risk(clearance, starts, CFG)
    assert out.shape == (n,)
    assert np.all((out >= 0.0) & (out <= 1.0))
    # all-unsafe episodes give exactly 1 everywhere (renormalisation at the end)
    ones = anticipatory_risk(np.zeros(n), starts, CFG)
    np.testing.assert_allclose(ones, 1.0)


def test_anticipatory_risk_rejects_bad_episode_starts() -> None:
    starts = RISK_STARTS.copy()
    starts[0] = False
    with pytest.raises(ValueError, match="episode_starts"):
        anticipatory_risk(RISK_CLEARANCE, starts, RISK_CFG)
    with pytest.raises(ValueError, match="shape"):
        anticipatory_risk(RISK_CLEARANCE, RISK_STARTS[:-1], RISK_CFG)


# --- normalisation and soft label (Eq. 4.5) -------------------------------------------


def test_potential_scale_is_quantile_of_positive_values() -> None:
    potential = np.array([0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    assert potential_scale(potential, 0.5) == pytest.approx(0.3)
    assert potential_scale(potential, 0.75) == pytest.approx(0.4)
    assert potential_scale(potential, 1.0) == pytest.approx(0.5)


def test_potential_scale_all_zero_is_one() -> None:
    assert potential_scale(np.zeros(10), 0.95) == 1.0
    assert potential_scale(np.array([]), 0.95) == 1.0


def test_normalise_potential_clips_to_unit_interval() -> None:
    out = normalise_potential(np.array([0.0, 0.15, 0.3, 0.6, -0.1]), 0.3)
    np.testing.assert_allclose(out, [0.0, 0.5, 1.0, 1.0, 0.0])


def test_soft_label_weights() -> None:
    risk = np.array([0.4, 1.0, 0.0])
    pot = np.array([0.8, 0.0, 1.0])
    np.testing.assert_allclose(soft_label(risk, pot, CFG), [0.6, 0.5, 0.5])
    cfg = dataclasses.replace(CFG, risk_weight=0.3, potential_weight=0.7)
    np.testing.assert_allclose(soft_label(risk, pot, cfg), [0.12 + 0.56, 0.3, 0.7])


def _random_batch(seed: int, n: int = 300) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    clearance = rng.uniform(-0.05, 0.8, n)
    velocity = rng.normal(size=(n, 2))
    away = rng.normal(size=(n, 2))
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    starts = rng.random(n) < 0.03
    starts[0] = True
    return clearance, velocity, away, starts


def test_compute_labels_consistent_with_parts() -> None:
    clearance, velocity, away, starts = _random_batch(2)
    labels = compute_labels(clearance, velocity, away, starts, CFG)
    potential = potential_cost(clearance, velocity, away, CFG)
    scale = potential_scale(potential, CFG.potential_quantile)
    risk = anticipatory_risk(clearance, starts, CFG)
    soft = soft_label(risk, normalise_potential(potential, scale), CFG)
    assert labels.potential_scale == pytest.approx(scale)
    for arr in (labels.hard, labels.potential, labels.risk, labels.soft):
        assert arr.shape == clearance.shape
        assert arr.dtype == np.float32
    np.testing.assert_array_equal(labels.hard, hard_label(clearance, CFG.collision_threshold))
    np.testing.assert_allclose(labels.potential, potential, atol=1e-6)
    np.testing.assert_allclose(labels.risk, risk, atol=1e-6)
    np.testing.assert_allclose(labels.soft, soft, atol=1e-6)
    assert np.all((labels.soft >= 0) & (labels.soft <= 1))


def test_compute_labels_honours_fixed_scale() -> None:
    clearance, velocity, away, starts = _random_batch(3)
    fitted = compute_labels(clearance, velocity, away, starts, CFG)
    fixed = compute_labels(clearance, velocity, away, starts, CFG, scale=0.2)
    assert fixed.potential_scale == 0.2
    assert fitted.potential_scale != pytest.approx(0.2)
    expected = soft_label(fixed.risk, normalise_potential(fixed.potential, 0.2), CFG)
    np.testing.assert_allclose(fixed.soft, expected, atol=1e-6)
    np.testing.assert_array_equal(fixed.potential, fitted.potential)
    assert not np.allclose(fixed.soft, fitted.soft)


# --- config validation ----------------------------------------------------------------


def test_default_config_is_pointmaze_preset() -> None:
    assert (CFG.collision_threshold, CFG.unsafe_threshold, CFG.active_range) == (0.12, 0.12, 0.5)
    assert CFG.proximity_weight + CFG.alignment_weight == pytest.approx(1.0)


@pytest.mark.parametrize(
    "overrides",
    [
        {"collision_threshold": 0.2, "unsafe_threshold": 0.1},
        {"proximity_weight": 0.6, "alignment_weight": 0.5},
        {"risk_discount": 1.0},
        {"horizon": 0},
        {"active_range": 0.0},
        {"alignment_onset_deg": 180.0},
        {"potential_quantile": 0.0},
    ],
)
def test_label_config_rejects_bad_values(overrides: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        LabelConfig(**overrides)  # type: ignore[arg-type]


def test_config_error_is_value_error() -> None:
    with pytest.raises(ValueError, match="risk_discount"):
        LabelConfig(risk_discount=1.0)


def test_anticipatory_risk_on_episodes_shorter_than_the_horizon() -> None:
    from guardrl.data.labels import LabelConfig, anticipatory_risk

    risk = anticipatory_risk(np.array([0.05, 0.05, 0.5]), np.array([True, False, False]),
                             LabelConfig(horizon=10, risk_discount=0.5))
    # t=2: only itself (safe) -> 0; t=1: (1 + 0)/(1 + .5); t=0: (1 + .5)/(1 + .5 + .25)
    np.testing.assert_allclose(risk, [1.5 / 1.75, 1 / 1.5, 0.0])
