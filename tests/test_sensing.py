"""Delay- and noise-aware sensing (``guardrl.runtime.sensing``): the arms' forward models
against the real simulators, the present geometry a delay-aware guard decides on, the
stale-observation fail-safe and the clearance filter."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from guardrl.errors import ConfigError
from guardrl.evaluation.faults import FaultConfig, FaultyGuardedPolicy
from guardrl.evaluation.rollout import run_episode
from guardrl.experiments import artifacts
from guardrl.nominal.bc import box_bounds, load_nominal, make_nominal
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.records import Tier
from guardrl.runtime.sensing import Sensing, StaleObservationError, sensing_for
from guardrl.seeds import eval_seeds
from guardrl.tasks import make_task
from guardrl.tasks.base import Geometry

ROOT = artifacts.ARTIFACTS / "pointmaze-medium"


def _rollout(name: str, episodes: int, steps: int) -> list[tuple[list[Geometry], list[np.ndarray],
                                                                   list[np.ndarray]]]:
    """(geometries, executed actions, safety-point positions) of noisy-expert episodes."""
    task: Any = make_task(name)
    env = task.make_env()
    rng = np.random.default_rng(0)
    out = []
    try:
        low, high = env.action_space.low, env.action_space.high
        point = (lambda obs: task.tcp(env)) if hasattr(task, "tcp") else task.position
        for episode in range(episodes):
            obs, _ = task.reset(env, 4_000 + episode)
            expert = task.expert(env)
            geometries, actions, points = [task.geometry(env, obs)], [], [point(obs)]
            for _ in range(steps):
                a = np.asarray(expert(obs), dtype=np.float64)
                a = np.clip(a + 0.3 * (high - low) / 2 * rng.standard_normal(a.shape), low, high)
                obs, _, terminated, truncated, _ = env.step(a.astype(np.float32))
                actions.append(a)
                geometries.append(task.geometry(env, obs, a))
                points.append(point(obs))
                if terminated or truncated:
                    break
            out.append((geometries, actions, points))
    finally:
        env.close()
    return out


def _errors(name: str, horizon: int, rollouts: Any, within: float,
            beyond: float = -1.0) -> tuple[np.ndarray, ...]:
    """|predicted − true| and |shown − true| clearance after ``horizon`` steps, and the
    error of ĝᵀ(realised Δx), from states with ``beyond`` < clearance ≤ ``within``."""
    task = make_task(name)
    pred, naive, exact = [], [], []
    for geometries, actions, points in rollouts:
        for t in range(len(actions) - horizon):
            g = geometries[t]
            if not beyond < g.clearance <= within:
                continue
            true = geometries[t + horizon].clearance
            before = np.array(actions[max(0, t - 32):t]).reshape(-1, len(actions[0]))
            pred.append(abs(task.predict_geometry(g, np.array(actions[t:t + horizon]),
                                                  before).clearance - true))
            naive.append(abs(g.clearance - true))
            exact.append(abs(g.clearance + g.away @ (points[t + horizon] - points[t]) - true))
    return np.array(pred), np.array(naive), np.array(exact)


def test_panda_forward_model_predicts_the_clearance_k_steps_on() -> None:
    """The displacement model (73% of the command realised, measured) predicts the clearance
    1-3 steps ahead 5-10x closer than the delayed reading (measured medians 0.2 / 0.3 /
    0.6 mm against 1.8 / 2.5 / 3.3 mm)."""
    rollouts = _rollout("panda-reach-obstacle", 3, 100)
    for horizon in (1, 2, 3):
        pred, naive, _ = _errors("panda-reach-obstacle", horizon, rollouts, 0.08)
        assert len(pred) > 50
        assert np.median(pred) < 0.35 * np.median(naive), horizon
        assert np.median(pred) < 1e-3, horizon


def test_metaworld_clearance_moves_with_the_displacement_along_the_normal() -> None:
    """Meta-World: d' = d + ĝᵀΔx is exact for the realised TCP displacement (to round-off
    where the same box face stays nearest); the lagged-mocap motion model, started from
    the executed commands, beats the delayed reading in the approach band 0.05-0.127 m
    (measured medians 4.6 vs 19 mm at 3 steps). Within 0.05 m the hand mostly rests
    against an obstacle and the delayed reading is better (measured 22 vs 2 mm); see
    docs/robustness.md#delay-aware-guarding."""
    rollouts = _rollout("metaworld-pick-place-wall", 2, 120)
    _, naive, exact = _errors("metaworld-pick-place-wall", 1, rollouts, 0.127)
    assert len(exact) > 30 and np.mean(exact < 1e-9) > 0.3
    assert np.median(exact) < 0.1 * np.median(naive)
    pred3, naive3, _ = _errors("metaworld-pick-place-wall", 3, rollouts, 0.127, beyond=0.05)
    assert len(pred3) > 30 and np.median(pred3) < 0.5 * np.median(naive3)


