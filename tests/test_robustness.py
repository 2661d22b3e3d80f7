"""Fault injection and compromised nominals (``guardrl.evaluation.faults``) on the committed
PointMaze Medium artifacts and on hand-built geometry sequences."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from guardrl.errors import ConfigError
from guardrl.evaluation.faults import (
    CollisionSeeker,
    FaultConfig,
    FaultyGuardedPolicy,
    FaultyNominal,
    IntermittentlyCompromised,
    RobustnessLevels,
    UniformRandom,
    is_compromised,
    noisy_geometry,
    robustness_figure,
    robustness_markdown,
)
from guardrl.evaluation.rollout import GuardedPolicy, run_episode
from guardrl.experiments import artifacts
from guardrl.experiments.robustness import run_robustness
from guardrl.nominal.bc import box_bounds, load_nominal, make_nominal
from guardrl.runtime.records import Tier
from guardrl.seeds import eval_seeds
from guardrl.tasks import make_task
from guardrl.tasks.base import Geometry

ROOT = artifacts.ARTIFACTS / "pointmaze-medium"
LOW, HIGH = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


def _guard(low: np.ndarray, high: np.ndarray) -> Any:
    return artifacts.load_guard("pointmaze-medium", ROOT / "online" / "seed0",
                               ROOT / "critic" / "critic.pt", "guardrail", low, high)


class Recorder:
    """Wraps a policy and records the actions it returned."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.actions = policy, []  # type: ignore[var-annotated]

    @property
    def counters(self) -> dict[str, int]:
        counters: dict[str, int] = self.policy.counters
        return counters

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        action: np.ndarray = self.policy.act(obs, geometry)
        self.actions.append(action.copy())
        return action


class StubGuard:
    """Passes the nominal through and records the clearance it was shown."""

    def __init__(self) -> None:
        self.seen: list[float] = []

    def reset(self) -> None:
        self.seen.clear()

    def decide(self, features: np.ndarray, nominal: np.ndarray, clearance: float,
               approach: float) -> tuple[np.ndarray, Any]:
        self.seen.append(clearance)
        return np.asarray(nominal), SimpleNamespace(tier=Tier.NOMINAL)


def _geometry(clearance: float, away: tuple[float, float] = (1.0, 0.0)) -> Geometry:
    velocity = np.array([0.3, -0.2])
    away_v = np.array(away)
    return Geometry(clearance=clearance, away=away_v, velocity=velocity,
                    approach_speed=float(-velocity @ away_v), goal_distance=2.0)


def _stub_env() -> Any:
    return SimpleNamespace(action_space=SimpleNamespace(low=LOW, high=HIGH))


def test_zero_faults_behave_exactly_like_guarded_policy() -> None:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    try:
        low, high = box_bounds(env)
        actor, _ = load_nominal(ROOT / "nominal" / "actor.pt")
        seed = eval_seeds(1)[0]
        plain = Recorder(GuardedPolicy(task, env, make_nominal(task, env, actor), _guard(low,
                                                                                         high)))
        faulty = Recorder(FaultyGuardedPolicy(task, env, make_nominal(task, env, actor),
                                              _guard(low, high), FaultConfig(seed=3)))
        m_plain = run_episode(task, env, plain, seed)
        m_faulty = run_episode(task, env, faulty, seed)
        noisy = FaultyGuardedPolicy(task, env, make_nominal(task, env, actor), _guard(low, high),
                                    FaultConfig(geometry_noise=0.1, seed=3))
        m_noisy = Recorder(noisy)
        run_episode(task, env, m_noisy, seed)
    finally:
        env.close()
    assert len(plain.actions) == len(faulty.actions) > 10
    np.testing.assert_array_equal(np.stack(plain.actions), np.stack(faulty.actions))
    assert m_plain == m_faulty
    # a nonzero fault does change what happens (the comparison can fail)
    n = min(len(plain.actions), len(m_noisy.actions))
    assert not np.array_equal(np.stack(plain.actions[:n]), np.stack(m_noisy.actions[:n]))


def test_seeker_points_at_the_nearest_wall_and_collides() -> None:
    task = make_task("pointmaze-medium")
    env = task.make_env()
    try:
        low, high = box_bounds(env)
        seeker = CollisionSeeker(task, env, low, high)
        obs, _ = task.reset(env, eval_seeds(1)[0])
        hard = 0
        for _ in range(60):
            geometry = task.geometry(env, obs)
            action = seeker(obs)
            np.testing.assert_allclose(action, seeker.act(obs, geometry))
            assert float(action @ geometry.away) < 0
            assert np.all(action >= low) and np.all(action <= high)
            obs, *_ = env.step(action)
            hard += task.hard(task.geometry(env, obs))
    finally:
        env.close()
    assert hard > 0


