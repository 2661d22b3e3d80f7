"""Meta-World pick-place-wall on the real simulator: task pools, wall geometry, exact
snapshots, the z-lift gate, and smoke runs of every stage at tiny budgets."""

from __future__ import annotations

import dataclasses
import json
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from guardrl.seeds import EVAL_SEED_BASE
from guardrl.tasks import make_task
from guardrl.tasks.base import away_in_action_space
from guardrl.tasks.metaworld import (
    EVAL_POOL_SEED,
    TRAIN_POOL_SEED,
    MetaWorldPickPlaceWallTask,
    WallBox,
    check_disjoint,
    restore,
    snapshot,
    task_pool,
)
from guardrl.training.recovery import RecoveryConfig, escape_residual, lift_bias

warnings.filterwarnings("ignore", module="gymnasium.utils.passive_env_checker")

TASK = "metaworld-pick-place-wall"


@pytest.fixture(scope="module")
def task() -> MetaWorldPickPlaceWallTask:
    t = make_task(TASK)
    assert isinstance(t, MetaWorldPickPlaceWallTask)
    return t


@pytest.fixture(scope="module")
def env(task: MetaWorldPickPlaceWallTask):  # type: ignore[no-untyped-def]
    e = task.make_env()
    yield e
    e.close()


@pytest.mark.parametrize("seed", [TRAIN_POOL_SEED, EVAL_POOL_SEED])
def test_pool_starts_with_the_official_mt1_tasks(seed: int) -> None:
    import metaworld

    official = np.array([pickle.loads(t.data)["rand_vec"]
                         for t in metaworld.MT1("pick-place-wall-v3", seed=seed).train_tasks])
    np.testing.assert_array_equal(task_pool(seed, 120)[:50], official)


def test_training_and_evaluation_pools_share_no_task(task: MetaWorldPickPlaceWallTask) -> None:
    train, evaluation = task.pools()
    assert len(train) == task.train_pool_size and len(evaluation) == 150
    check_disjoint(train, evaluation)  # the real pools
    with pytest.raises(AssertionError, match="overlap"):
        check_disjoint(np.vstack([train[:3], evaluation[7:8]]), evaluation)


def test_seeds_select_pool_instances(task: MetaWorldPickPlaceWallTask, env) -> None:  # type: ignore[no-untyped-def]
    assert task.instance(EVAL_SEED_BASE + 4) == ("eval", 4)
    assert task.instance(3_000_007) == ("train", 3_000_007 % task.train_pool_size)
    _, evaluation = task.pools()
    obs, _ = task.reset(env, EVAL_SEED_BASE + 4)
    np.testing.assert_allclose(obs[36:39], evaluation[4, 3:], atol=1e-12)  # goal observed
    with pytest.raises(Exception, match="evaluation pool has 150"):
        task.reset(env, EVAL_SEED_BASE + 150)


def test_wall_box_from_the_model_is_table_a3(env) -> None:  # type: ignore[no-untyped-def]
    wall = MetaWorldPickPlaceWallTask.wall(env)
    np.testing.assert_allclose(wall.low, [-0.02, 0.74, 0.0], atol=1e-9)
    np.testing.assert_allclose(wall.high, [0.22, 0.76, 0.12], atol=1e-9)


def test_wall_distance_and_direction_by_hand() -> None:
    wall = WallBox(low=np.array([-0.02, 0.74, 0.0]), high=np.array([0.22, 0.76, 0.12]))
    d, g = wall.nearest(np.array([0.1, 0.70, 0.05]))  # in front of the face
    assert d == pytest.approx(0.04) and np.allclose(g, [0, -1, 0])
    d, g = wall.nearest(np.array([0.1, 0.78, 0.15]))  # above and behind the top edge
    assert d == pytest.approx(np.hypot(0.02, 0.03))
    assert np.allclose(g, np.array([0, 0.02, 0.03]) / d)
    d, g = wall.nearest(np.array([0.1, 0.745, 0.06]))  # inside: penetration, out the front
    assert d == pytest.approx(-0.005) and np.allclose(g, [0, -1, 0])