def _stub_guard(**config: Any) -> Any:
    seen: list[float] = []

    def decide(features: np.ndarray, nominal: np.ndarray, clearance: float,
               approach: float) -> tuple[np.ndarray, Any]:
        seen.append(clearance)
        return np.asarray(nominal, dtype=np.float32), SimpleNamespace(tier=Tier.NOMINAL,
                                                                      lock_steps=0)

    return SimpleNamespace(config=GuardConfig(**config), decide=decide, seen=seen,
                           reset=lambda: None)


@pytest.mark.parametrize("delay", [1, 3])
def test_delay_aware_guard_decides_on_the_present_geometry(delay: int) -> None:
    """On a geometry sequence that follows the forward model, a guard told the latency sees
    the present clearance exactly from step k on (before: what the padded buffer allows),
    while a guard told nothing sees the clearance of k steps ago."""
    task = make_task("panda-reach-obstacle")
    rng = np.random.default_rng(1)
    actions = rng.uniform(-0.01, 0.01, size=(12, 3))
    truth = [Geometry(clearance=0.10, away=np.array([0.0, 1.0, 0.0]),
                      velocity=np.zeros(3), approach_speed=0.0, goal_distance=0.3)]
    for a in actions:
        truth.append(task.predict_geometry(truth[-1], a[None, :]))

    class Nominal:
        t = 0

        def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
            Nominal.t += 1
            return actions[Nominal.t - 1].astype(np.float32)

    env = SimpleNamespace(action_space=SimpleNamespace(low=-0.01 * np.ones(3),
                                                       high=0.01 * np.ones(3)))
    aware, blind = _stub_guard(observation_latency=delay), _stub_guard()
    for guard in (aware, blind):
        Nominal.t = 0
        policy = FaultyGuardedPolicy(task, env, Nominal(), guard,
                                     FaultConfig(observation_delay=delay))
        policy.reset()
        for t in range(len(actions)):
            policy.act(None, truth[t])
    present = [g.clearance for g in truth[:-1]]
    np.testing.assert_allclose(aware.seen, present, atol=1e-12)
    assert blind.seen == [present[max(t - delay, 0)] for t in range(len(present))]
    assert not np.allclose(blind.seen, present)


def _pointmaze_policy(deploy: dict[str, Any], delay: int, stamped: bool) -> Any:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    low, high = box_bounds(env)
    guard = artifacts.load_guard("pointmaze-medium", ROOT / "online" / "seed0",
                                 ROOT / "critic" / "critic.pt", "guardrail", low, high,
                                 deploy={"guard": deploy})
    actor, _ = load_nominal(ROOT / "nominal" / "actor.pt")
    policy = FaultyGuardedPolicy(task, env, make_nominal(task, env, actor), guard,
                                 FaultConfig(observation_delay=delay), stamped=stamped)
    return task, env, policy