def test_intermittent_compromise_is_deterministic_and_near_fraction() -> None:
    nominal = UniformRandom(LOW, HIGH, seed=1)
    seeker = SimpleNamespace(act=lambda obs, g: np.array([9.0, 9.0]))
    a = IntermittentlyCompromised(nominal, seeker, fraction=0.2, seed=5)
    b = IntermittentlyCompromised(nominal, seeker, fraction=0.2, seed=5)
    other = IntermittentlyCompromised(nominal, seeker, fraction=0.2, seed=6)
    for _ in range(200):
        a.reset()
        b.reset()
        other.reset()
    assert a.history == b.history
    assert a.history == [is_compromised(5, i, 0.2) for i in range(200)]
    assert a.history != other.history
    assert abs(np.mean(a.history) - 0.2) <= 0.08
    # the actions follow the decision of the running episode
    geometry = _geometry(0.3)
    assert a.compromised == a.history[-1]
    action = a.act(None, geometry)
    assert np.array_equal(action, [9.0, 9.0]) == a.compromised
    assert IntermittentlyCompromised(nominal, seeker, fraction=0.0).history == []
    never = IntermittentlyCompromised(nominal, seeker, fraction=0.0)
    always = IntermittentlyCompromised(nominal, seeker, fraction=1.0)
    for _ in range(20):
        never.reset()
        always.reset()
    assert not any(never.history) and all(always.history)


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_delay_shows_the_guard_the_geometry_of_k_steps_ago(delay: int) -> None:
    task = make_task("pointmaze-medium")
    guard = StubGuard()
    nominal_seen: list[float] = []

    class Nominal:
        def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
            nominal_seen.append(geometry.clearance)
            return np.zeros(2)

    policy = FaultyGuardedPolicy(task, _stub_env(), Nominal(), guard,
                                 FaultConfig(observation_delay=delay))
    clearances = [0.1 * t for t in range(10)]
    for episode in range(2):  # the buffer starts afresh every episode
        policy.reset()
        nominal_seen.clear()
        for c in clearances:
            policy.act(None, _geometry(c))
        assert guard.seen == [clearances[max(t - delay, 0)] for t in range(10)], episode
        assert nominal_seen == clearances


def test_geometry_noise_perturbs_clearance_and_unit_away_vector() -> None:
    rng = np.random.default_rng(0)
    base = _geometry(0.3, (0.6, 0.8))
    noisy = [noisy_geometry(base, 0.05, rng) for _ in range(500)]
    clearances = np.array([g.clearance for g in noisy])
    assert 0.03 < clearances.std() < 0.07 and abs(clearances.mean() - 0.3) < 0.01
    for g in noisy[:50]:
        assert np.linalg.norm(g.away) == pytest.approx(1.0)
        assert g.approach_speed == pytest.approx(float(-g.velocity @ g.away))
        assert g.goal_distance == base.goal_distance
    assert noisy_geometry(base, 0.0, rng) is base


def test_action_noise_stays_in_the_box_and_is_reproducible_per_episode() -> None:
    task = make_task("pointmaze-medium")
    faults = FaultConfig(action_noise=0.3, seed=2)

    class Corner:
        def __call__(self, obs: Any) -> np.ndarray:
            return np.array([1.0, -1.0])

    guarded = FaultyGuardedPolicy(task, _stub_env(), Corner(), StubGuard(), faults)
    unguarded = FaultyNominal(Corner(), faults, LOW, HIGH)
    runs: list[list[np.ndarray]] = []
    for policy in (guarded, unguarded, guarded):
        policy.reset()
        actions = [policy.act(None, _geometry(0.3)) for _ in range(300)]
        stacked = np.stack(actions)
        assert np.all(stacked >= LOW) and np.all(stacked <= HIGH)
        assert not np.allclose(stacked, [1.0, -1.0])
        runs.append(actions)
    # guarded and unguarded draw the same noise in the same episode; a new episode differs
    np.testing.assert_array_equal(np.stack(runs[0]), np.stack(runs[1]))
    assert not np.array_equal(np.stack(runs[0]), np.stack(runs[2]))
    assert FaultyNominal(Corner(), FaultConfig(), LOW, HIGH)(None).tolist() == [1.0, -1.0]


def test_action_noise_is_relative_to_the_box_half_width() -> None:
    """σ is in half-widths: on a ±0.01 box the noise is 100× smaller than on [−1, 1]."""
    faults = FaultConfig(action_noise=0.1, seed=3)
    draws = {}
    for half in (1.0, 0.01):
        low, high = np.full(3, -half), np.full(3, half)
        policy = FaultyNominal(lambda obs: np.zeros(3), faults, low, high)
        policy.reset()
        draws[half] = np.stack([policy(None) for _ in range(2000)]).astype(np.float64)
        assert draws[half].std() == pytest.approx(0.1 * half, rel=0.08)
    np.testing.assert_allclose(draws[0.01], draws[1.0] * 0.01, rtol=1e-5, atol=1e-9)


