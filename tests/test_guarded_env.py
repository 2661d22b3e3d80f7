"""GuardedEnv: gymnasium's env checker, the decision report in info, space checks, bad
input, and a real PointMaze Medium rollout that matches the guard driven by hand.

Uses the committed demo bundle (artifacts/pointmaze-medium/guard.guardrl); no training.
"""

from __future__ import annotations

import doctest
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

import guardrl
import guardrl.runtime.wrappers
from guardrl.errors import InvalidInputError, SpecMismatchError
from guardrl.runtime.bundle import DEMO_BUNDLE
from guardrl.runtime.records import Tier
from guardrl.runtime.wrappers import GuardedEnv, episode_guard_seed
from guardrl.tasks import make_task
from guardrl.tasks.pointmaze import PointMazeTask

TASK = "pointmaze-medium"
WALL_HEADING = np.array([1.0, 0.0], dtype=np.float32)
WALL_SEED = 4  # from here WALL_HEADING meets a wall: gated, soft corrections, then Recovery


@pytest.fixture
def task() -> PointMazeTask:
    t = make_task(TASK)
    assert isinstance(t, PointMazeTask)
    return t


def guarded(task: PointMazeTask, on_invalid: str | None = None, **kw: Any) -> GuardedEnv:
    return GuardedEnv(task.make_env(), guardrl.load(DEMO_BUNDLE, on_invalid=on_invalid), task,
                      **kw)


def test_check_env(task: PointMazeTask) -> None:
    """gymnasium's checker: spaces, seeded reset/step determinism, fresh data per call.
    (Render checks need a display; the wall time is left out of info, see the docstring.)"""
    env = guarded(task, record_latency=False)
    check_env(env, skip_render_check=True)
    env.close()


def test_latency_makes_info_nondeterministic(task: PointMazeTask) -> None:
    """Why check_env runs with record_latency=False: two seeded steps differ only in the
    wall time of their decision."""
    env = guarded(task)
    infos = []
    for _ in range(2):
        env.reset(seed=123)
        infos.append(env.step(WALL_HEADING)[4]["guardrail"])
    a, b = ({k: v for k, v in i.items() if k not in ("seconds", "nominal_action",
                                                      "executed_action")} for i in infos)
    assert a == b
    assert infos[0]["seconds"] > 0 and infos[1]["seconds"] > 0
    env.close()


def test_info_reports_each_decision(task: PointMazeTask) -> None:
    env = guarded(task)
    env.reset(seed=WALL_SEED)
    seen: dict[str, dict[str, Any]] = {}
    for _ in range(80):
        _, _, terminated, truncated, info = env.step(WALL_HEADING)
        report = info["guardrail"]
        assert set(report) == {
            "tier", "tier_code", "hard_risk_before", "soft_cost_before", "hard_risk_after",
            "soft_cost_after", "disagreement", "triggers", "accepted", "lock_steps",
            "clearance", "approach_speed", "nominal_action", "executed_action", "intervened",
            "invalid_reason", "seconds"}
        assert Tier(report["tier_code"]).label == report["tier"]
        assert env.last_decision is not None and env.last_decision.tier.label == report["tier"]
        np.testing.assert_array_equal(report["nominal_action"], WALL_HEADING)
        executed = report["executed_action"]
        assert executed.dtype == env.action_space.dtype
        assert env.action_space.contains(executed)
        assert report["seconds"] > 0 and report["invalid_reason"] == ""
        assert report["intervened"] == (report["tier"] in ("soft", "recovery"))
        if not report["intervened"]:
            np.testing.assert_array_equal(executed, WALL_HEADING)
        seen.setdefault(report["tier"], report)
        assert not (terminated or truncated)
    assert {"gated", "soft", "recovery"} <= set(seen), set(seen)
    gated, soft = seen["gated"], seen["soft"]
    assert gated["hard_risk_before"] is None and gated["approach_speed"] <= 0.01
    assert soft["accepted"] and soft["hard_risk_after"] < soft["hard_risk_before"]
    assert any(soft["triggers"].values())
    radius = env.guard.config.trust_radius  # the trust region (Eq. 4.18) holds
    assert np.linalg.norm(soft["executed_action"] - WALL_HEADING) <= radius + 1e-6
    assert seen["recovery"]["lock_steps"] >= 1
    env.close()


