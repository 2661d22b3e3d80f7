"""Panda reach-obstacle on the real PyBullet env: geometry, env contract, SAC+HER nominal,
and every pipeline stage at tiny budgets."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("panda_gym")
pytest.importorskip("stable_baselines3")

from guardrl.errors import ArtifactError, InvalidInputError  # noqa: E402
from guardrl.tasks import make_task  # noqa: E402
from guardrl.tasks.panda import (  # noqa: E402
    ACTION_LIMIT,
    PLATE_HALF_EXTENTS,
    SAFETY_LINKS,
    PandaReachObstacleEnv,
    PandaReachObstacleTask,
    goal_dict,
)

TASK = "panda-reach-obstacle"
COLLISION_MARGIN = 0.001
"""Bullet's collision margin on the links' convex meshes (at most 1 mm here): a reported
distance is up to this much smaller than the mesh-vertex-to-face distance."""


@pytest.fixture(scope="module")
def task() -> PandaReachObstacleTask:
    made = make_task(TASK)
    assert isinstance(made, PandaReachObstacleTask)
    return made


@pytest.fixture()
def env(task: PandaReachObstacleTask):  # type: ignore[no-untyped-def]
    made = task.make_env()
    yield made
    made.close()


def _mesh_vertices(sim: PandaReachObstacleEnv, link: int) -> np.ndarray:
    """World coordinates of the vertices of ``link``'s collision mesh (read from the .obj)."""
    client = sim.client
    state = client.getLinkState(sim.robot_id, link, computeForwardKinematics=True)
    out = []
    for shape in client.getCollisionShapeData(sim.robot_id, link):
        name = shape[4].decode() if isinstance(shape[4], bytes) else shape[4]
        local = np.array([[float(x) for x in line.split()[1:4]]
                          for line in Path(name).read_text().splitlines()
                          if line.startswith("v ")]) * np.asarray(shape[3])
        # the shape's frame is given relative to the link's inertial frame (state[0:2])
        position, orientation = client.multiplyTransforms(state[0], state[1], shape[5],
                                                          shape[6])
        rotation = np.array(client.getMatrixFromQuaternion(orientation)).reshape(3, 3)
        out.append(local @ rotation.T + np.asarray(position))
    return np.concatenate(out)


def _place_plates(sim: PandaReachObstacleEnv, near: np.ndarray) -> None:
    sim.client.resetBasePositionAndOrientation(sim.plate_ids[0], near.tolist(), [0, 0, 0, 1])
    sim.client.resetBasePositionAndOrientation(sim.plate_ids[1], [2.0, 2.0, 2.0], [0, 0, 0, 1])