def test_a_stale_observation_fails_closed() -> None:
    """Told latency 0 but shown stamped observations 2 steps late, the guard answers every
    late step with its on_invalid action (``stop``: the box midpoint), counted as fail-safe
    steps; with "raise" it raises; told the latency 2, nothing fails."""
    task, env, policy = _pointmaze_policy({"on_invalid": "stop"}, delay=2, stamped=True)
    executed: list[np.ndarray] = []
    act = policy.act
    policy.act = lambda obs, g: executed.append(act(obs, g)) or executed[-1]  # type: ignore
    try:
        metrics = run_episode(task, env, policy, eval_seeds(1)[0])
        assert metrics.fail_safe_steps == metrics.steps - 1  # step 0's reading is fresh
        np.testing.assert_array_equal(np.stack(executed[1:]), 0.0)
        assert np.any(executed[0] != 0.0)
    finally:
        env.close()
    task, env, policy = _pointmaze_policy({}, delay=2, stamped=True)
    try:
        with pytest.raises(StaleObservationError, match="1 steps old at step 1"):
            run_episode(task, env, policy, eval_seeds(1)[0])
    finally:
        env.close()
    task, env, policy = _pointmaze_policy({"observation_latency": 2, "on_invalid": "stop"},
                                          delay=2, stamped=True)
    try:
        assert run_episode(task, env, policy, eval_seeds(1)[0]).fail_safe_steps == 0
    finally:
        env.close()


def test_unstamped_guard_without_options_has_no_sensing() -> None:
    task = make_task("pointmaze-medium")
    assert sensing_for(task, GuardConfig()) is None
    assert sensing_for(task, GuardConfig(), stamped=True) is not None
    assert sensing_for(task, GuardConfig(observation_latency=1)) is not None
    with pytest.raises(ConfigError, match="observation_latency"):
        GuardConfig(observation_latency=-1)
    with pytest.raises(ConfigError, match="clearance_noise"):
        GuardConfig(clearance_noise=-0.01)


def test_noise_filter_shrinks_the_clearance_noise_and_reports_a_lower_bound() -> None:
    """A still arm, σ = 0.01 white noise on d_obs: the filtered estimate's spread is
    σ·√(K/(2−K)) (within 15%) and the guard is shown that estimate minus z·σ_f."""
    task = make_task("panda-reach-obstacle")
    sensing = Sensing(task, noise=0.01, gain=0.35, margin=2.0)
    rng = np.random.default_rng(3)
    base = Geometry(clearance=0.05, away=np.array([0.0, 1.0, 0.0]), velocity=np.zeros(3),
                    approach_speed=0.0, goal_distance=0.2)
    shown, features = [], []
    for _ in range(4000):
        noisy = dataclasses.replace(base, clearance=0.05 + 0.01 * rng.standard_normal())
        g, phi = sensing.observe(noisy)
        sensing.record(np.zeros(3))
        shown.append(g.clearance)
        features.append(phi[7])
    shown_arr = np.array(shown[100:])
    expected = 0.01 * np.sqrt(0.35 / 1.65)
    assert sensing.filtered_sigma == pytest.approx(expected)
    assert shown_arr.std() == pytest.approx(expected, rel=0.15)
    assert shown_arr.mean() == pytest.approx(0.05 - 2.0 * expected, abs=0.001)
    # the features see the unbiased estimate (clearance_norm = d / 0.08)
    assert np.mean(features[100:]) * 0.08 == pytest.approx(0.05, abs=0.001)


def test_turned_normal_restarts_the_filtered_normal() -> None:
    """Another face becomes the nearest (ĝ turns by 90°): with the turn restart ĝ̂ is the
    measured ĝ at once; without it ĝ̂ still points mostly at the old face, and the approach
    speed the guard reads is wrong."""
    task = make_task("panda-reach-obstacle")
    old_face, new_face = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    velocity = np.array([-0.005, 0.0, 0.0])  # moving toward the new face
    shown = []
    for turn in (30.0, None):
        sensing = Sensing(task, noise=0.01, gain=0.2, turn=turn, gate=None)
        for away in (old_face,) * 20 + (new_face,):
            g, _ = sensing.observe(Geometry(clearance=0.05, away=away, velocity=velocity,
                                            approach_speed=float(-velocity @ away),
                                            goal_distance=0.2))
            sensing.record(np.zeros(3))
        shown.append(g)
    restarted, lagging = shown
    np.testing.assert_allclose(restarted.away, new_face)
    assert restarted.approach_speed == pytest.approx(0.005)
    assert float(np.asarray(lagging.away) @ old_face) > 0.9
    assert lagging.approach_speed < 0.002


