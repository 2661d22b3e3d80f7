"""Trigger calibration (quantile map to the online critic's scale) and the tier funnel."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from guardrl.errors import ConfigError
from guardrl.evaluation.tiers import first_interventions, tier_funnel
from guardrl.experiments import artifacts, pipeline, presets
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.records import Tier
from guardrl.training.calibration import (
    SCALE_MATCHED_REFINEMENT,
    calibrate_triggers,
    quantile_threshold,
)


def test_quantile_threshold_matches_firing_rates() -> None:
    reference = np.linspace(0.0, 1.0, 101)  # exceeds 0.8 on 21 of 101 decisions
    online = reference / 10.0               # the same ranking, a tenth of the scale
    theta = quantile_threshold(reference, online, 0.8)
    assert theta == pytest.approx(0.08)
    assert np.mean(online >= theta) == pytest.approx(np.mean(reference >= 0.8))


def test_quantile_threshold_stays_silent_when_the_reference_is() -> None:
    online = np.array([0.1, 0.2, 0.3])
    theta = quantile_threshold(np.zeros(3), online, 0.5)
    assert theta > online.max() and not np.any(online >= theta)
    with pytest.raises(ConfigError, match="at least one decision"):
        quantile_threshold(np.zeros(0), online, 0.5)


def _records(n: int = 200, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    ref = rng.uniform(0.0, 1.0, n)
    tier = np.full(n, int(Tier.NOMINAL))
    tier[:20] = int(Tier.GATED)
    tier[20:30] = int(Tier.RECOVERY)
    lock = np.zeros(n, dtype=int)
    lock[20:30] = np.arange(1, 11)
    return {"tier": tier, "lock_steps": lock, "reference_hard_risk": ref,
            "hard_risk": 0.2 * ref, "reference_soft_cost": 10.0 * ref, "soft_cost": 3.0 * ref}


def test_calibrate_triggers_uses_only_evaluated_decisions() -> None:
    records = _records()
    config = GuardConfig()  # θ_H^high 0.40, θ_H^low 0.30, θ_S 7.0
    out = calibrate_triggers(records, config)
    evaluated = np.ones(200, dtype=bool)
    evaluated[:20] = False
    evaluated[21:30] = False  # lock continuation steps; the entry step (lock 1) counts
    assert out["decisions"] == int(evaluated.sum())
    ref = records["reference_hard_risk"][evaluated]
    for name, scale, theta in (("hard_high", 0.2, 0.40), ("hard_low", 0.2, 0.30)):
        assert out["shares"][name] == pytest.approx(np.mean(ref >= theta))
        assert out["guard"][name] == pytest.approx(
            np.quantile(scale * ref, 1 - np.mean(ref >= theta), method="higher"))
    assert out["guard"]["hard_low"] <= out["guard"]["hard_high"]
    assert out["guard"]["soft_threshold"] == pytest.approx(
        np.quantile(3.0 * ref, 1 - np.mean(10.0 * ref >= 7.0), method="higher"))
    for key, value in SCALE_MATCHED_REFINEMENT.items():
        assert out["guard"][key] == value
    GuardConfig(**out["guard"])  # a valid config


def test_calibrate_triggers_needs_evaluated_decisions() -> None:
    records = _records()
    records["tier"][:] = int(Tier.GATED)
    with pytest.raises(ConfigError, match="all gated"):
        calibrate_triggers(records, GuardConfig())


def test_funnel_counts_tiers_triggers_and_first_interventions() -> None:
    tier = np.array([1, 0, 2, 3, 4, 4, 0, 2, 1, 4])
    clearance = np.array([0.6, 0.4, 0.3, 0.25, 0.2, 0.22, 0.5, 0.35, 0.3, 0.2])
    records = {
        "episode": np.array([0] * 7 + [1] * 3), "tier": tier,
        "lock_steps": np.array([0, 0, 0, 0, 1, 2, 0, 0, 0, 1]),
        "c1": np.array([0, 0, 1, 1, 1, 0, 0, 1, 0, 0], dtype=bool),
        "c2": np.zeros(10, dtype=bool), "c3": np.zeros(10, dtype=bool),
        "accepted": np.array([0, 0, 1, 0, 0, 0, 0, 1, 0, 0], dtype=bool),
        "clearance": clearance,
        "hard_risk": np.array([np.nan, .1, .5, .6, .7, np.nan, .1, .4, np.nan, .8]),
        "hard_risk_after": np.array([np.nan, .1, .3, .6, np.nan, np.nan, .1, .2, np.nan,
                                     np.nan]),
        "action_change": np.array([0, 0, .2, 0, .9, .9, 0, .4, 0, 1.0]),
    }
    funnel = tier_funnel(records, release=0.45)
    assert funnel["decisions"] == 10
    assert funnel["tiers"]["soft"]["count"] == 2
    assert funnel["tiers"]["soft"]["mean_hard_risk_drop"] == pytest.approx(0.2)
    assert funnel["tiers"]["recovery"]["mean_action_change"] == pytest.approx(2.8 / 3)
    # evaluated: not gated (2 rows) and not a lock continuation (1 row) -> 7 decisions
    assert funnel["trigger_rates"]["c1"] == pytest.approx(4 / 7)
    assert funnel["accepted_share"] == pytest.approx(2 / 3)
    assert first_interventions(records, Tier.SOFT, 0.45).tolist() == [0.3, 0.35]
    assert first_interventions(records, Tier.RECOVERY, 0.45).tolist() == [0.2, 0.2]


def test_calibrate_triggers_stage_writes_thresholds_the_guard_loads(
        tiny_guard_run: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_guard_run, run_dir)
    stage = replace(presets.calibrate_triggers_stage("pointmaze-medium"), run_dir=run_dir,
                    training_seeds=(0,), episodes=2, progress=False)
    pipeline.run_calibrate_triggers(stage)
    folder = artifacts.online_dir(run_dir, 0)
    saved = json.loads((folder / artifacts.TRIGGERS_FILE).read_text())
    assert saved["seeds"][0] == 5_000_000 and saved["episodes"] == 2  # the selection pool
    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    ref = run_dir / "critic" / "critic.pt"
    calibrated = artifacts.load_guard("pointmaze-medium", folder, ref, "guardrail", low, high)
    trained = artifacts.load_guard("pointmaze-medium", folder, ref, "guardrail", low, high,
                                   calibrated=False)
    assert calibrated.config.hard_high == pytest.approx(saved["guard"]["hard_high"])
    assert calibrated.config.soft_loss_weight == 0.0
    assert trained.config.hard_high == presets.online_stage("pointmaze-medium").guard.hard_high
    tiers = replace(presets.tiers_stage("pointmaze-medium"), run_dir=run_dir,
                    training_seeds=(0,), episodes=1, results_dir=tmp_path / "results",
                    progress=False)
    summary = pipeline.run_tiers(tiers)
    result = json.loads(Path(summary["results"]).read_text())
    assert set(result["methods"]) == {"guardrail", "guardrail_uncalibrated"}
    seed0 = result["methods"]["guardrail"]["seed0"]
    assert sum(t["count"] for t in seed0["tiers"].values()) == seed0["decisions"]
    assert seed0["thresholds"]["hard_high"] == pytest.approx(saved["guard"]["hard_high"])
