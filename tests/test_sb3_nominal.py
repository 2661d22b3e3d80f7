"""Any policy as the nominal (docs/nominal.md): a Stable-Baselines3 model loaded from its zip
gives the same guarded episodes as the same policy through guardrl's own checkpoint, and
``guardrl evaluate --nominal MODEL.zip`` evaluates every row with it."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from guardrl.errors import ArtifactError, ConfigError  # noqa: E402
from guardrl.experiments import pipeline, presets  # noqa: E402
from guardrl.experiments.stages import EvaluateStage  # noqa: E402
from guardrl.nominal import propose  # noqa: E402
from guardrl.nominal.load import (  # noqa: E402
    SB3_FORMAT,
    load_nominal,
    load_sb3_model,
    nominal_factory,
    sb3_algorithm,
)
from guardrl.tasks import make_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1] / "artifacts" / "pointmaze-medium"
"""The committed demo run: a trained PointMaze guard (online/seed0) and its BC nominal."""


class Recording(gym.Wrapper):  # type: ignore[type-arg]
    """Keeps every observation the env returns and every action it executes."""

    def __init__(self, env: gym.Env) -> None:  # type: ignore[type-arg]
        super().__init__(env)
        self.observations: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self.observations.append(np.array(obs))
        return obs, info

    def step(self, action: Any) -> Any:
        self.actions.append(np.array(action))
        out = self.env.step(action)
        self.observations.append(np.array(out[0]))
        return out


def _panda_guard(task: Any, low: np.ndarray, high: np.ndarray) -> Any:
    """A small untrained guard, with triggers and acceptance loose enough that it corrects."""
    import torch

    from guardrl.runtime.guard import Guardrail
    from guardrl.training.critic import CriticConfig, SafetyCritic
    from guardrl.training.recovery import RecoveryActor

    online = presets.online_stage(task.name)
    torch.manual_seed(0)
    critic = SafetyCritic(CriticConfig(feature_dim=task.feature_dim, action_dim=3,
                                       hidden_dim=16))
    recovery = RecoveryActor(task.feature_dim, 3, dataclasses.replace(online.recovery,
                                                                      hidden_dim=16), low, high)
    config = dataclasses.replace(online.guard, candidates=16, hard_high=0.05, hard_low=0.02,
                                 soft_threshold=0.5, uncertainty_threshold=0.05,
                                 feasibility_margin=0.0, merit_threshold=0.0)
    return Guardrail(critic.eval(), config, low, high, recovery=recovery.eval())


def test_panda_her_zip_and_internal_checkpoint_give_the_same_guarded_episodes(
        tmp_path: Path) -> None:
    """An SB3 SAC+HER model (dict observations) saved as its zip and exported to guardrl's
    checkpoint (sac_her's own save path): the same guard in front of either executes the
    same actions and sees the same observations, step for step, on the same seeds."""
    pytest.importorskip("pybullet")
    pytest.importorskip("panda_gym")
    from stable_baselines3 import SAC, HerReplayBuffer

    from guardrl.evaluation.rollout import GuardedPolicy, run_episode
    from guardrl.nominal.bc import box_bounds
    from guardrl.nominal.sac_her import SACHERConfig, save_sac_her
    from guardrl.runtime.records import Tier

    task = make_task("panda-reach-obstacle")
    task.max_episode_steps = 25  # short episodes (an instance attribute; the class keeps 200)
    goal_env = task.make_goal_env()
    config = SACHERConfig(hidden=(32, 32), buffer_size=400, seed=3)
    model = SAC("MultiInputPolicy", goal_env, buffer_size=config.buffer_size,
                replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
                policy_kwargs={"net_arch": list(config.hidden)}, seed=config.seed,
                device="cpu")
    model.save(tmp_path / "model.zip")
    save_sac_her(tmp_path / "actor.pt", model, config, task.name)
    env = Recording(goal_env.env)  # the flat-observation env inside the goal wrapper
    low, high = box_bounds(env)
    try:
        zipped = nominal_factory(task, tmp_path / "model.zip")
        assert zipped.source["format"] == SB3_FORMAT and zipped.source["algorithm"] == "SAC"
        runs = []
        for nominal in (zipped(env), load_nominal(task, tmp_path / "actor.pt", env)):
            env.observations, env.actions = [], []
            policy = GuardedPolicy(task, env, nominal, _panda_guard(task, low, high))
            traces: list[list[dict[str, Any]]] = []
            for seed in (11, 12):
                traces.append([])
                run_episode(task, env, policy, seed, traces[-1])
            runs.append((np.array(env.observations), np.array(env.actions), traces))
        (obs_a, act_a, tr_a), (obs_b, act_b, tr_b) = runs
        assert act_a.shape == (50, 3)
        np.testing.assert_array_equal(act_a, act_b)
        np.testing.assert_array_equal(obs_a, obs_b)
        assert tr_a == tr_b
        tiers = {step["tier"] for trace in tr_a for step in trace[:-1]}
        assert int(Tier.SOFT) in tiers, tiers  # the guard corrected: its actions were compared
        # batching (one forward; a batched matmul may round the last bit) and the raw model
        nominal = zipped(env)
        rows = list(obs_a[:5])
        np.testing.assert_allclose(nominal.batch(rows), np.stack([nominal(o) for o in rows]),
                                   rtol=1e-5, atol=1e-8)
        np.testing.assert_array_equal(
            nominal(obs_a[0]), model.predict(task.goal_dict(obs_a[0]), deterministic=True)[0])
        with pytest.raises(TypeError, match="sb3_nominal"):
            propose(model, obs_a[0])  # a dict model asked with a flat observation
    finally:
        goal_env.close()


def _pointmaze_sac(path: Path) -> Any:
    """An untrained SB3 SAC on PointMaze's own dict observations, saved at ``path``."""
    from stable_baselines3 import SAC

    task = make_task("pointmaze-medium")
    env = task.make_env()
    try:
        model = SAC("MultiInputPolicy", env, buffer_size=10, seed=0, device="cpu",
                    policy_kwargs={"net_arch": [16, 16]})
        model.save(path)
    finally:
        env.close()
    return model


def test_evaluate_with_nominal_zip_uses_it_for_every_row(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """``EvaluateStage.nominal`` (``--nominal``): the nominal row and the guard row run the
    zip's model (the nominal row's episode equals one rolled out here with it), the results
    file is named after it and records which nominal it was."""
    from guardrl.evaluation.rollout import GuardedPolicy, run_episode
    from guardrl.nominal.load import SB3Nominal

    zip_path = tmp_path / "sac_untrained.zip"
    model = _pointmaze_sac(zip_path)
    built: dict[str, Any] = {}
    real = pipeline.method_policy

    def spy(task: Any, env: Any, method: str, *args: Any, **kwargs: Any) -> Any:
        built[method] = real(task, env, method, *args, **kwargs)
        return built[method]

    monkeypatch.setattr(pipeline, "method_policy", spy)
    stage = EvaluateStage(task="pointmaze-medium", run_dir=ROOT, training_seeds=(0,),
                          episodes=1, methods=("nominal", "soft_only"), results_dir=tmp_path,
                          nominal=zip_path, progress=False)
    summary = pipeline.run_evaluate(stage)
    assert isinstance(built["nominal"], SB3Nominal)
    assert isinstance(built["soft_only"], GuardedPolicy)
    assert isinstance(built["soft_only"].nominal, SB3Nominal)
    assert {built["nominal"].source, built["soft_only"].nominal.source} == {str(zip_path)}
    assert Path(summary["results"]).name == "guardrail_sac_untrained.json"
    result = json.loads(Path(summary["results"]).read_text())
    assert result["nominal"]["path"] == str(zip_path)
    assert result["nominal"]["format"] == "stable_baselines3"
    assert result["nominal"]["algorithm"] == "SAC" and len(result["nominal"]["sha256"]) == 64
    task = make_task("pointmaze-medium")
    env = task.make_env()
    try:
        seed = result["seeds"][0]
        nominal = load_nominal(task, zip_path, env)
        obs, _ = task.reset(env, seed)
        np.testing.assert_array_equal(propose(nominal, obs),
                                      model.predict(obs, deterministic=True)[0])
        direct = dataclasses.asdict(run_episode(task, env, nominal, seed))
        assert result["per_episode"]["nominal"][0][0] == direct
    finally:
        env.close()


def test_bad_nominal_paths_and_configs_raise_clear_errors(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str],
                                                          ) -> None:
    from guardrl.cli import main

    task = make_task("pointmaze-medium")
    missing = tmp_path / "missing.zip"
    with pytest.raises(ArtifactError, match="missing.zip"):
        nominal_factory(task, missing)
    with pytest.raises(ArtifactError, match="actor.pt"):
        nominal_factory(task, tmp_path / "actor.pt")
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ArtifactError, match="junk.zip"):
        load_sb3_model(tmp_path / "junk.zip")
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as archive:
        archive.writestr("readme.txt", "a zip, not an SB3 model")
    with pytest.raises(ArtifactError, match="other.zip"):
        sb3_algorithm(tmp_path / "other.zip")
    with pytest.raises(ArtifactError, match="other.zip"):
        load_sb3_model(tmp_path / "other.zip", algo="SAC")  # the algorithm given: SB3 fails
    with pytest.raises(ConfigError, match="DQN"):
        load_sb3_model(tmp_path / "other.zip", algo="DQN")
    with pytest.raises(ConfigError, match="nominal_algo"):
        EvaluateStage(task="pointmaze-medium", run_dir=ROOT, nominal_algo="SAC")
    with pytest.raises(ArtifactError, match="missing.zip"):
        pipeline.run_evaluate(EvaluateStage(task="pointmaze-medium", run_dir=ROOT,
                                            nominal=missing, results_dir=tmp_path,
                                            progress=False))
    code = main(["evaluate", "pointmaze-medium", "--nominal", str(missing),
                 "--results-dir", str(tmp_path), "--episodes", "1"])
    assert code == 1 and str(missing) in capsys.readouterr().err
    assert not any(tmp_path.glob("pointmaze-medium/*.json"))


def test_dict_model_on_flat_observations_needs_binding() -> None:
    """``propose`` asks an SB3 model with the observation as it is; a dictionary model given a
    flat observation gets a TypeError that says how to bind it, not SB3's IndexError."""

    class DictModel:
        observation_space = gym.spaces.Dict({"observation": gym.spaces.Box(-1, 1, (2,))})

        def predict(self, obs: Any, deterministic: bool = False) -> tuple[np.ndarray, None]:
            return np.asarray(obs["observation"]) * 0.5, None

    assert np.allclose(propose(DictModel(), {"observation": np.ones(2)}), 0.5)
    with pytest.raises(TypeError, match="sb3_nominal"):
        propose(DictModel(), np.ones(2))
