"""Per-intervention counterfactuals (``guardrl counterfactual``): exact snapshots on the real
simulators, branch (a) = the evaluated episode, the results block (hit and Recovery-entry
outcomes), the entry count, config errors.

PointMaze uses the committed Medium demo artifacts (``artifacts/pointmaze-medium``); the
Meta-World and Panda checks drive the raw envs through the task adapters (no training)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from guardrl import cli
from guardrl.errors import ArtifactError, ConfigError
from guardrl.evaluation.counterfactual import (
    RECOVERY_KEYS,
    TIER_GROUPS,
    Branch,
    capture,
    counterfactual_points,
    guard_state,
    paired_bootstrap_ci,
    recovery_entries,
    recovery_steps,
    release,
    restore,
    run_branch,
    set_guard_state,
    summarize_points,
)
from guardrl.evaluation.rollout import GuardedPolicy, run_episode
from guardrl.experiments import artifacts, presets
from guardrl.experiments.pipeline import run_counterfactual
from guardrl.experiments.stages import CounterfactualStage
from guardrl.nominal.bc import box_bounds
from guardrl.nominal.load import run_nominal_factory
from guardrl.runtime.records import Tier
from guardrl.seeds import eval_seeds
from guardrl.tasks import make_task

TASK = "pointmaze-medium"
ROOT = artifacts.ARTIFACTS / TASK


@pytest.fixture(scope="module")
def maze():  # type: ignore[no-untyped-def]
    task = make_task(TASK)
    env = task.make_env()
    yield task, env
    env.close()


def _policy(task, env):  # type: ignore[no-untyped-def]
    """A fresh guarded policy (calibrated guard as evaluated, fresh candidate generator)."""
    low, high = box_bounds(env)
    guard = artifacts.load_guard(TASK, ROOT / "online" / "seed0", ROOT / "critic" / "critic.pt",
                                 "guardrail", low, high, calibrated=True)
    return GuardedPolicy(task, env, run_nominal_factory(task, ROOT)(env), guard)


def _rows(obs):  # type: ignore[no-untyped-def]
    return np.concatenate([np.ravel(v) for v in obs.values()]) if isinstance(obs, dict) \
        else np.asarray(obs, dtype=np.float64)


def _rollout(env, actions):  # type: ignore[no-untyped-def]
    out = []
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        out.append(np.concatenate([_rows(obs), [reward, terminated, truncated]]))
    return out


def test_pointmaze_snapshot_is_exact(maze) -> None:  # type: ignore[no-untyped-def]
    """Restore, then step: bitwise the unrestored steps (observation incl. the goal, reward,
    flags), the TimeLimit counter included, however often it is restored."""
    task, env = maze
    rng = np.random.default_rng(3)
    obs, _ = task.reset(env, eval_seeds(1)[0])
    for a in rng.uniform(-1, 1, (40, 2)).astype(np.float32):
        obs, *_ = env.step(a)
    snap = capture(env, obs)
    actions = rng.uniform(-1, 1, (30, 2)).astype(np.float32)
    original = _rollout(env, actions)
    for _ in range(2):
        again = restore(env, snap)
        assert np.array_equal(_rows(again), _rows(obs))
        assert env.get_wrapper_attr("_elapsed_steps") == 40
        replayed = _rollout(env, actions)
        assert all(np.array_equal(x, y) for x, y in zip(original, replayed, strict=True))
    release(env, snap)


def test_guard_state_round_trips(maze) -> None:  # type: ignore[no-untyped-def]
    task, env = maze
    policy = _policy(task, env)
    guard = policy.guard
    before = guard_state(guard)
    draws = guard.rng.random(5)
    guard.lock.active[:] = True
    guard.lock.steps[:] = 7
    guard.lock.handover[:] = 5  # the hand-over left after a release is state too
    set_guard_state(guard, before)
    assert np.array_equal(guard.rng.random(5), draws)
    assert not guard.lock.active.any() and guard.lock.steps[0] == 0
    assert guard.lock.handover[0] == 0


def test_branch_a_is_the_evaluated_episode(maze) -> None:  # type: ignore[no-untyped-def]
    """Branch (a) of every point reproduces run_episode's own trajectory bitwise for its H
    steps (positions, clearances, and the tiers of the guard's decisions at s_{t+1} …
    s_{t+H}): same guard state, same candidate draws. The passed control's two branches are
    one trajectory; interventions change the action."""
    task, env = maze
    seed = eval_seeds(1)[0]
    trace: list[dict] = []
    reference = run_episode(task, env, _policy(task, env), seed, trace)
    horizon = 20
    points, eligible, stats = counterfactual_points(
        task, env, _policy(task, env), [seed], per_tier=4, horizon=horizon,
        rng=np.random.default_rng(0), keep_observations=True)
    assert stats.replay_mismatches == 0 and stats.dropped == 0
    groups = {p.group for p in points}
    assert {"soft", "recovery", "passed"} <= groups  # the committed guard uses every tier
    for name in TIER_GROUPS:
        assert sum(p.group == name for p in points) == min(4, eligible[name])
    for p in points:
        t = p.step
        assert p.reproduces
        assert p.executed.steps == min(horizon, reference.steps - t)
        assert p.executed.observations is not None
        for k, obs in enumerate(p.executed.observations):
            assert task.position(obs).tolist() == trace[t + 1 + k]["position"]
            assert p.executed.clearances[k] == trace[t + 1 + k]["clearance"]
        # one decision per state reached where the episode went on (the last one unexecuted)
        ended = t + p.executed.steps == reference.steps
        assert len(p.executed.tiers) == p.executed.steps - int(ended)
        assert len(p.executed.lock_steps) == len(p.executed.tiers)
        for k, tier in enumerate(p.executed.tiers):
            assert tier == trace[t + 1 + k]["tier"]
        assert trace[t]["tier"] in {int(x) for x in TIER_GROUPS[p.group]}
        if p.group == "passed":
            assert p.action_change == 0.0
            assert p.nominal.clearances == p.executed.clearances
            assert p.nominal.tiers == p.executed.tiers
            assert p.nominal.lock_steps == p.executed.lock_steps
        else:
            assert p.action_change > 0.0


def test_a_branch_near_the_time_limit_stops_there(maze) -> None:  # type: ignore[no-untyped-def]
    task, env = maze
    policy = _policy(task, env)
    obs, _ = task.reset(env, eval_seeds(1)[0])
    policy.reset()
    rng = np.random.default_rng(1)
    for a in rng.uniform(-0.2, 0.2, (task.max_episode_steps - 3, 2)).astype(np.float32):
        obs, _, terminated, truncated, _ = env.step(a)
        assert not (terminated or truncated)
    snap = capture(env, obs)
    branch = run_branch(task, env, policy, snap, guard_state(policy.guard),
                        np.zeros(2, np.float32), horizon=20)
    release(env, snap)
    assert branch.steps == 3 and len(branch.clearances) == 3


def _check_paired_outcome(row: dict[str, Any], table: dict[str, list[Any]], mine: list[int],
                          keys: tuple[str, str], column: str) -> None:
    """One paired outcome of a tier row against its per-point columns: P of each branch,
    the effect (nominal − executed) and that it lies in its CI."""
    p, effect = keys
    executed = np.mean([table[f"{column}_executed"][i] > 0 for i in mine])
    nominal = np.mean([table[f"{column}_nominal"][i] > 0 for i in mine])
    assert row[f"{p}_executed"] == pytest.approx(executed)
    assert row[f"{p}_nominal"] == pytest.approx(nominal)
    assert row[effect] == pytest.approx(nominal - executed)
    lo, hi = row[f"{effect}_ci"]
    assert lo - 1e-12 <= row[effect] <= hi + 1e-12


def test_counterfactual_stage_writes_a_consistent_block(tmp_path: Path) -> None:
    stage = CounterfactualStage(task=TASK, run_dir=ROOT, training_seeds=(0,), episodes=2,
                                per_tier=4, horizon=10, bootstrap=200, results_dir=tmp_path,
                                progress=False)
    summary = run_counterfactual(stage)
    path = tmp_path / TASK / "counterfactual.json"
    assert summary["results"] == str(path)
    result = json.loads(path.read_text())
    assert (tmp_path / TASK / "counterfactual.png").stat().st_size > 0
    for key in ("command", "git_commit", "guardrl_version", "wall_clock_seconds", "machine",
                "task", "training_seeds", "episodes", "seeds", "horizon", "per_tier"):
        assert key in result, key
    assert result["task"] == TASK and result["horizon"] == 10
    assert result["training_seeds"] == [0] and result["calibrated"] == {"seed0": True}
    table = result["points"]
    assert result["checks"]["replay_mismatches"] == 0
    assert result["checks"]["branch_a_reproduces"] == result["checks"]["points"] == \
        len(table["group"])
    for name in ("soft", "recovery", "passed"):
        row = result["tiers"][name]
        assert {"p_hit_executed", "p_hit_nominal", "effect", "effect_ci", "n",
                "clearance_gain"} <= set(row)
        mine = [i for i, g in enumerate(table["group"]) if g == name]
        assert row["n"] == len(mine) == min(4, row["eligible"]) and row["n"] > 0
        _check_paired_outcome(row, table, mine, ("p_hit", "effect"), "hits")
        gain = np.mean([table["min_clearance_executed"][i] - table["min_clearance_nominal"][i]
                        for i in mine])
        assert row["clearance_gain"] == pytest.approx(gain, abs=1e-5)
        assert 0.0 <= row["unguarded"]["p_hit"] <= 1.0
        assert all(1 <= table["steps_executed"][i] <= 10 for i in mine)
        # the Recovery-entry outcome, beside the hit outcome
        assert set(RECOVERY_KEYS) <= set(row)
        for key in ("p_recovery_executed", "p_recovery_nominal"):
            assert 0.0 <= row[key] <= 1.0
        _check_paired_outcome(row, table, mine, ("p_recovery", "recovery_effect"),
                              "recovery_entries")
        lo, hi = row["recovery_effect_ci"]
        assert -1.0 <= lo <= hi <= 1.0
        assert row["recovery_steps_executed"] == pytest.approx(
            np.mean([table["recovery_steps_executed"][i] for i in mine]))
        assert row["recovery_steps_nominal"] == pytest.approx(
            np.mean([table["recovery_steps_nominal"][i] for i in mine]))
        for branch in ("executed", "nominal"):
            assert all(0 <= table[f"recovery_entries_{branch}"][i]
                       <= table[f"recovery_steps_{branch}"][i] <= 10 for i in mine)
        seed_row = result["per_seed"]["seed0"][name]
        assert seed_row["recovery_effect"] == pytest.approx(row["recovery_effect"])
    passed = result["tiers"]["passed"]
    assert passed["effect"] == 0.0 and passed["effect_ci"] == [0.0, 0.0]
    assert passed["clearance_gain"] == 0.0
    # the control's two branches are one trajectory: the same decisions, so exactly 0
    assert passed["recovery_effect"] == 0.0 and passed["recovery_effect_ci"] == [0.0, 0.0]
    assert passed["p_recovery_executed"] == passed["p_recovery_nominal"]
    assert passed["recovery_steps_executed"] == passed["recovery_steps_nominal"]


def test_recovery_entries_count_lock_starts() -> None:
    """An entry is a Recovery decision with lock_steps == 1; steps inside a lock (2, 3, …)
    are not; a lock released at its maximum length and entered again at once is a new
    entry; other tiers never count, whatever lock_steps they carry."""
    n, g, s, r, x = (int(Tier.NOMINAL), int(Tier.GATED), int(Tier.SOFT), int(Tier.RECOVERY),
                     int(Tier.INVALID))
    tiers = [n, r, r, r, s, g, r, r, r, r, n, x, r]
    locks = [0, 1, 2, 3, 0, 0, 1, 2, 3, 1, 0, 0, 1]
    #           ^entry      ^lock released   ^entry ^re-entry after release  ^entry
    assert recovery_entries(tiers, locks) == 4
    assert recovery_steps(tiers) == 8
    assert recovery_entries(np.asarray(tiers[2:4]), np.asarray(locks[2:4])) == 0  # inside
    assert recovery_entries([], []) == 0 and recovery_steps([]) == 0
    assert recovery_entries([s, x, n], [1, 1, 1]) == 0
    branch = Branch(hits=0, steps=len(tiers), min_clearance=0.1,
                    clearances=(0.1,) * len(tiers), tiers=tuple(tiers), lock_steps=tuple(locks))
    assert (branch.recovery_entries, branch.recovery_steps) == (4, 8)
    with pytest.raises(ValueError):
        recovery_entries([r, r], [1])


def test_summary_of_the_recovery_outcome() -> None:
    """Hand-made points: the paired entry effect, its CI and the mean Recovery steps."""
    from guardrl.evaluation.counterfactual import PointOutcome

    r, s = int(Tier.RECOVERY), int(Tier.SOFT)

    def branch(tiers: tuple[int, ...], locks: tuple[int, ...]) -> Branch:
        return Branch(0, 5, 0.2, (0.2,) * 5, tiers=tiers, lock_steps=locks)

    calm, entered = branch((s, s, s, s, s), (0,) * 5), branch((s, r, r, s, s), (0, 1, 2, 0, 0))
    inside = branch((r, r, s, s, s), (3, 4, 0, 0, 0))  # a lock continuing: no entry
    pairs = [(calm, entered), (calm, entered), (calm, calm), (inside, entered)]
    points = [PointOutcome("soft", s, 0, k, a, b, 0.1, True, 5) for k, (a, b) in
              enumerate(pairs)]
    row = summarize_points(points, 500, np.random.default_rng(0))["soft"]
    assert row["p_recovery_executed"] == 0.0 and row["p_recovery_nominal"] == 0.75
    assert row["recovery_effect"] == 0.75
    lo, hi = row["recovery_effect_ci"]
    assert 0.0 <= lo <= 0.75 <= hi <= 1.0
    assert row["recovery_steps_executed"] == 0.5 and row["recovery_steps_nominal"] == 1.5
    assert row["recovery_discordant"] == {"only_nominal_enters": 3, "only_executed_enters": 0}
    empty = summarize_points([], 500, np.random.default_rng(0))["recovery"]
    assert all(empty[key] is None for key in RECOVERY_KEYS)


def test_paired_bootstrap_ci() -> None:
    rng = np.random.default_rng(0)
    assert paired_bootstrap_ci(np.zeros(7), 500, rng) == [0.0, 0.0]
    lo, hi = paired_bootstrap_ci(np.r_[np.ones(30), np.zeros(70)], 2000, rng)
    assert lo < 0.3 < hi and 0.15 < lo and hi < 0.45


@pytest.mark.parametrize("change", [{"episodes": 0}, {"per_tier": 0}, {"horizon": 0},
                                    {"training_seeds": ()}, {"method": "dwa"},
                                    {"bootstrap": 10}, {"horizon": 2.5}])
def test_bad_stage_values_raise_config_error(change: dict) -> None:
    stage = presets.counterfactual_stage(TASK)
    with pytest.raises(ConfigError):
        dataclasses.replace(stage, **change)


def test_preset_and_missing_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    stage = cli.preset("counterfactual", TASK)
    assert isinstance(stage, CounterfactualStage)
    assert stage.run_dir == Path("runs") / TASK and stage.results_dir == Path("results")
    assert (stage.training_seeds, stage.episodes, stage.per_tier, stage.horizon) == \
        ((0,), 20, 100, 20)
    assert cli.preset("counterfactual", "pointmaze-large-narrow").run_dir == \
        Path("runs") / "pointmaze-large"
    with pytest.raises(ArtifactError):
        run_counterfactual(dataclasses.replace(stage, run_dir=tmp_path / "none",
                                               progress=False))
    assert cli.main(["counterfactual", TASK, "--run-dir", str(tmp_path / "none"),
                     "--no-progress"]) == 1
    assert "guardrl counterfactual: error:" in capsys.readouterr().err


def test_metaworld_snapshot_is_exact() -> None:
    pytest.importorskip("metaworld")
    from guardrl.seeds import EVAL_SEED_BASE

    task = make_task("metaworld-pick-place-wall")
    env = task.make_env()
    try:
        obs, _ = task.reset(env, EVAL_SEED_BASE + 1)
        expert = task.expert(env)
        for _ in range(20):
            obs, *_ = env.step(expert(obs))
        snap = capture(env, obs)
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, (25, 4)).astype(np.float32)
        original = _rollout(env, actions)
        tcp = task.tcp(env)
        for _ in range(2):
            assert np.array_equal(restore(env, snap), obs)
            assert env.get_wrapper_attr("_elapsed_steps") == 20
            replayed = _rollout(env, actions)
            assert all(np.array_equal(x, y) for x, y in zip(original, replayed, strict=True))
            assert np.array_equal(task.tcp(env), tcp)
        release(env, snap)
    finally:
        env.close()


def test_panda_snapshot_replays() -> None:
    """PyBullet: every branch restored from one state is bitwise the same (what the paired
    branches need); the unrestored continuation agrees closely but not bitwise (the motor
    solver's warm start is not part of a saved state)."""
    pytest.importorskip("pybullet")
    pytest.importorskip("panda_gym")
    task = make_task("panda-reach-obstacle")
    env = task.make_env()
    try:
        obs, _ = task.reset(env, 4)
        rng = np.random.default_rng(0)
        for a in rng.uniform(-0.02, 0.02, (8, 3)).astype(np.float32):
            obs, *_ = env.step(a)
        snap = capture(env, obs)
        actions = rng.uniform(-0.03, 0.03, (15, 3)).astype(np.float32)
        original = _rollout(env, actions)
        branches = []
        for _ in range(2):
            assert np.array_equal(restore(env, snap), obs)
            assert env.get_wrapper_attr("_elapsed_steps") == 8
            branches.append(_rollout(env, actions))
        assert all(np.array_equal(x, y) for x, y in zip(*branches, strict=True))
        np.testing.assert_allclose(np.array(original), np.array(branches[0]), atol=5e-3)
        release(env, snap)
        assert snap.bullet not in task.sim(env)._saved
    finally:
        env.close()


def test_tier_groups_cover_the_cascade() -> None:
    grouped = {t for members in TIER_GROUPS.values() for t in members}
    assert grouped == {Tier.SOFT, Tier.RECOVERY, Tier.NOMINAL, Tier.GATED}
