"""Property tests of the trained guard (the committed demo artifacts): for any in-range
safety features, geometry and nominal action, the executed action is finite and inside
the action box, inside the trust region on the soft tier, and the nominal action itself
on every pass-through tier."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guardrl.experiments import artifacts
from guardrl.runtime import config
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import Tier

LOW, HIGH = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
ROOT = artifacts.ARTIFACTS / "pointmaze-medium"


@pytest.fixture(scope="module")
def guards() -> dict[str, Guardrail]:
    return {variant: artifacts.load_guard("pointmaze-medium", ROOT / "online" / "seed0",
                                         ROOT / "critic" / "critic.pt", variant, LOW, HIGH)
            for variant in config.VARIANTS}


unit = st.floats(-1.0, 1.0, allow_nan=False)
state = st.tuples(
    st.floats(0.0, 2 * np.pi),            # direction of ĝ
    st.floats(-5.0, 5.0), st.floats(-5.0, 5.0),  # velocity
    st.floats(0.0, 12.0),                 # goal distance
    st.floats(-0.1, 1.0),                 # clearance d_obs
    st.tuples(unit, unit),                # nominal action
)


@settings(max_examples=150, deadline=None)
@given(state)
def test_executed_action_is_safe_to_execute(guards: dict[str, Guardrail],
                                            sample: tuple) -> None:  # type: ignore[type-arg]
    angle, vx, vy, goal, clearance, nominal = sample
    away = np.array([np.cos(angle), np.sin(angle)])
    approach = float(-(vx * away[0] + vy * away[1]))
    features = np.array([away[0], away[1], vx, vy, approach, goal, min(clearance / 0.5, 1.0)],
                        dtype=np.float32)
    a_nom = np.array(nominal, dtype=np.float32)
    for variant, guard in guards.items():
        guard.reset()
        action, decision = guard.decide(features, a_nom, clearance, approach)
        assert np.all(np.isfinite(action)), variant
        assert np.all(action >= LOW - 1e-6) and np.all(action <= HIGH + 1e-6), variant
        if decision.tier == Tier.SOFT:
            radius = guard.config.trust_radius
            assert np.linalg.norm(action - a_nom) <= radius + 1e-5, variant
            assert decision.hard_risk_before - decision.hard_risk_after >= \
                guard.config.feasibility_margin - 1e-7
        elif decision.tier != Tier.RECOVERY:
            np.testing.assert_array_equal(action, a_nom)
        if decision.tier == Tier.GATED:
            assert approach <= guard.config.approach_threshold
        if not guard.config.recovery:
            assert decision.tier != Tier.RECOVERY
        if not guard.config.soft_correction:
            assert decision.tier not in (Tier.SOFT, Tier.SOFT_REJECTED)