def test_rollout_matches_the_guard_driven_by_hand(task: PointMazeTask) -> None:
    """A real PointMaze episode with the trained BC nominal: GuardedEnv executes exactly the
    actions of the loop of guardrl.evaluation.rollout (geometry -> features -> decide)."""
    from guardrl.nominal.bc import load_nominal, make_nominal

    actor, _ = load_nominal(DEMO_BUNDLE.parent / "nominal" / "actor.pt")
    env = guarded(task)
    nominal = make_nominal(task, env, actor)
    by_hand_env = task.make_env()
    by_hand_nominal = make_nominal(task, by_hand_env, actor)
    guard = guardrl.load(DEMO_BUNDLE)
    seed = 900_000_003
    obs, _ = env.reset(seed=seed)
    obs2, _ = by_hand_env.reset(seed=seed)
    guard.reset()
    guard.reseed(episode_guard_seed(guard.config.seed, seed))
    geometry = task.geometry(by_hand_env, obs2)
    tiers = []
    for _ in range(400):
        obs, _, terminated, truncated, info = env.step(nominal(obs))
        action, decision = guard.decide(task.features(geometry), by_hand_nominal(obs2),
                                        geometry.clearance, geometry.approach_speed)
        obs2, _, terminated2, truncated2, _ = by_hand_env.step(action)
        geometry = task.geometry(by_hand_env, obs2, action)
        np.testing.assert_array_equal(info["guardrail"]["executed_action"], action)
        assert info["guardrail"]["tier"] == decision.tier.label
        np.testing.assert_array_equal(obs["observation"], obs2["observation"])
        tiers.append(decision.tier.label)
        assert (terminated, truncated) == (terminated2, truncated2)
        if terminated or truncated:
            break
    assert len(set(tiers)) >= 2, set(tiers)  # the guard did more than pass through
    env.close()
    by_hand_env.close()


def test_seeded_reset_replays_the_episode(task: PointMazeTask) -> None:
    env = guarded(task)
    runs = []
    for _ in range(2):
        env.reset(seed=2)
        runs.append([env.step(WALL_HEADING)[4]["guardrail"]["executed_action"]
                     for _ in range(70)])
    np.testing.assert_array_equal(np.array(runs[0]), np.array(runs[1]))
    env.close()


def test_step_before_reset(task: PointMazeTask) -> None:
    env = guarded(task)
    with pytest.raises(ResetNeeded, match="call reset"):
        env.step(WALL_HEADING)
    env.close()


# -- space checks in the constructor -------------------------------------------------------