def test_geometry_uses_the_commanded_action(task: MetaWorldPickPlaceWallTask, env) -> None:  # type: ignore[no-untyped-def]
    obs, _ = task.reset(env, EVAL_SEED_BASE)
    toward = -np.append(task.geometry(env, obs).away, 0.0)
    g = task.geometry(env, obs, toward)
    assert g.approach_speed == pytest.approx(0.8)  # |a| = 1 → 0.01 m per 0.0125 s step
    assert task.geometry(env, obs, -toward).approach_speed == pytest.approx(-0.8)
    phi = task.features(g)
    assert phi.shape == (8,) and phi.dtype == np.float32
    assert phi[6] == pytest.approx(0.8)
    assert phi[7] == pytest.approx(min(g.clearance / 0.127, 1.0))
    assert task.hard(g) == (g.clearance <= 0.027)


def test_gate_counts_the_commanded_approach(task: MetaWorldPickPlaceWallTask) -> None:
    """v_app for the gate is max(motion-derived, −ĝᵀv(a_nom)) with v(a) = clip(a_xyz)·0.8 m/s
    (Sec. 4.5.1: Meta-World gates on the commanded action); the gripper is ignored, rows
    work, a proposal of the wrong size is left to the guard."""
    away = np.array([1.0, 0.0, 0.0])
    into = np.array([-2.0, 0.0, 0.0, 1.0], dtype=np.float32)  # clipped to -1 like the env
    assert task.gate_approach(-0.3, away, into) == pytest.approx(0.8)
    assert task.gate_approach(1.2, away, into) == pytest.approx(1.2)  # faster motion wins
    assert task.gate_approach(-0.3, away, -into) == pytest.approx(-0.3)
    rows = task.gate_approach(np.array([-0.3, 1.2]), np.stack([away, away]),
                              np.stack([into, 0.5 * into]))
    np.testing.assert_allclose(rows, [0.8, 1.2])
    assert task.gate_approach(0.1, away, np.zeros(3)) == 0.1
    assert task.gate_approach(0.1, away, np.array(list("abcd"))) == 0.1  # not numeric
    assert make_task("pointmaze-medium").gate_approach(0.1, away[:2], into[:2]) == 0.1


def test_snapshot_branches_are_bitwise_identical_until_actions_differ(
        task: MetaWorldPickPlaceWallTask, env) -> None:  # type: ignore[no-untyped-def]
    obs, _ = task.reset(env, EVAL_SEED_BASE + 2)
    expert = task.expert(env)
    for _ in range(25):
        obs, *_ = env.step(expert(obs))
    snap = snapshot(env, obs)

    def branch(first_different: int) -> list[np.ndarray]:
        o = restore(env, snap)
        rows = [o]
        for k in range(30):
            a = expert(o)
            if k >= first_different:
                a = np.clip(a + 0.5, -1.0, 1.0)
            o, reward, _, _, info = env.step(a)
            base = env.unwrapped
            rows.append(np.concatenate([o, base.data.qpos, base.data.qvel,
                                        [reward, info["success"]]]))
        return rows

    a, b, c = branch(99), branch(99), branch(12)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    same = [np.array_equal(x, y) for x, y in zip(a, c, strict=True)]
    assert all(same[:13]) and not same[13]  # rows[13] follows the first differing action


def test_away_in_action_space_pads_the_gripper() -> None:
    np.testing.assert_array_equal(away_in_action_space(np.array([0.0, -1.0, 0.0]), 4),
                                  [0.0, -1.0, 0.0, 0.0])
    assert away_in_action_space(np.ones((5, 2)), 2).shape == (5, 2)
    with pytest.raises(ValueError):
        away_in_action_space(np.ones(3), 2)


