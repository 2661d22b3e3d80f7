"""The fast guard (numpy copies, hand-written backprop, preallocated buffers) decides like
the literal torch-autograd reference path (:mod:`guardrl.runtime.reference`): the same tier
and the same action within 1e-5, on states recorded from real guarded PointMaze episodes
with the committed demo guard."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from guardrl.evaluation import latency
from guardrl.experiments import artifacts
from guardrl.nominal.bc import box_bounds
from guardrl.nominal.load import run_nominal_factory
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.reference import ReferenceGuard
from guardrl.seeds import eval_seeds
from guardrl.tasks import make_task

ROOT = artifacts.ARTIFACTS / "pointmaze-medium"
TOLERANCE = 1e-5
TABLE_B3_LOSS = {"soft_loss_weight": 0.1, "action_weight": 1.0, "hinge_ratio": 0.9}
"""λ_S and λ_a of Table B.3. The demo guard's calibrated triggers come with λ_S = λ_a = 0
(:data:`guardrl.training.calibration.SCALE_MATCHED_REFINEMENT`); then the loss is the hinge
alone, whose gradient vanishes where the hinge is met, and the normalised step
∇L/(‖∇L‖ + ε) of Eq. 4.19 turns float32 rounding into a direction. The exact comparisons
below use Table B.3's loss; :func:`test_unregularised_loss_matches_reference_in_tiers`
bounds the calibrated one
(same tiers everywhere; 1 of 150 forced corrections differs by more than 1e-5, by 0.011).
κ is the arm value 0.9 here, not the PointMaze preset's 0.7: with κ 0.7 the hinge and the
λ_a / λ_S gradients cancel at many refined points (an interior optimum of Eq. 4.20), where
the normalised step is again set by rounding (actions then differ by more than 1e-5 on
some forced corrections, with the same tiers); the slow test below covers the deployed config."""


def _forced_soft(config: GuardConfig, **changes: Any) -> GuardConfig:
    return dataclasses.replace(latency.forced_config(config, "soft"), **TABLE_B3_LOSS, **changes)


@pytest.fixture(scope="module")
def recorded() -> tuple[Guardrail, latency.RecordedStates, np.ndarray, np.ndarray]:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    low, high = box_bounds(env)
    guard = artifacts.load_guard(task.name, ROOT / "online" / "seed0",
                                 ROOT / "critic" / "critic.pt", "guardrail", low, high)
    try:
        nominal = run_nominal_factory(task, ROOT)(env)
        states = latency.record_states(task, env, nominal, guard, eval_seeds(40, offset=700), 2000)
    finally:
        env.close()
    guard.reset()
    return guard, states, low, high


def _pair(recorded: Any, config: GuardConfig) -> tuple[Guardrail, ReferenceGuard]:
    guard, _, low, high = recorded
    src = guard.sources()
    fast = Guardrail(src["critic"], config, low, high, recovery=src["recovery"],
                     reference=src["reference"])
    ref = ReferenceGuard(src["critic"], config, low, high, recovery=src["recovery"],
                         reference=src["reference"])
    return fast, ref


def _compare(fast: Guardrail, ref: ReferenceGuard, states: latency.RecordedStates, n: int,
             reset_each: bool, tolerance: float = TOLERANCE) -> dict[str, int]:
    starts = set(states.episode_starts.tolist())
    tiers: dict[str, int] = {}
    for i in range(n):
        if reset_each or i in starts:
            fast.reset()
            ref.reset()
        args = (states.features[i], states.nominal[i], float(states.clearance[i]),
                float(states.approach[i]))
        a_fast, d_fast = fast.decide(*args)
        a_ref, d_ref = ref.decide(*args)
        assert d_fast.tier == d_ref.tier, f"state {i}: {d_fast.tier.label} vs {d_ref.tier.label}"
        assert np.max(np.abs(a_fast - a_ref)) <= tolerance, f"state {i}: {a_fast} vs {a_ref}"
        assert d_fast.accepted == d_ref.accepted
        for name in ("hard_risk_before", "soft_cost_before", "hard_risk_after"):
            x, y = getattr(d_fast, name), getattr(d_ref, name)
            assert (np.isnan(x) and np.isnan(y)) or abs(x - y) <= 1e-4 * max(1.0, abs(y)), name
        tiers[d_fast.tier.label] = tiers.get(d_fast.tier.label, 0) + 1
    return tiers


def test_deployed_guard_matches_reference_along_trajectories(recorded: Any) -> None:
    guard, states, _, _ = recorded
    # the deployed thresholds and release with Table B.3's loss and κ (see TABLE_B3_LOSS)
    fast, ref = _pair(recorded, dataclasses.replace(guard.config, **TABLE_B3_LOSS))
    tiers = _compare(fast, ref, states, len(states), reset_each=False)
    assert len(states) == 2000
    assert {"gated", "nominal", "recovery"} <= set(tiers), tiers  # the lock is exercised too


def test_settled_release_matches_reference_and_shortens_locks(recorded: Any) -> None:
    guard, states, _, _ = recorded
    base = dataclasses.replace(guard.config, recovery_release="exit", **TABLE_B3_LOSS)
    exit_tiers = _compare(*_pair(recorded, base), states, 400, reset_each=False)
    settled = dataclasses.replace(base, recovery_release="settled")
    settled_tiers = _compare(*_pair(recorded, settled), states, 400, reset_each=False)
    # the settled rule ends some locks early: fewer Recovery steps on the same states
    assert 0 < settled_tiers["recovery"] < exit_tiers["recovery"], (exit_tiers, settled_tiers)


def test_speed_aware_entry_matches_reference_and_enters_more(recorded: Any) -> None:
    guard, states, _, _ = recorded
    # θ_rec 0.2: the reference critic passes the emergency test beyond δ_enter too, so
    # the entry band is what decides
    base = dataclasses.replace(guard.config, recovery_braking=0.0, recovery_threshold=0.2,
                               **TABLE_B3_LOSS)
    plain = _compare(*_pair(recorded, base), states, 400, reset_each=False)
    braking = dataclasses.replace(base, recovery_braking=2.0)
    wide = _compare(*_pair(recorded, braking), states, 400, reset_each=False)
    # a wider δ_enter for fast approaches: more Recovery on the same states, the same
    # decisions on both paths
    assert plain.get("recovery", 0) < wide.get("recovery", 0), (plain, wide)


def test_handover_matches_reference_and_corrects_after_a_lock(recorded: Any) -> None:
    guard, states, _, _ = recorded
    # triggers C1-C3 that never fire: only the hand-over can start a soft correction
    base = dataclasses.replace(guard.config, hard_high=1.0, hard_low=1.0,
                               uncertainty_threshold=1.0, recovery_handover=0, **TABLE_B3_LOSS)
    plain = _compare(*_pair(recorded, base), states, 300, reset_each=False)
    handover = dataclasses.replace(base, recovery_handover=5)
    handed = _compare(*_pair(recorded, handover), states, 300, reset_each=False)
    soft = ("soft", "soft_rejected")
    assert plain.get("recovery", 0) > 0 and not any(t in plain for t in soft), plain
    # each released lock hands the next (at most 5) approaching steps to the soft tier
    assert 0 < sum(handed.get(t, 0) for t in soft) <= 5 * plain["recovery"], handed


def test_forced_soft_correction_matches_reference(recorded: Any) -> None:
    guard, states, _, _ = recorded
    fast, ref = _pair(recorded, _forced_soft(guard.config))
    tiers = _compare(fast, ref, states, 150, reset_each=True)
    # both outcomes of the acceptance test (Eq. 4.21) are compared, each many times
    assert tiers.get("soft", 0) >= 30 and tiers.get("soft_rejected", 0) >= 30, tiers


def test_forced_recovery_matches_reference(recorded: Any) -> None:
    guard, states, _, _ = recorded
    fast, ref = _pair(recorded, latency.forced_config(guard.config, "recovery"))
    assert _compare(fast, ref, states, 300, reset_each=True) == {"recovery": 300}


def test_warm_start_matches_reference_and_changes_corrections(recorded: Any) -> None:
    guard, states, _, _ = recorded
    config = _forced_soft(guard.config, warm_start=True)
    fast, ref = _pair(recorded, config)
    # a seeded candidate can start at the refinement's optimum, where ∇L/(‖∇L‖ + ε) of
    # Eq. 4.19 is set by float32 rounding, which differs with the BLAS kernel of the CPU
    # (1.3e-5 on one state of an AMD EPYC's OpenBLAS): 1e-4 here, the same tiers everywhere
    _compare(fast, ref, states, 120, reset_each=False, tolerance=1e-4)
    cold, _ = _pair(recorded, _forced_soft(guard.config))
    _, _, warm_actions = latency.time_path(fast, states, limit=120, reset_each=False)
    _, _, cold_actions = latency.time_path(cold, states, limit=120, reset_each=False)
    # the seeded candidate wins some refinements, so some executed actions change
    assert np.any(np.abs(warm_actions - cold_actions).max(axis=1) > 1e-4)


@pytest.mark.slow  # 12 s of torch-autograd decisions; `make test-all`
def test_unregularised_loss_matches_reference_in_tiers(recorded: Any) -> None:
    guard, states, _, _ = recorded
    assert guard.config.soft_loss_weight == 0.0 and guard.config.action_weight == 0.0
    fast, ref = _pair(recorded, latency.forced_config(guard.config, "soft"))
    diffs = []
    for i in range(150):
        fast.reset()
        ref.reset()
        args = (states.features[i], states.nominal[i], float(states.clearance[i]),
                float(states.approach[i]))
        (a_fast, d_fast), (a_ref, d_ref) = fast.decide(*args), ref.decide(*args)
        assert d_fast.tier == d_ref.tier and d_fast.accepted == d_ref.accepted, f"state {i}"
        diffs.append(float(np.max(np.abs(a_fast - a_ref))))
    diffs_arr = np.asarray(diffs)
    assert np.mean(diffs_arr <= TOLERANCE) >= 0.95, np.sort(diffs_arr)[-10:]
    # where rounding sets the normalised step's direction, the paths part by about one step
    # η (seen: one state of 150 at 0.011 with the loop-based layer 1 of the refinement,
    # 4e-3 with the BLAS one), far inside the trust region
    assert diffs_arr.max() <= fast.config.step_size


def test_held_component_matches_reference_and_stays_nominal(recorded: Any) -> None:
    """``held_action_dims``: forced corrections keep that component at a_nom's value exactly,
    in the compiled guard and the autograd reference alike, and still move the others."""
    guard, states, _, _ = recorded
    fast, ref = _pair(recorded, _forced_soft(guard.config, held_action_dims=(1,)))
    tiers = _compare(fast, ref, states, 150, reset_each=True)
    assert tiers.get("soft", 0) >= 30, tiers
    moved = 0
    for i in range(150):
        fast.reset()
        action, d = fast.decide(states.features[i], states.nominal[i],
                                float(states.clearance[i]), float(states.approach[i]))
        assert action[1] == np.float32(states.nominal[i][1]) or d.tier.label != "soft"
        moved += d.tier.label == "soft" and abs(action[0] - states.nominal[i][0]) > 1e-4
    assert moved >= 30