class _Box3(gym.Env[np.ndarray, np.ndarray]):
    """A stand-in env with a 3-D action (unit test only)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)


class _Discrete(_Box3):
    action_space = gym.spaces.Discrete(4)  # type: ignore[assignment]


class _RenamedFeatures(PointMazeTask):
    feature_names = ("away_x", "away_y", "velocity_x", "velocity_y", "approach_speed",
                     "goal_distance", "clearance_m")


def test_constructor_checks_spaces(task: PointMazeTask) -> None:
    guard = guardrl.load(DEMO_BUNDLE)
    with pytest.raises(SpecMismatchError, match=r"expected a Box action space of shape "
                                                r"\(2,\), got Discrete\(4\)"):
        GuardedEnv(_Discrete(), guard, task)
    with pytest.raises(SpecMismatchError, match=r"expects a 2-D action, got an action space "
                                                r"of shape \(3,\)"):
        GuardedEnv(_Box3(), guard, task)
    rescaled = gym.wrappers.RescaleAction(task.make_env(), -2.0, 2.0)
    with pytest.raises(SpecMismatchError, match=r"env action space: .* expects the action box "
                                                r"\[\[-1.0, -1.0\], \[1.0, 1.0\]\], got "
                                                r"\[\[-2.0, -2.0\], \[2.0, 2.0\]\]"):
        GuardedEnv(rescaled, guard, task)
    with pytest.raises(SpecMismatchError, match=r"expects 7 features .* computes 7 features "
                                                r"\[.*'clearance_m'\]"):
        GuardedEnv(task.make_env(), guard, _RenamedFeatures("medium"))
    with pytest.raises(TypeError, match="expected a Guardrail or a bundle path, got dict"):
        GuardedEnv(task.make_env(), {}, task)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"expected a task adapter with \.geometry\(\)"):
        GuardedEnv(task.make_env(), guard, object())  # type: ignore[arg-type]
    plain = GuardedEnv(gym.make("PointMaze_MediumDense-v3"), guard, task)  # no adapter data
    with pytest.raises(SpecMismatchError, match=r"cannot compute the geometry of this env "
                                                r"\(AttributeError: .*build the env with "
                                                r"task.make_env\(\)"):
        plain.reset(seed=0)
    plain.close()
    # a bundle path and a task name work as well
    env = GuardedEnv(task.make_env(), DEMO_BUNDLE, TASK)
    assert env.guard.feature_spec.task == TASK
    env.close()


# -- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(("action", "message"), [
    (np.array([np.nan, 0.0], np.float32), r"nominal_action: expected finite values, got "
                                           r"NaN/inf at \[\[0\]\]"),
    (np.zeros(3, np.float32), r"nominal_action: expected shape \(2,\), got \(3,\)"),
    (np.array([1.5, 0.0], np.float32), r"nominal action: expected values inside the action "
                                       r"box \[\[-1.0, -1.0\], \[1.0, 1.0\]\]"),
    (np.array(["a", "b"]), r"nominal_action: expected a numeric array, got dtype <U1"),
])
def test_bad_actions(task: PointMazeTask, action: np.ndarray, message: str) -> None:
    env = guarded(task)
    env.reset(seed=0)
    with pytest.raises(InvalidInputError, match=message):
        env.step(action)
    stop = guarded(task, on_invalid="stop")
    stop.reset(seed=0)
    _, _, _, _, info = stop.step(action)
    report = info["guardrail"]
    assert report["tier"] == "invalid" and report["intervened"]
    assert report["invalid_reason"].startswith(message.split(":")[0].replace("\\", ""))
    np.testing.assert_array_equal(report["executed_action"], [0.0, 0.0])
    env.close()
    stop.close()


class _NaNAfter(gym.ObservationWrapper[Any, Any, Any]):
    """Real PointMaze with a sensor fault: NaN position from step ``k`` on (unit test only)."""

    def __init__(self, env: gym.Env[Any, Any], k: int) -> None:
        super().__init__(env)
        self.k, self.t = k, 0

    def reset(self, **kw: Any) -> tuple[Any, dict[str, Any]]:
        self.t = 0
        return super().reset(**kw)

    def step(self, action: Any) -> Any:
        self.t += 1
        return super().step(action)

    def observation(self, observation: Any) -> Any:
        if self.t >= self.k:
            observation = dict(observation)
            observation["observation"] = observation["observation"].copy()
            observation["observation"][0] = np.nan
        return observation


def test_nan_observation(task: PointMazeTask) -> None:
    env = GuardedEnv(_NaNAfter(task.make_env(), 3), guardrl.load(DEMO_BUNDLE), task)
    env.reset(seed=0)
    env.step(WALL_HEADING)
    env.step(WALL_HEADING)
    with pytest.raises(InvalidInputError, match=r"observation: PointMaze "
                                                r"observation\['observation'\]: expected "
                                                r"finite values, got NaN/inf at \[\[0\]\]"):
        env.step(WALL_HEADING)
    for policy in ("stop", "recovery"):
        safe = GuardedEnv(_NaNAfter(task.make_env(), 3),
                          guardrl.load(DEMO_BUNDLE, on_invalid=policy), task)
        safe.reset(seed=0)
        for _ in range(3):
            safe.step(WALL_HEADING)  # the third returns the NaN observation
        _, _, _, _, info = safe.step(WALL_HEADING)
        report = info["guardrail"]
        assert report["tier"] == "invalid" and report["clearance"] is None
        assert report["invalid_reason"].startswith("observation: PointMaze observation")
        assert safe.action_space.contains(report["executed_action"])
        if policy == "stop":
            np.testing.assert_array_equal(report["executed_action"], [0.0, 0.0])
        safe.close()
    env.close()


def test_docstring_example_runs() -> None:
    result = doctest.testmod(guardrl.runtime.wrappers, raise_on_error=False)
    assert result.attempted >= 10
    assert result.failed == 0