def test_z_lift_gate_only_near_the_wall_with_a_horizontal_gradient() -> None:
    away = torch.tensor([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    clearance = torch.tensor([0.05, 0.2, 0.05])
    config = RecoveryConfig(lift_amplitude=0.5, lift_distance=0.10, lift_weak_z=0.2)
    lift = lift_bias(away, clearance, 4, config)
    assert lift is not None
    np.testing.assert_allclose(lift.numpy(), [[0, 0, 0.5, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
    assert lift_bias(away, clearance, 4, RecoveryConfig()) is None  # default: no gate
    nominal = torch.zeros(3, 4)
    low, high = -torch.ones(4), torch.ones(4)
    escape = escape_residual(nominal, away, 1.0, low, high, lift)
    np.testing.assert_allclose(escape.numpy()[0], [0, -1, 0.5, 0])


# -- every stage at tiny budgets on the real env ------------------------------------------


@pytest.fixture(scope="module")
def tiny_mw_run(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """Collect 1,000 steps, clone 2 demos, a 40-step critic, a 300-step online guard and a
    300-step Recovery RL model, all on the real Meta-World env."""
    from dataclasses import replace

    from guardrl.experiments import pipeline, presets

    run_dir = tmp_path_factory.mktemp("mw_run")
    col = presets.collect_stage(TASK)
    pipeline.run_collect(replace(col, run_dir=run_dir, progress=False,
                                 collect=replace(col.collect, steps=1000, episode_steps=100)))
    nom = presets.nominal_stage(TASK)
    pipeline.run_train_nominal(replace(nom, run_dir=run_dir, progress=False, results_dir=None,
                                       eval_episodes=0,
                                       bc=replace(nom.bc, demo_episodes=2, epochs=2)))
    cri = presets.critic_stage(TASK)
    pipeline.run_train_critic(replace(cri, run_dir=run_dir, progress=False, results_dir=None,
                                      shuffled_control=False, holdout_fraction=0.5,
                                      critic=replace(cri.critic, steps=40, hidden_dim=32)))
    st = presets.online_stage(TASK)
    pipeline.run_train_guard(replace(
        st, run_dir=run_dir, progress=False,
        online=replace(st.online, total_steps=300, update_after=100, batch_size=32,
                       recovery_pretrain=5, checkpoint_every=100, intervention_start=100),
        guard=replace(st.guard, candidates=16), recovery=replace(st.recovery, hidden_dim=16)))
    rrl = presets.recovery_rl_stage(TASK)
    pipeline.run_train_recovery_rl(replace(
        rrl, run_dir=run_dir, progress=False,
        recovery_rl=replace(rrl.recovery_rl, total_steps=300, pretrain_steps=20,
                            update_after=100, batch_size=32, hidden_dim=16,
                            checkpoint_every=100)))
    return run_dir


def test_collected_data_has_4d_actions_and_8d_features(tiny_mw_run) -> None:  # type: ignore[no-untyped-def]
    from guardrl.data.dataset import load_dataset

    data = load_dataset(tiny_mw_run / "dataset")
    assert data.features.shape[1] == 8 and data.actions.shape[1] == 4
    assert np.all(np.abs(data.actions) <= 1.0)
    assert (tiny_mw_run / "online" / "seed0" / "guard.json").is_file()
    guard = json.loads((tiny_mw_run / "online" / "seed0" / "guard.json").read_text())
    assert guard["recovery"]["lift_amplitude"] == 0.5  # Table B.6 z-lift gate carried


@pytest.fixture(scope="module")
def tiny_mw_two_seeds(tiny_mw_run, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """``tiny_mw_run`` with a second training seed: ``online/seed1`` and
    ``recovery_rl/seed1`` are copies of seed 0 (training another seed costs minutes; the
    copies check the multi-seed plumbing, and a copy must reproduce seed 0's episodes)."""
    import shutil

    run_dir = tmp_path_factory.mktemp("mw_two_seeds") / "run"
    shutil.copytree(tiny_mw_run, run_dir)
    for kind in ("online", "recovery_rl"):
        shutil.copytree(run_dir / kind / "seed0", run_dir / kind / "seed1")
    return run_dir


@pytest.mark.parametrize("protocol", ["paired", "mt1_official"])
def test_protocols_write_results_with_cis_and_contingency(tiny_mw_two_seeds, tmp_path,  # type: ignore[no-untyped-def]
                                                          monkeypatch, protocol) -> None:
    """Two training seeds (seed 1 a copy of seed 0, see ``tiny_mw_two_seeds``) on the same
    2 instances: every row carries its CIs over seeds × instances, the Nominal runs once per
    instance, the guard rows once per (seed, instance), and the paired statistics add up."""
    from guardrl.experiments import paired
    from guardrl.experiments.paired import PairedStage, run_paired

    calls: list[int] = []
    real = paired.run_episode

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(args[3])
        return real(*args, **kwargs)

    monkeypatch.setattr(paired, "run_episode", counted)
    stage = PairedStage(task=TASK, run_dir=tiny_mw_two_seeds, protocol=protocol, instances=2,
                        training_seeds=(0, 1), bootstrap=200, results_dir=tmp_path,
                        progress=False, methods=("nominal", "guardrail", "recovery_only",
                                                 "recovery_rl_eps0.5"))
    summary = run_paired(stage)
    result = json.loads((tmp_path / TASK / f"{protocol}.json").read_text())
    assert result["instances"] == 2 and set(result["methods"]) == set(stage.methods)
    assert result["training_seeds"] == [0, 1] == summary["training_seeds"]
    rescue_replays = 2 if protocol == "paired" and result["rescue_instance"] is not None else 0
    assert len(calls) == 2 * (1 + 2 * 3) + rescue_replays  # Nominal once per instance
    seeds = [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]
    for name, row in result["methods"].items():
        runs = result["per_episode"][name]
        assert len(runs) == (1 if name == "nominal" else 2)
        assert all([e["seed"] for e in episodes] == seeds for episodes in runs)
        assert row["n_seeds"] == len(runs) and row["n_episodes"] == 2
        for key in ("task_success", "hard_frame_ratio", "cf_success", "collision_rate"):
            low, high = row[f"{key}_ci"]
            assert low <= row[key] <= high
        assert 0.0 <= row["task_success_ci"][0] and row["task_success_ci"][1] <= 1.0
        assert len(row["collision_free_instances_per_seed"]) == len(runs)
        if name != "nominal":
            assert runs[0] == runs[1]  # a copy of seed 0 from the same starts: the same
            assert row["n_seeds"] == 2
            table = row["contingency_vs_nominal"]
            assert sum(table.values()) == 2 * 2  # seeds × instances
            assert [sum(t.values()) for t in row["contingency_vs_nominal_per_seed"]] == [2, 2]
            nominal = result["per_episode"]["nominal"][0]
            change = np.mean([[a["task_success"] - b["task_success"]
                               for a, b in zip(episodes, nominal, strict=True)]
                              for episodes in runs])
            assert row["task_success_change"] == pytest.approx(change)
            low, high = row["task_success_change_ci"]
            assert low <= row["task_success_change"] <= high
    markdown = (tmp_path / TASK / f"{protocol}.md").read_text()
    assert markdown.startswith(f"# {TASK}") and "2 training seeds" in markdown
    assert "| 2 × 2 |" in markdown and "| 1 × 2 |" in markdown
    if protocol == "paired" and result["rescue_instance"] is not None:
        assert result["rescue_training_seed"] == 0
        assert all(Path(f).is_file() for f in summary["figures"])


def test_carried_rows_keep_their_episodes_and_check_the_pairing(tiny_mw_two_seeds,  # type: ignore[no-untyped-def]
                                                                  tmp_path) -> None:
    """``carry``: a row of an earlier result comes over with its episodes, its statistics
    recomputed against this run's Nominal; another instance count, a Nominal that differs or
    a row both run and carried is refused."""
    from guardrl.errors import ConfigError
    from guardrl.experiments.paired import PairedStage, run_paired

    def stage(out: Path, methods: tuple[str, ...], **kw) -> PairedStage:  # type: ignore[no-untyped-def]
        return PairedStage(task=TASK, run_dir=tiny_mw_two_seeds, instances=2,
                           training_seeds=(0, 1), bootstrap=50, results_dir=out,
                           progress=False, figures=False, methods=methods, **kw)

    run_paired(stage(tmp_path / "a", ("nominal", "recovery_only")))
    first = tmp_path / "a" / TASK / "paired.json"
    run_paired(stage(tmp_path / "b", ("nominal", "guardrail"), carry=("recovery_only",),
                     carry_from=first))
    a = json.loads(first.read_text())
    b = json.loads((tmp_path / "b" / TASK / "paired.json").read_text())
    assert set(b["methods"]) == {"nominal", "guardrail", "recovery_only"}
    assert b["per_episode"]["recovery_only"] == a["per_episode"]["recovery_only"]
    assert b["methods"]["recovery_only"]["task_success"] == a["methods"]["recovery_only"][
        "task_success"]
    assert b["carried"]["recovery_only"]["from"] == str(first)
    assert "episodes kept from" in (tmp_path / "b" / TASK / "paired.md").read_text()
    with pytest.raises(ConfigError, match="instances"):
        run_paired(dataclasses.replace(stage(tmp_path / "c", ("nominal",), carry=(
            "recovery_only",), carry_from=first), instances=1))
    a["per_episode"]["nominal"][0][0]["steps"] += 1
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(a))
    with pytest.raises(ConfigError, match="Nominal differs on 1 of 2"):
        run_paired(stage(tmp_path / "d", ("nominal",), carry=("recovery_only",),
                         carry_from=changed))
    with pytest.raises(ConfigError, match="both run and carried"):
        stage(tmp_path / "e", ("nominal", "recovery_only"), carry=("recovery_only",),
              carry_from=first)


def test_per_seed_rows_by_hand() -> None:
    """The per-training-seed table reads each seed's own episodes; the Nominal (one run) has
    no per-seed rows."""
    from guardrl.experiments.paired import per_seed_rows, per_seed_table

    def ep(seed: int, success: bool, collisions: int, steps: int, soft: int) -> dict:
        return {"seed": seed, "task_success": success, "collisions": collisions,
                "steps": steps, "min_clearance": 0.05, "soft_accepted": soft}

    result = {"training_seeds": [3, 7], "per_episode": {
        "nominal": [[ep(0, True, 2, 10, 0), ep(1, False, 0, 20, 0)]],
        "guardrail": [[ep(0, True, 0, 10, 4), ep(1, True, 1, 20, 2)],
                      [ep(0, False, 0, 40, 6), ep(1, False, 0, 20, 0)]]}}
    rows = per_seed_rows(result)
    assert set(rows) == {"guardrail"}
    first, second = rows["guardrail"]
    assert first["task_success"] == 1.0 and second["task_success"] == 0.0
    assert first["collision_free_instances"] == 1 and second["collision_free_instances"] == 2
    assert first["hard_frame_ratio"] == pytest.approx((0 / 10 + 1 / 20) / 2)
    assert second["mean_steps"] == 30.0 and first["soft_accepted"] == 3.0
    table = "\n".join(per_seed_table(result))
    assert "| 3 | 1.000 |" in table and "| 7 | 0.000 |" in table
    assert per_seed_table({"training_seeds": [0], "per_episode": {
        "guardrail": [[ep(0, True, 0, 10, 1)]]}}) == []



def test_row_titles_name_suffix_overrides() -> None:
    from guardrl.experiments.paired import row_title

    assert row_title("guardrail") == "Ours (full guardrail)"
    assert row_title("guardrail_trust0.25") == "Ours (full guardrail), trust_radius 0.25"
    assert row_title("soft_only_trust0.25_uncalibrated").endswith("0.25, uncalibrated")
    assert row_title("recovery_only_settled_release") == \
        "Hard-only (Recovery only), recovery_release settled"
    assert row_title("recovery_rl_eps0.8") == "Recovery RL (ε=0.8)"
    assert row_title("something_else") == "something_else"


def test_paired_stage_rejects_empty_or_repeated_training_seeds() -> None:
    from guardrl.errors import ConfigError
    from guardrl.experiments.paired import PairedStage

    for seeds in ((), (0, 0)):
        with pytest.raises(ConfigError, match="training_seeds"):
            PairedStage(task=TASK, run_dir=Path("runs"), training_seeds=seeds)


def test_paired_rows_start_from_the_identical_state(tiny_mw_run, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The nominal row of the paired protocol is deterministic: it equals a plain reset."""
    from guardrl.evaluation.rollout import run_episode
    from guardrl.experiments.paired import PairedStage, run_paired
    from guardrl.nominal.load import run_nominal_factory

    run_paired(PairedStage(task=TASK, run_dir=tiny_mw_run, instances=2, bootstrap=10,
                           results_dir=tmp_path, progress=False, figures=False,
                           methods=("nominal",)))
    runs = json.loads((tmp_path / TASK / "paired.json").read_text())["per_episode"]["nominal"]
    assert len(runs) == 1  # the Nominal runs once, whatever the training seeds
    rows = runs[0]
    task = make_task(TASK)
    env = task.make_env()
    nominal = run_nominal_factory(task, tiny_mw_run)(env)
    plain = run_episode(task, env, nominal, EVAL_SEED_BASE + 1)
    env.close()
    assert rows[1]["collisions"] == plain.collisions and rows[1]["steps"] == plain.steps


def test_calibration_command_writes_checks(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from guardrl.experiments.calibrate import CalibrationStage, run_calibrate

    summary = run_calibrate(CalibrationStage(task=TASK, episodes=2, results_dir=tmp_path,
                                             progress=False))
    result = json.loads((tmp_path / TASK / "threshold_calibration.json").read_text())
    assert result["policies"]["wall"]["hard"]["frame_fraction"] == 0.0
    assert set(summary["checks"]) == set(result["checks"])
    assert Path(summary["figure"]).is_file()


def test_contingency_bootstrap_and_agreement_by_hand() -> None:
    from guardrl.experiments.paired import bootstrap_ci, contingency, protocol_agreement

    table = contingency(np.array([1, 1, 0, 0, 1]), np.array([1, 0, 1, 1, 1]))
    assert table == {"both_succeed": 2, "only_nominal": 1, "only_other": 2, "both_fail": 0}
    assert bootstrap_ci(np.ones(20), 100) == (1.0, 1.0)
    low, high = bootstrap_ci(np.r_[np.zeros(50), np.ones(50)], 2000)
    assert 0.38 < low < 0.5 < high < 0.62  # ± 1.96·0.05 around 0.5
    row = {"task_success": 0.9, "hard_frame_ratio": 0.3, "cf_success": 0.1}
    other = {"task_success": 0.92, "hard_frame_ratio": 0.27, "cf_success": 0.2}
    agreement = protocol_agreement({"methods": {"nominal": other}}, {"methods": {"nominal": row}})
    assert agreement["max_abs_difference_success_hard"] == pytest.approx(0.03)


def test_row_statistics_over_seeds_by_hand() -> None:
    """Two training seeds × 4 instances against a Nominal that ran once: means over seeds ×
    instances with two-way CIs, the paired change and the contingency summed over seeds."""
    from guardrl.evaluation.rollout import EpisodeMetrics
    from guardrl.experiments.paired import row_statistics

    def episodes(success: list[int], collisions: list[int]) -> list[EpisodeMetrics]:
        return [EpisodeMetrics(seed=EVAL_SEED_BASE + i, task_success=bool(s), collisions=c,
                               steps=10, min_clearance=0.1)
                for i, (s, c) in enumerate(zip(success, collisions, strict=True))]

    nominal = episodes([1, 0, 0, 1], [5, 5, 0, 2])
    seeds = [episodes([1, 1, 0, 1], [0, 0, 0, 1]), episodes([1, 1, 1, 0], [0, 3, 0, 0])]
    base = row_statistics([nominal], None, 500)
    assert base["n_seeds"] == 1 and base["n_episodes"] == 4 and base["task_success"] == 0.5
    assert base["collision_free_instances"] == 1 and "contingency_vs_nominal" not in base
    row = row_statistics(seeds, nominal, 500)
    assert row["n_seeds"] == 2 and row["n_episodes"] == 4
    assert row["task_success"] == pytest.approx(6 / 8)
    assert row["collision_free_instances_per_seed"] == [3, 3]
    assert row["collision_free_instances"] == 3.0
    assert row["task_success_change"] == pytest.approx(6 / 8 - 0.5)
    assert row["hard_frame_ratio_change"] == pytest.approx((1 + 3) / 80 - 12 / 40)
    for key in ("task_success", "hard_frame_ratio", "task_success_change",
                "hard_frame_ratio_change"):
        low, high = row[f"{key}_ci"]
        assert low <= row[key] <= high and low < high
    assert row["contingency_vs_nominal_per_seed"] == [
        {"both_succeed": 2, "only_nominal": 0, "only_other": 1, "both_fail": 1},
        {"both_succeed": 1, "only_nominal": 1, "only_other": 2, "both_fail": 0}]
    assert row["contingency_vs_nominal"] == {"both_succeed": 3, "only_nominal": 1,
                                             "only_other": 3, "both_fail": 1}


def test_deploy_overrides_change_only_the_named_fields(tiny_mw_run) -> None:  # type: ignore[no-untyped-def]
    from guardrl.errors import ConfigError
    from guardrl.experiments.artifacts import load_guard, online_dir

    low, high = -np.ones(4, dtype=np.float32), np.ones(4, dtype=np.float32)
    args = (TASK, online_dir(tiny_mw_run, 0), tiny_mw_run / "critic" / "critic.pt", "guardrail",
            low, high)
    trained = load_guard(*args)
    deployed = load_guard(*args, {"guard": {"hard_high": 0.3}, "recovery": {"scale": 1.0}})
    assert trained.config.hard_high == 0.42 and deployed.config.hard_high == 0.3
    assert deployed.config.recovery_threshold == trained.config.recovery_threshold
    only_hard = load_guard(*args[:3], "recovery_only", low, high, {"guard": {"hard_high": 0.9}})
    assert only_hard.config.soft_correction is False  # the variant switch still applies
    with pytest.raises(ConfigError, match="deploy overrides"):
        load_guard(*args, {"critic": {}})
