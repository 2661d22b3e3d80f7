"""Warm at load: the guard runs every compiled path at construction, without changing any
decision, and the cold-start benchmark measures the first decision of a fresh process."""

from __future__ import annotations

import numpy as np
import pytest

import guardrl
from guardrl.evaluation import latency
from guardrl.experiments import artifacts
from guardrl.runtime.config import forced_config
from guardrl.runtime.guard import Guardrail

BUNDLE = artifacts.ARTIFACTS / "pointmaze-medium" / "guard.guardrl"


def _states(n: int) -> latency.RecordedStates:
    rng = np.random.default_rng(5)
    feats = (np.array([1.0, 0.0, -0.8, 0.1, 0.8, 3.0, 0.3])
             + rng.normal(0.0, 0.2, (n, 7))).astype(np.float32)
    return latency.RecordedStates(
        features=feats, nominal=rng.uniform(-1.0, 1.0, (n, 2)).astype(np.float32),
        clearance=rng.uniform(0.0, 0.5, n), approach=rng.uniform(-0.3, 1.0, n),
        episode_starts=np.array([0]))


@pytest.mark.parametrize("path", ["deployed", "soft", "recovery"])
def test_warm_up_changes_no_decision(path: str) -> None:
    warm = guardrl.load(BUNDLE)
    assert warm.warm_up_seconds > 0.0
    cold = Guardrail(warm.critic, warm.config, warm.action_low, warm.action_high,
                     recovery=warm.recovery, reference=warm.reference, warm=False)
    assert cold.warm_up_seconds == 0.0
    for guard in (warm, cold):
        if path != "deployed":
            guard.config = forced_config(guard.config, path)
    states = _states(30)
    warm.warm_up()  # again, mid-episode: the lock and the generator are restored
    for i in range(len(states)):
        args = (states.features[i], states.nominal[i], float(states.clearance[i]),
                float(states.approach[i]))
        a, d = warm.decide(*args)
        b, e = cold.decide(*args)
        np.testing.assert_array_equal(a, b)
        assert d.tier is e.tier and d.lock_steps == e.lock_steps


def test_cold_start_times_the_first_decision_of_a_fresh_process() -> None:
    out = latency.cold_start(BUNDLE, _states(5), paths=("soft",))
    soft = out["soft"]
    assert soft["first_tier"] in ("soft", "soft_rejected")
    assert soft["first_us"] > 0.0 and soft["next_median_us"] > 0.0
    assert 0.0 < soft["warm_up_seconds"] <= soft["load_seconds"]
    assert sum(soft["tiers"].values()) == 5