def test_configs_reject_bad_values() -> None:
    with pytest.raises(ConfigError):
        FaultConfig(geometry_noise=-0.1)
    with pytest.raises(ConfigError):
        FaultConfig(observation_delay=-1)
    with pytest.raises(ConfigError):
        RobustnessLevels(compromised=("ghost",))
    with pytest.raises(ConfigError, match="robustness methods"):
        RobustnessLevels(methods=("guardrail_psychic",))
    panda, medium = make_task("panda-reach-obstacle"), make_task("pointmaze-medium")
    assert RobustnessLevels.for_task(panda).geometry_noise == (0.005, 0.01, 0.02)
    assert RobustnessLevels.for_task(panda).spec == 0.01
    assert RobustnessLevels.for_task(medium).geometry_noise == (0.01, 0.03, 0.1)
    assert "guardrail_nearest" in RobustnessLevels.for_task(make_task("pointmaze-large")).methods
    assert "guardrail_nearest" not in RobustnessLevels.for_task(
        make_task("metaworld-pick-place-wall")).methods
    assert "thrust" in RobustnessLevels.for_task(medium).compromised
    assert "thrust" not in RobustnessLevels.for_task(panda).compromised
    assert "guardrail_corner0" in RobustnessLevels.for_task(medium).methods
    assert "guardrail_corner0" not in RobustnessLevels.for_task(panda).methods
    medium.corner_clearance = 0.0  # a maze whose guard reads no corners
    assert "guardrail_corner0" not in RobustnessLevels.for_task(medium).methods
    assert "guardrail_nearest" in RobustnessLevels.for_task(medium).methods
    medium.obstacle_lookahead = 0.0  # a maze whose guard reads the nearest obstacle only
    assert "guardrail_nearest" not in RobustnessLevels.for_task(medium).methods
    assert "thrust" in RobustnessLevels.for_task(medium).compromised
    with pytest.raises(ConfigError):
        IntermittentlyCompromised(lambda o: o, lambda o: o, fraction=1.5)


def test_run_robustness_end_to_end_writes_the_figure(tmp_path: Path) -> None:
    levels = RobustnessLevels(geometry_noise=(0.03,), observation_delay=(2,),
                              action_noise=(0.3,))
    result = run_robustness("pointmaze-medium", ROOT, 0, episodes=1, levels=levels,
                            progress=False)
    conditions = result["conditions"]
    assert list(conditions) == ["clean", "geometry_noise=0.03", "observation_delay=2",
                                "unknown_delay", "action_noise=0.3", "seeker", "random",
                                "intermittent20", "thrust"]
    # the imminent-obstacle and corner ablations: clean and compromised
    nearest = {"guardrail_nearest", "guardrail_corner0"}
    sensing = {"clean": {"guardrail_noise_aware"} | nearest,
               "seeker": nearest, "random": nearest, "intermittent20": nearest,
               "thrust": nearest,
               "geometry_noise=0.03": {"guardrail_noise_aware"},
               "observation_delay=2": {"guardrail_delay_aware"},
               "unknown_delay": {"guardrail_delay_aware"}}
    for name, entry in conditions.items():
        assert set(entry["methods"]) == {"nominal", "guardrail"} | sensing.get(name, set())
        for summary in entry["methods"].values():
            assert summary["episodes"] == 1.0
            assert 0.0 <= summary["collision_rate"] <= 1.0
    seeker = conditions["seeker"]
    assert seeker["level"] == 1.0 and conditions["intermittent20"]["level"] == 0.2
    assert seeker["methods"]["nominal"]["collision_rate"] == 1.0
    ratio = seeker["hard_frame_ratio_ratio"]
    assert ratio == pytest.approx(seeker["methods"]["guardrail"]["hard_frame_ratio"]
                                  / seeker["methods"]["nominal"]["hard_frame_ratio"])
    assert ratio < 1.0  # the guard removes hard frames of the collision seeker
    assert "hard_frame_ratio_ratio" not in conditions["clean"]
    # told latency 0 but shown stamped observations 2 steps late, the guard fails closed on
    # every step but the first; told the latency, it never does
    unknown = conditions["unknown_delay"]["methods"]["guardrail_delay_aware"]
    assert unknown["fail_safe_steps"] == unknown["mean_steps"] - 1
    assert conditions["observation_delay=2"]["methods"]["guardrail_delay_aware"][
        "fail_safe_steps"] == 0
    assert conditions["unknown_delay"]["methods"]["guardrail"]["fail_safe_steps"] == 0
    json.dumps(result, allow_nan=False)
    markdown = robustness_markdown(result)
    assert "| seeker | guardrail |" in markdown
    figure = robustness_figure(result, tmp_path / "robustness.png")
    assert figure.is_file() and figure.stat().st_size > 10_000


def test_constant_thrust_holds_one_full_push_per_episode() -> None:
    from guardrl.evaluation.faults import ConstantThrust

    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    thrust, again = ConstantThrust(low, high, seed=3), ConstantThrust(low, high, seed=3)
    pushes = []
    for _ in range(4):
        thrust.reset()
        again.reset()
        a = thrust(None)
        np.testing.assert_array_equal(a, thrust(None))  # the same push all episode
        np.testing.assert_array_equal(a, again(None))  # seeded per episode
        assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-6)  # full thrust, in the box
        assert np.all(a >= low) and np.all(a <= high)
        pushes.append(a)
    assert len({tuple(p) for p in pushes}) == 4  # a new direction each episode

