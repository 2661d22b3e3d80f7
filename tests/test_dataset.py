"""Tests for guardrl.data.dataset: Minari round trip, flat transitions, atomic saves."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import gymnasium_robotics
import minari
import numpy as np
import pytest

from guardrl.data import dataset as ds
from guardrl.data.dataset import EpisodeRecord, OfflineDataset, load_dataset, load_episodes
from guardrl.errors import ArtifactError, InvalidInputError

gym.register_envs(gymnasium_robotics)

ENV_ID = "PointMaze_MediumDense-v3"
ENV_KWARGS = {"continuing_task": False}
F = 6


@pytest.fixture(scope="module")
def spaces() -> tuple[gym.Space[Any], gym.Space[Any]]:
    env = gym.make(ENV_ID, **ENV_KWARGS)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def make_episode(
    rng: np.random.Generator, steps: int, behaviour: str, terminated: bool
) -> EpisodeRecord:
    n = steps + 1
    terminations = np.zeros(steps, dtype=bool)
    truncations = np.zeros(steps, dtype=bool)
    if terminated:
        terminations[-1] = True
    else:
        truncations[-1] = True
    hard = (rng.random(n) < 0.3).astype(np.float32)
    return EpisodeRecord(
        observations={
            "observation": rng.normal(size=(n, 4)),
            "achieved_goal": rng.normal(size=(n, 2)),
            "desired_goal": rng.normal(size=(n, 2)),
        },
        actions=rng.uniform(-1, 1, size=(steps, 2)).astype(np.float32),
        rewards=rng.normal(size=steps),
        terminations=terminations,
        truncations=truncations,
        safety={
            "features": rng.normal(size=(n, F)).astype(np.float32),
            "clearance": rng.random(n),
            "away": rng.normal(size=(n, 2)),
            "velocity": rng.normal(size=(n, 2)).astype(np.float32),
            "approach_speed": rng.normal(size=n),
            "goal_distance": rng.random(n),
            "hard": hard,
            "soft": rng.random(n).astype(np.float32),
            "potential": rng.normal(size=n),
            "risk": rng.random(n),
            "cell": rng.integers(0, 8, size=(n, 2)),
        },
        behaviour=behaviour,
    )


@pytest.fixture()
def episodes() -> list[EpisodeRecord]:
    rng = np.random.default_rng(0)
    return [
        make_episode(rng, 7, "nominal", terminated=True),
        make_episode(rng, 12, "random", terminated=False),
        make_episode(rng, 5, "nominal", terminated=False),
    ]


def save(path: Path, episodes: list[EpisodeRecord], spaces: Any, **meta: Any) -> Path:
    obs_space, act_space = spaces
    return ds.save_dataset(
        path,
        episodes,
        env_id=ENV_ID,
        env_kwargs=ENV_KWARGS,
        observation_space=obs_space,
        action_space=act_space,
        metadata={"labels": {"margin": 0.2}, "scale": [1.0, 2.0], **meta},
    )


def assert_same(a: np.ndarray, b: np.ndarray, name: str) -> None:
    assert a.dtype == b.dtype, name
    assert a.shape == b.shape, name
    assert np.array_equal(a, b), name


def assert_episodes_equal(got: list[EpisodeRecord], want: list[EpisodeRecord]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.behaviour == w.behaviour
        assert isinstance(g.observations, dict) and isinstance(w.observations, dict)
        assert list(g.observations) == list(w.observations)
        for key in w.observations:
            assert_same(g.observations[key], w.observations[key], key)
        for name in ("actions", "rewards", "terminations", "truncations"):
            assert_same(getattr(g, name), getattr(w, name), name)
        assert list(g.safety) == list(w.safety)
        for key in w.safety:
            assert_same(g.safety[key], w.safety[key], key)


def test_round_trip_is_bitwise(tmp_path: Path, episodes: list[EpisodeRecord], spaces: Any) -> None:
    path = save(tmp_path / "pm", episodes, spaces)
    got, record = load_episodes(path)
    assert_episodes_equal(got, episodes)
    assert record["env_id"] == ENV_ID
    assert record["env_kwargs"] == ENV_KWARGS
    assert record["behaviours"] == ["nominal", "random"]
    assert record["metadata"] == {"labels": {"margin": 0.2}, "scale": [1.0, 2.0]}
    assert record["n_transitions"] == 24
    on_disk = json.loads((path / ds.GUARDRL_FILE).read_text())
    assert on_disk["dataset_id"] == "guardrl/pm-v0"


def test_minari_sees_episodes_and_safety_infos(
    tmp_path: Path, episodes: list[EpisodeRecord], spaces: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = save(tmp_path / "pm", episodes, spaces)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(ds.minari_root(path)))
    data = minari.load_dataset("guardrl/pm-v0")
    assert data.total_episodes == 3
    assert data.total_steps == 24
    assert data.env_spec is not None and data.env_spec.id == ENV_ID
    assert data.env_spec.kwargs["continuing_task"] is False
    for ep, want in zip(data.iterate_episodes(), episodes, strict=True):
        assert len(ep) == len(want)
        assert np.array_equal(ep.observations["observation"], want.observations["observation"])
        assert set(ep.infos["safety"]) == set(want.safety)
        assert ep.infos["safety"]["clearance"].shape == (len(want) + 1,)
        assert np.array_equal(ep.infos["safety"]["features"], want.safety["features"])
        assert ep.infos["behaviour"].shape == (len(want) + 1,)
    meta = list(data.storage.get_episode_metadata(range(3)))
    assert [m["behaviour"] for m in meta] == ["nominal", "random", "nominal"]
    assert "guardrl/pm-v0" in minari.list_local_datasets()


def test_offline_dataset_shapes_and_alignment(
    tmp_path: Path, episodes: list[EpisodeRecord], spaces: Any
) -> None:
    data = load_dataset(save(tmp_path / "pm", episodes, spaces))
    n = sum(len(e) for e in episodes)
    assert len(data) == n
    assert data.features.shape == (n, F) and data.next_features.shape == (n, F)
    assert data.actions.shape == (n, 2) and data.actions.dtype == np.float32
    for arr in (data.hard, data.soft, data.terminal, data.episode, data.step, data.behaviour):
        assert arr.shape == (n,)
    assert data.terminal.dtype == np.float32
    assert data.behaviour_names == ["nominal", "random"]
    assert set(data.safety) == {
        "clearance", "away", "velocity", "approach_speed", "goal_distance",
        "potential", "risk", "cell",
    }  # fmt: skip
    assert data.safety["away"].shape == (n, 2)
    start = 0
    for index, ep in enumerate(episodes):
        rows = slice(start, start + len(ep))
        feats = ep.safety["features"]
        assert np.array_equal(data.features[rows], feats[:-1])
        assert np.array_equal(data.next_features[rows], feats[1:])
        assert np.array_equal(data.hard[rows], ep.safety["hard"][:-1])
        assert np.array_equal(data.soft[rows], ep.safety["soft"][:-1])
        assert np.array_equal(data.safety["clearance"][rows], ep.safety["clearance"][:-1])
        assert np.array_equal(data.step[rows], np.arange(len(ep)))
        assert np.all(data.episode[rows] == index)
        assert np.all(data.behaviour[rows] == data.behaviour_names.index(ep.behaviour))
        start += len(ep)
    # only the terminated episode (0) ends with a terminal transition; truncations are not
    assert data.terminal.sum() == 1.0
    assert data.terminal[len(episodes[0]) - 1] == 1.0
    critic = data.critic_arrays()
    assert set(critic) == {"features", "actions", "next_features", "hard", "soft", "terminal"}
    assert all(v.dtype == np.float32 and v.shape[0] == n for v in critic.values())


def test_composition(episodes: list[EpisodeRecord]) -> None:
    data = OfflineDataset.from_episodes(episodes)
    comp = data.composition()
    per = comp["behaviours"]
    assert set(per) == {"nominal", "random"}
    assert sum(b["transition_share"] for b in per.values()) == pytest.approx(1.0)
    assert sum(b["episode_share"] for b in per.values()) == pytest.approx(1.0)
    assert per["nominal"]["transitions"] == 12 and per["nominal"]["episodes"] == 2
    assert per["random"]["episode_share"] == pytest.approx(1 / 3)
    assert comp["hard_rate"] == pytest.approx(float((data.hard > 0).mean()))
    rand = data.hard[data.behaviour == 1]
    assert per["random"]["hard_rate"] == pytest.approx(float((rand > 0).mean()))


def test_split_by_episode_keeps_episodes_whole(episodes: list[EpisodeRecord]) -> None:
    rng = np.random.default_rng(3)
    more = episodes + [
        make_episode(rng, 4 + i, "random" if i % 2 else "nominal", i == 0) for i in range(7)
    ]
    data = OfflineDataset.from_episodes(more)
    train, test = data.split_by_episode(0.7, np.random.default_rng(1))
    assert len(train) + len(test) == len(data)
    tr, te = set(np.unique(train.episode)), set(np.unique(test.episode))
    assert not tr & te and tr | te == set(range(10))
    assert len(tr) == 7
    for part in (train, test):
        for e in np.unique(part.episode):
            assert (part.episode == e).sum() == len(more[int(e)])
        assert part.behaviour_names == data.behaviour_names
    with pytest.raises(InvalidInputError, match="fraction"):
        data.split_by_episode(1.0, rng)


def test_failed_save_keeps_earlier_dataset(
    tmp_path: Path, episodes: list[EpisodeRecord], spaces: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = save(tmp_path / "pm", episodes, spaces)

    bad = make_episode(np.random.default_rng(9), 4, "random", True)
    bad.safety["clearance"][2] = np.nan
    with pytest.raises(InvalidInputError, match=r"episodes\[1\]\.safety\['clearance'\]"):
        save(path, [episodes[0], bad], spaces)

    from minari.dataset._storages.hdf5_storage import HDF5Storage

    def boom(self: Any, buffers: Any) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(HDF5Storage, "update_episodes", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        save(path, episodes[:1], spaces)
    monkeypatch.undo()

    got, record = load_episodes(path)
    assert_episodes_equal(got, episodes)
    assert record["n_episodes"] == 3
    assert [p.name for p in tmp_path.iterdir()] == ["pm"]  # no temp folders left

    save(path, episodes[1:], spaces)  # a successful save does replace it
    assert len(load_episodes(path)[0]) == 2


def test_missing_and_foreign_paths(
    tmp_path: Path, episodes: list[EpisodeRecord], spaces: Any
) -> None:
    missing = tmp_path / "nope"
    with pytest.raises(ArtifactError, match="guardrl collect") as info:
        load_episodes(missing)
    assert str(missing) in str(info.value)

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hello")
    with pytest.raises(ArtifactError, match="guardrl.json") as info:
        load_dataset(foreign)
    assert str(foreign) in str(info.value)
    with pytest.raises(ArtifactError, match="not a guardrl dataset"):
        save(foreign, episodes, spaces)  # never replaces someone else's folder
    assert (foreign / "notes.txt").read_text() == "hello"

    path = save(tmp_path / "pm", episodes, spaces)
    import shutil

    shutil.rmtree(ds.minari_root(path))
    with pytest.raises(ArtifactError, match="missing the Minari data") as info:
        load_episodes(path)
    assert str(path) in str(info.value)


def test_validate_names_the_field(episodes: list[EpisodeRecord]) -> None:
    ep = episodes[0]
    ep.validate()
    ep.rewards = ep.rewards[:-1]
    with pytest.raises(InvalidInputError, match="rewards"):
        ep.validate()
    ep = episodes[1]
    ep.safety["features"] = ep.safety["features"][:-1]
    with pytest.raises(InvalidInputError, match=r"safety\['features'\]"):
        ep.validate()
    ep = episodes[2]
    assert isinstance(ep.observations, dict)
    ep.observations["observation"][0, 0] = np.inf
    with pytest.raises(InvalidInputError, match="observation"):
        ep.validate()


def test_save_checks_spaces(tmp_path: Path, episodes: list[EpisodeRecord], spaces: Any) -> None:
    obs = episodes[0].observations
    assert isinstance(obs, dict)
    del obs["desired_goal"]
    with pytest.raises(InvalidInputError, match="desired_goal"):
        save(tmp_path / "pm", episodes, spaces)
    assert not (tmp_path / "pm").exists()


def test_box_observations_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    act_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    eps = []
    for steps, beh in ((4, "a"), (6, "b")):
        ep = make_episode(rng, steps, beh, False)
        ep.observations = rng.normal(size=(steps + 1, 3)).astype(np.float32)
        eps.append(ep)
    path = ds.save_dataset(
        tmp_path / "box",
        eps,
        env_id="NotRegistered-v0",
        env_kwargs={},
        observation_space=obs_space,
        action_space=act_space,
        metadata={},
    )
    got, record = load_episodes(path)
    assert record["env_spec_stored"] is False
    for g, w in zip(got, eps, strict=True):
        assert isinstance(g.observations, np.ndarray) and isinstance(w.observations, np.ndarray)
        assert_same(g.observations, w.observations, "observations")