def _box_distance(points: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point to an axis-aligned box (0 inside)."""
    excess = np.maximum(np.abs(points - centre) - half, 0.0)
    return np.sqrt(np.sum(excess * excess, axis=1))


@pytest.mark.parametrize("gap", [0.05, 0.015])
def test_clearance_matches_a_placed_plate(task, env, gap) -> None:  # type: ignore[no-untyped-def]
    """A plate placed so the safety links' collision meshes (their vertices, read from the
    .obj files) come no closer than about ``gap`` to it: d_obs = their distance less at
    most Bullet's 1 mm margin, ĝ points from the plate to the arm, and moving the plate
    3 cm farther raises d_obs."""
    obs, _ = task.reset(env, 0)
    sim = task.sim(env)
    vertices = np.concatenate([_mesh_vertices(sim, k) for k in SAFETY_LINKS])
    hand = _mesh_vertices(sim, 8)
    centre = np.array([hand[:, 0].mean(), 0.0, hand[:, 2].mean()])
    centre[1] = vertices[:, 1].max() + PLATE_HALF_EXTENTS[1]  # touching the widest vertex
    distances = _box_distance(vertices, centre, PLATE_HALF_EXTENTS)
    centre[1] += gap - distances.min()  # shift along y until the nearest vertex is at gap
    distances = _box_distance(vertices, centre, PLATE_HALF_EXTENTS)
    expected = float(distances.min())  # at most ``gap`` (the nearest may sit at an edge)
    assert gap - 0.01 < expected <= gap + 1e-9
    _place_plates(sim, centre)
    geometry = task.geometry(env, obs)
    assert expected - COLLISION_MARGIN - 2e-4 <= geometry.clearance <= expected + 1e-4
    nearest = vertices[np.argmin(distances)]
    closest_on_box = np.clip(nearest, centre - PLATE_HALF_EXTENTS, centre + PLATE_HALF_EXTENTS)
    direction = (nearest - closest_on_box) / np.linalg.norm(nearest - closest_on_box)
    assert float(geometry.away @ direction) > 0.95
    assert task.hard(geometry) == (expected <= 0.02)
    _place_plates(sim, centre + np.array([0.0, 0.03, 0.0]))
    farther = task.geometry(env, obs)
    assert farther.clearance > geometry.clearance + 0.02


def test_penetration_is_negative_and_hard(task, env) -> None:  # type: ignore[no-untyped-def]
    obs, _ = task.reset(env, 0)
    sim = task.sim(env)
    vertices = _mesh_vertices(sim, 8)
    # the plate's inner face 1 cm inside the hand
    centre = np.array([vertices[:, 0].mean(), vertices[:, 1].max() - 0.01
                       + PLATE_HALF_EXTENTS[1], vertices[:, 2].mean()])
    _place_plates(sim, centre)
    geometry = task.geometry(env, obs)
    assert geometry.clearance < 0.0
    assert task.hard(geometry)
    features = task.features(geometry)
    assert features.shape == (9,) and features.dtype == np.float32
    assert features[7] < 0.0  # d_min,norm keeps the sign of a penetration


def test_features_follow_appendix_a(task, env) -> None:  # type: ignore[no-untyped-def]
    obs, _ = task.reset(env, 3)
    obs, *_ = env.step(np.array([ACTION_LIMIT, 0.0, -ACTION_LIMIT], dtype=np.float32))
    geometry = task.geometry(env, obs)
    phi = task.features(geometry)
    assert task.feature_names == ("away_x", "away_y", "away_z", "velocity_x", "velocity_y",
                                  "velocity_z", "approach_speed", "clearance_norm",
                                  "goal_distance_norm")
    np.testing.assert_allclose(phi[0:3], geometry.away, atol=1e-6)
    np.testing.assert_allclose(phi[3:6], obs[3:6], atol=1e-6)
    assert phi[6] == pytest.approx(-float(obs[3:6] @ geometry.away), abs=1e-6)
    assert phi[7] == pytest.approx(min(geometry.clearance / 0.08, 1.0), abs=1e-6)
    assert phi[8] == pytest.approx(np.linalg.norm(obs[9:12]) / 0.4, abs=1e-5)
    assert np.linalg.norm(geometry.away) == pytest.approx(1.0, abs=1e-6)


def test_gate_counts_the_commanded_approach(task, env) -> None:  # type: ignore[no-untyped-def]
    """v_app for the gate is max(motion-derived, −ĝᵀa_nom / Δt): a hand moving away while its
    nominal commands a step into the plate is not gated; one and many states agree."""
    import types

    from guardrl.evaluation.rollout import GuardedPolicy
    from guardrl.runtime.records import Tier
    from guardrl.tasks.panda import CONTROL_DT

    away = np.array([0.0, 1.0, 0.0])
    into = np.array([0.0, -ACTION_LIMIT, 0.0], dtype=np.float32)
    assert CONTROL_DT == pytest.approx(task.sim(env).sim.dt)
    assert task.gate_approach(-0.05, away, into) == pytest.approx(ACTION_LIMIT / CONTROL_DT)
    assert task.gate_approach(0.3, away, into) == pytest.approx(0.3)  # faster motion wins
    assert task.gate_approach(-0.05, away, -into) == pytest.approx(-0.05)
    rows = task.gate_approach(np.array([-0.05, 0.3]), np.stack([away, away]),
                              np.stack([into, into]))
    np.testing.assert_allclose(rows, [ACTION_LIMIT / CONTROL_DT, 0.3])
    assert task.gate_approach(0.1, away, np.zeros(2)) == 0.1  # left to the guard to reject

    seen: list[float] = []

    class Recorder:
        def decide(self, features, nominal, clearance, approach):  # type: ignore[no-untyped-def]
            seen.append(approach)
            return np.asarray(nominal), types.SimpleNamespace(tier=Tier.NOMINAL)

    obs, _ = task.reset(env, 3)
    geometry = dataclasses.replace(task.geometry(env, obs), away=away, approach_speed=-0.05)
    GuardedPolicy(task, env, lambda o: into, Recorder()).decide(into, geometry)
    assert seen == [pytest.approx(ACTION_LIMIT / CONTROL_DT)]


def test_env_contract_and_two_stage_expert(task, env) -> None:  # type: ignore[no-untyped-def]
    """15-D flat obs, A then B with the stage switching once, success ends the episode, the
    dict observation is consistent, and the same seed gives the same layout."""
    assert env.observation_space.shape == (15,)
    np.testing.assert_allclose(env.action_space.high, [ACTION_LIMIT] * 3)
    obs, info = task.reset(env, 7)
    sim = task.sim(env)
    layout = task.layout_of(7)
    np.testing.assert_allclose(sim.layout.goal_a, layout.goal_a)
    np.testing.assert_allclose(obs[6:9], layout.goal_a, atol=1e-6)
    np.testing.assert_allclose(obs[12:15], layout.passage - obs[0:3], atol=1e-6)
    d = goal_dict(obs)
    assert d["observation"].shape == (9,)
    np.testing.assert_allclose(d["achieved_goal"], obs[0:3])
    expert = task.expert(env)
    stages = [info["stage"]]
    for _ in range(task.max_episode_steps):
        action = expert(obs)
        assert np.all(np.abs(action) <= ACTION_LIMIT + 1e-9)
        obs, reward, terminated, truncated, info = env.step(action)
        stages.append(info["stage"])
        if terminated or truncated:
            break
    assert task.is_success(info) and terminated
    assert np.linalg.norm(obs[0:3] - layout.goal_b) < 0.05
    assert stages[0] == 0 and stages[-1] == 1 and np.count_nonzero(np.diff(stages)) == 1
    np.testing.assert_allclose(obs[6:9], layout.goal_b, atol=1e-6)
    rewards = sim.compute_reward(np.zeros((2, 3)), np.array([[0.0, 0.0, 0.01], [0, 0, 0.2]]),
                                 {})
    np.testing.assert_array_equal(rewards, [0.0, -1.0])
    with pytest.raises(InvalidInputError):
        env.step(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(InvalidInputError):
        task.geometry(env, np.zeros(4))


def test_plates_are_physical_and_snapshots_replay(task, env) -> None:  # type: ignore[no-untyped-def]
    """A snapshot replays the same steps; driving sideways into a plate stops the arm at it."""
    obs, _ = task.reset(env, 1)
    sim = task.sim(env)
    state = sim.save_state()
    first = [env.step(np.array([0.005, -0.01, -0.01], dtype=np.float32))[0] for _ in range(5)]
    sim.restore_state(state)
    again = [env.step(np.array([0.005, -0.01, -0.01], dtype=np.float32))[0] for _ in range(5)]
    np.testing.assert_allclose(np.array(first), np.array(again), atol=1e-6)
    sim.remove_state(state)
    obs = again[-1]
    vertices = _mesh_vertices(sim, 8)
    _place_plates(sim, np.array([vertices[:, 0].mean(), vertices[:, 1].max() + 0.03
                                 + PLATE_HALF_EXTENTS[1], 0.35]))
    start = obs[1]
    lowest = []
    for _ in range(40):
        obs, *_ = env.step(np.array([0.0, ACTION_LIMIT, 0.0], dtype=np.float32))
        lowest.append(task.geometry(env, obs).clearance)
    assert min(lowest) > -0.01  # stopped at the face, not pushed through
    assert obs[1] - start < 0.06  # 40 full steps would move it about 0.3 m


def test_sac_her_trains_resumes_and_freezes(task, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from guardrl.nominal.load import nominal_factory
    from guardrl.nominal.sac_her import SACHERConfig, save_sac_her, train_sac_her

    config = SACHERConfig(total_steps=240, learning_starts=210, checkpoint_every=120,
                          batch_size=32)
    model, stats = train_sac_her(task.make_goal_env, config, tmp_path, progress=False)
    assert stats["steps"] == 240 and (tmp_path / "training" / "model.zip").is_file()
    longer = dataclasses.replace(config, total_steps=300)
    model, stats = train_sac_her(task.make_goal_env, longer, tmp_path, progress=False)
    assert stats["steps"] == 300  # resumed: 60 more steps, not 300
    save_sac_her(tmp_path / "actor.pt", model, longer, task.name)
    env = task.make_env()
    try:
        nominal = nominal_factory(task, tmp_path / "actor.pt")(env)
        obs, _ = task.reset(env, 5)
        action = nominal(obs)
        expected, _ = model.predict(goal_dict(obs), deterministic=True)
        np.testing.assert_allclose(action, expected, atol=1e-6)
        assert nominal.batch([obs, obs]).shape == (2, 3)
        samples = np.array([nominal.sample(obs, np.random.default_rng(i)) for i in range(20)])
        assert np.all(np.abs(samples) <= ACTION_LIMIT + 1e-9) and samples.std(axis=0).min() > 0
    finally:
        env.close()
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ArtifactError):
        nominal_factory(task, tmp_path / "bad.pt")


def test_every_stage_runs_on_pybullet(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """train-nominal (SAC+HER) → collect → train-critic → train-guard → evaluate (+ figures)
    → bench-latency through the presets, at tiny budgets."""
    from guardrl.experiments import pipeline, presets

    run = tmp_path / "run"
    nominal = presets.nominal_stage(TASK)
    assert nominal.kind == "sac_her"
    pipeline.run_train_nominal(dataclasses.replace(
        nominal, run_dir=run, results_dir=tmp_path / "results", eval_episodes=2,
        progress=False, sac_her=dataclasses.replace(nominal.sac_her, total_steps=220,
                                                    learning_starts=210, batch_size=32)))
    assert (tmp_path / "results" / TASK / "nominal.json").is_file()
    collect = presets.collect_stage(TASK)
    summary = pipeline.run_collect(dataclasses.replace(
        collect, run_dir=run, progress=False,
        collect=dataclasses.replace(collect.collect, steps=3000)))
    assert summary["transitions"] == 3000 and 0.0 < summary["hard_rate"] < 1.0
    critic = presets.critic_stage(TASK)
    assert critic.critic.hard_discount == 0.50 and critic.critic.feature_dim == 9
    pipeline.run_train_critic(dataclasses.replace(
        critic, run_dir=run, progress=False, shuffled_control=False,
        results_dir=tmp_path / "results",
        critic=dataclasses.replace(critic.critic, steps=100)))
    online = presets.online_stage(TASK)
    assert online.guard.trust_radius == 0.008 and online.guard.candidates == 96
    guard = pipeline.run_train_guard(dataclasses.replace(
        online, run_dir=run, progress=False,
        online=dataclasses.replace(online.online, total_steps=300, update_after=100,
                                   intervention_start=150, recovery_pretrain=20,
                                   batch_size=64)))
    assert guard["steps"] >= 300
    evaluation = pipeline.run_evaluate(dataclasses.replace(
        presets.evaluate_stage(TASK), run_dir=run, training_seeds=(0,), episodes=1,
        results_dir=tmp_path / "results", progress=False))
    result = json.loads(Path(evaluation["results"]).read_text())
    assert set(result["methods"]) == {"nominal", "guardrail", "soft_only", "recovery_only"}
    assert any(f.endswith("distance_distribution.png") for f in evaluation["figures"])
    latency = pipeline.run_bench_latency(dataclasses.replace(
        presets.latency_stage(TASK), run_dir=run, states=50, results_dir=None,
        cold_start=False))
    assert latency["states"] == 50


def test_figures_render_from_traces(task, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from guardrl.evaluation.report_panda import panda_figure_data, render_panda_figures

    def trace(clearances: list[float], tier: int) -> list[dict[str, object]]:
        return [{"position": [0.01 * i, 0.0, 0.2], "tier": tier, "clearance": c,
                 "hard_next": i + 1 < len(clearances) and clearances[i + 1] <= 0.02}
                for i, c in enumerate(clearances)]

    traces = {"nominal": [trace([0.06, 0.03, 0.01, 0.015, 0.05], 0), trace([0.07] * 4, 0)],
              "guardrail": [trace([0.06, 0.04, 0.03, 0.035, 0.05], 2), trace([0.07] * 4, 0)]}
    data = panda_figure_data(task, [11, 12], traces, training_seed=0)
    assert [e["episode_seed"] for e in data["representative"]] == [11]
    paths = render_panda_figures(data, tmp_path)
    assert len(paths) == 3 and all(Path(p).stat().st_size > 10_000 for p in paths)