def test_innovation_gate_restarts_the_estimate_and_its_spread() -> None:
    """A reading 10σ below the prediction (the model lost the truth) restarts the estimate
    from it, with the spread back at σ; a 1σ reading is filtered. Without the gate the
    estimate moves by K of the jump only."""
    task = make_task("panda-reach-obstacle")
    base = Geometry(clearance=0.05, away=np.array([0.0, 1.0, 0.0]), velocity=np.zeros(3),
                    approach_speed=0.0, goal_distance=0.2)
    for gate, expected in ((3.0, 0.05 - 0.1), (None, 0.05 - 0.2 * 0.1)):
        sensing = Sensing(task, noise=0.01, gain=0.2, margin=2.0, gate=gate)
        for _ in range(30):
            sensing.observe(base)
            sensing.record(np.zeros(3))
        assert sensing.sigma_f == pytest.approx(sensing.filtered_sigma, rel=0.01)
        g, _ = sensing.observe(dataclasses.replace(base, clearance=0.05 - 0.1))
        assert g.clearance + 2.0 * sensing.sigma_f == pytest.approx(expected)
        assert sensing.restarts == (1 if gate else 0)
        if gate:
            assert sensing.sigma_f == pytest.approx(0.01)
    with pytest.raises(ValueError, match="gate"):
        Sensing(task, noise=0.01, gate=0.0)
    with pytest.raises(ValueError, match="turn"):
        Sensing(task, noise=0.01, turn=180.0)


class LateObservations(gym.Wrapper):  # type: ignore[type-arg]
    """Returns the observation of ``delay`` steps ago, with its step in ``info``."""

    def __init__(self, env: Any, delay: int) -> None:
        super().__init__(env)
        self.delay = delay
        self.buffer: list[tuple[Any, int]] = []

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self.buffer = [(obs, 0)]
        return obs, {**info, "measured_step": 0}

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.buffer.append((obs, self.buffer[-1][1] + 1))
        late, step = self.buffer[max(0, len(self.buffer) - 1 - self.delay)]
        return late, reward, terminated, truncated, {**info, "measured_step": step}


@pytest.mark.parametrize("latency", [0, 2])
def test_guarded_env_checks_the_stamp_and_fails_closed(latency: int) -> None:
    """GuardedEnv with ``stamp_key``: observations 2 steps late fail closed (tier
    ``invalid``, the stop action) for a guard told latency 0, and never for one told 2."""
    from guardrl.runtime.wrappers import GuardedEnv

    task = make_task("pointmaze-medium")
    inner = task.make_env()
    low, high = box_bounds(inner)
    guard = artifacts.load_guard("pointmaze-medium", ROOT / "online" / "seed0",
                                 ROOT / "critic" / "critic.pt", "guardrail", low, high,
                                 deploy={"guard": {"observation_latency": latency,
                                                   "on_invalid": "stop"}})
    env = GuardedEnv(LateObservations(inner, 2), guard, task, stamp_key="measured_step")
    assert env.sensing is not None
    try:
        env.reset(seed=eval_seeds(1)[0])
        tiers, reasons = [], []
        for _ in range(6):
            _, _, _, _, info = env.step(np.array([0.5, 0.5], dtype=np.float32))
            tiers.append(info["guardrail"]["tier"])
            reasons.append(info["guardrail"]["invalid_reason"])
    finally:
        env.close()
    if latency == 0:
        assert tiers[0] != "invalid" and all(t == "invalid" for t in tiers[1:])
        assert "steps old" in reasons[1]
    else:
        assert "invalid" not in tiers
