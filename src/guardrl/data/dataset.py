"""Offline safety datasets stored as Minari datasets (thesis Sec. 4.3).

A guardrl dataset records, per episode, the transitions ``(s_t, a_t, s_{t+1})`` of a
behaviour policy together with the safety geometry of every visited state: the feature
vector φ(s), the hard and soft labels and the quantities they were computed from
(clearance, approach speed, …).

On disk a dataset is a folder ``PATH`` that the user names::

    PATH/
      guardrl.json                      guardrl's own record (versions, env, behaviours,
                                        user metadata such as label config and scales)
      minari/                           a Minari datasets root (MINARI_DATASETS_PATH)
        guardrl/namespace_metadata.json
        guardrl/<name>-v0/data/metadata.json
        guardrl/<name>-v0/data/main_data.hdf5

so ``MINARI_DATASETS_PATH=PATH/minari`` followed by
``minari.load_dataset("guardrl/<name>-v0")`` opens it with plain Minari.  Inside each
Minari episode the per-state safety arrays live in ``infos["safety"][key]`` and the
behaviour code in ``infos["behaviour"]``; like the infos a ``minari.DataCollector``
records, they have T+1 rows, one per observation.  The behaviour name is also stored in
the episode metadata (``storage.get_episode_metadata``) under ``"behaviour"``.

Saving goes through :func:`guardrl.io.atomic_dir`, so an interrupted save leaves an
earlier dataset at ``PATH`` intact.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from guardrl._version import __version__
from guardrl.errors import ArtifactError, InvalidInputError
from guardrl.io import atomic_dir, atomic_write_json, check_finite, to_jsonable

__all__ = [
    "DATASET_FORMAT",
    "GUARDRL_FILE",
    "MINARI_DIR",
    "NAMESPACE",
    "EpisodeRecord",
    "OfflineDataset",
    "load_dataset",
    "load_episodes",
    "minari_root",
    "save_dataset",
]

DATASET_FORMAT = "guardrl-offline-dataset"
FORMAT_VERSION = 1
GUARDRL_FILE = "guardrl.json"
MINARI_DIR = "minari"
NAMESPACE = "guardrl"

Observation = np.ndarray | dict[str, np.ndarray]

_KEY_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_CORE_SAFETY = ("features", "hard", "soft")


# --------------------------------------------------------------------------- episodes


def _check_key(where: str, key: object) -> None:
    if not isinstance(key, str) or not _KEY_RE.fullmatch(key):
        raise InvalidInputError(
            f"{where}: keys must be non-empty strings of letters, digits, '_', '-' or '.', "
            f"got {key!r}"
        )


def _check_array(name: str, array: object, rows: int) -> np.ndarray:
    """Check that ``array`` is a numeric or bool ndarray with ``rows`` rows, all finite."""
    if not isinstance(array, np.ndarray):
        raise InvalidInputError(f"{name}: expected a numpy array, got {type(array).__name__}")
    if array.ndim == 0 or array.shape[0] != rows:
        raise InvalidInputError(
            f"{name}: expected {rows} rows (leading dimension), got shape {array.shape}"
        )
    if array.dtype == np.bool_:
        return array
    check_finite(name, array)
    return array


@dataclass
class EpisodeRecord:
    """One episode of ``T`` steps and the safety geometry of its ``T + 1`` states.

    Attributes:
        observations: a dict of arrays (for ``Dict`` observation spaces) or one array
            (for ``Box`` spaces), each with ``T + 1`` rows: ``s_0 … s_T``.
        actions: ``(T, ...)`` actions, usually ``(T, A)`` float32.
        rewards: ``(T,)`` rewards.
        terminations: ``(T,)`` bool, the environment's ``terminated`` flags.
        truncations: ``(T,)`` bool, the environment's ``truncated`` flags.
        safety: per-state arrays with ``T + 1`` rows aligned with ``observations``, e.g.
            ``features (T+1, F)``, ``hard``, ``soft``, ``clearance``; any names, any
            trailing shape, numeric or bool dtype.
        behaviour: name of the behaviour policy that produced the episode.
    """

    observations: Observation
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    safety: dict[str, np.ndarray] = field(default_factory=dict)
    behaviour: str = "unknown"

    def __len__(self) -> int:
        """Number of steps ``T``."""
        return int(np.shape(self.actions)[0]) if np.ndim(self.actions) else 0

    def validate(self) -> None:
        """Raise :class:`InvalidInputError` naming the field that is inconsistent.

        Checks: at least one step; ``actions``, ``rewards``, ``terminations`` and
        ``truncations`` have ``T`` rows; every observation and safety array has ``T + 1``
        rows; values are finite; the flags are bool and set only on the last step.
        """
        if not isinstance(self.actions, np.ndarray) or self.actions.ndim == 0:
            raise InvalidInputError(
                f"actions: expected a numpy array of shape (T, ...), got {self.actions!r:.80}"
            )
        steps = self.actions.shape[0]
        if steps < 1:
            raise InvalidInputError("actions: expected at least one step, got 0 rows")
        _check_array("actions", self.actions, steps)
        rewards = _check_array("rewards", self.rewards, steps)
        if rewards.ndim != 1:
            raise InvalidInputError(f"rewards: expected shape ({steps},), got {rewards.shape}")
        for name in ("terminations", "truncations"):
            flags = _check_array(name, getattr(self, name), steps)
            if flags.dtype != np.bool_ or flags.ndim != 1:
                raise InvalidInputError(
                    f"{name}: expected a bool array of shape ({steps},), "
                    f"got {flags.dtype} of shape {flags.shape}"
                )
            if flags[:-1].any():
                first = int(np.flatnonzero(flags[:-1])[0])
                raise InvalidInputError(
                    f"{name}: only the last step may be flagged, got a flag at step {first} "
                    f"of {steps}"
                )
        if isinstance(self.observations, dict):
            if not self.observations:
                raise InvalidInputError("observations: expected at least one key, got {}")
            for key, value in self.observations.items():
                _check_key("observations", key)
                _check_array(f"observations[{key!r}]", value, steps + 1)
        else:
            _check_array("observations", self.observations, steps + 1)
        if not isinstance(self.safety, dict):
            raise InvalidInputError(
                f"safety: expected a dict of arrays, got {type(self.safety).__name__}"
            )
        for key, value in self.safety.items():
            _check_key("safety", key)
            _check_array(f"safety[{key!r}]", value, steps + 1)
        if not isinstance(self.behaviour, str) or not self.behaviour:
            raise InvalidInputError(
                f"behaviour: expected a non-empty string, got {self.behaviour!r}"
            )


def _layout(record: EpisodeRecord) -> dict[str, Any]:
    """Keys, trailing shapes and dtypes of an episode, for cross-episode consistency."""

    def describe(arr: np.ndarray) -> list[Any]:
        return [list(arr.shape[1:]), arr.dtype.str]

    obs: Any
    if isinstance(record.observations, dict):
        obs = {k: describe(v) for k, v in record.observations.items()}
    else:
        obs = describe(record.observations)
    return {
        "observations": obs,
        "actions": describe(record.actions),
        "rewards": describe(record.rewards),
        "safety": {k: describe(v) for k, v in record.safety.items()},
    }


def _check_spaces(
    record: EpisodeRecord, observation_space: gym.Space[Any], action_space: gym.Space[Any]
) -> None:
    """Check that the episode's arrays fit the spaces Minari will decode them with."""
    if isinstance(observation_space, gym.spaces.Dict):
        if not isinstance(record.observations, dict):
            raise InvalidInputError(
                "observations: the observation space is a Dict, expected a dict of arrays, "
                f"got {type(record.observations).__name__}"
            )
        expected = set(observation_space.spaces)
        if set(record.observations) != expected:
            raise InvalidInputError(
                f"observations: expected keys {sorted(expected)} of the observation space, "
                f"got {sorted(record.observations)}"
            )
        for key, sub in observation_space.spaces.items():
            shape = record.observations[key].shape[1:]
            if sub.shape is not None and shape != tuple(sub.shape):
                raise InvalidInputError(
                    f"observations[{key!r}]: expected per-step shape {sub.shape}, got {shape}"
                )
    elif isinstance(observation_space, gym.spaces.Tuple):
        raise InvalidInputError("observation_space: Tuple spaces are not supported")
    else:
        if isinstance(record.observations, dict):
            raise InvalidInputError(
                f"observations: the observation space is {type(observation_space).__name__}, "
                "expected one array, got a dict"
            )
        shape = record.observations.shape[1:]
        if observation_space.shape is not None and shape != tuple(observation_space.shape):
            raise InvalidInputError(
                f"observations: expected per-step shape {observation_space.shape}, got {shape}"
            )
    if isinstance(action_space, gym.spaces.Dict | gym.spaces.Tuple):
        raise InvalidInputError("action_space: Dict and Tuple action spaces are not supported")
    shape = record.actions.shape[1:]
    if action_space.shape is not None and shape != tuple(action_space.shape):
        raise InvalidInputError(
            f"actions: expected per-step shape {action_space.shape}, got {shape}"
        )


# --------------------------------------------------------------------------- minari glue


@contextlib.contextmanager
def _datasets_path(root: Path) -> Iterator[None]:
    """Point ``MINARI_DATASETS_PATH`` at ``root`` for the duration, then restore it."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _dataset_id(path: Path) -> str:
    """``guardrl/<name>-v0`` with ``name`` taken from the folder name."""
    name = re.sub(r"[^-\w]+", "-", path.name).strip("-_") or "dataset"
    return f"{NAMESPACE}/{name}-v0"


def minari_root(path: Path) -> Path:
    """The Minari datasets root inside a guardrl dataset folder (``MINARI_DATASETS_PATH``)."""
    return Path(path) / MINARI_DIR


def _env_spec(env_id: str, env_kwargs: Mapping[str, Any]) -> Any:
    """The registered spec of ``env_id`` with ``env_kwargs`` merged in, without an env.

    Returns ``None`` when ``env_id`` is not registered or its kwargs are not JSON
    serialisable; the dataset is still complete, only ``recover_environment`` is lost.
    """
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        try:
            import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
            spec = gym.spec(env_id)
        except (ImportError, gym.error.Error):
            return None
    spec = dataclasses.replace(spec, kwargs={**spec.kwargs, **dict(env_kwargs)})
    try:
        spec.to_json()
    except (TypeError, ValueError):
        return None
    return spec


def _write_minari(
    root: Path,
    dataset_id: str,
    episodes: Sequence[EpisodeRecord],
    behaviours: list[str],
    *,
    env_spec: Any,
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    description: str,
) -> None:
    from minari import __version__ as minari_version
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage
    from minari.namespace import create_namespace, list_local_namespaces
    from minari.storage.datasets_root_dir import get_dataset_path

    buffers = []
    for index, record in enumerate(episodes):
        observations: Any = (
            dict(record.observations)
            if isinstance(record.observations, dict)
            else record.observations
        )
        code = np.full(len(record) + 1, behaviours.index(record.behaviour), dtype=np.int64)
        buffers.append(
            EpisodeBuffer(
                id=index,
                observations=observations,
                actions=record.actions,
                rewards=record.rewards,
                terminations=record.terminations,
                truncations=record.truncations,
                infos={"safety": dict(record.safety), "behaviour": code},
            )
        )
    root.mkdir(parents=True, exist_ok=True)
    with _datasets_path(root), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        if NAMESPACE not in list_local_namespaces():
            create_namespace(NAMESPACE, description="Offline safety datasets written by guardrl")
        data_path = Path(get_dataset_path(dataset_id)) / "data"
        data_path.mkdir(parents=True)
        storage = MinariStorage.new(
            data_path,
            observation_space=observation_space,
            action_space=action_space,
            env_spec=env_spec,
            data_format="hdf5",
            jpeg_encoding=False,
        )
        storage.update_metadata(
            {
                "dataset_id": dataset_id,
                "algorithm_name": "guardrl collect",
                "description": description,
                "minari_version": minari_version,
            }
        )
        storage.update_episodes(buffers)
        storage.update_episode_metadata([{"behaviour": r.behaviour} for r in episodes])


# --------------------------------------------------------------------------- save / load


def save_dataset(
    path: Path,
    episodes: Sequence[EpisodeRecord],
    *,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    metadata: Mapping[str, Any],
) -> Path:
    """Write ``episodes`` as a Minari dataset in the folder ``path`` and return ``path``.

    Every episode is validated first; the folder is built in a temporary sibling and moved
    onto ``path`` only once complete, replacing an earlier guardrl dataset there.  A
    non-empty folder that is not a guardrl dataset is never replaced.

    Args:
        path: the dataset folder to create or replace.
        episodes: the episodes, in order; all must share keys, shapes and dtypes.
        env_id: Gymnasium id of the environment (stored as the Minari ``env_spec``).
        env_kwargs: keyword arguments the environment was made with.
        observation_space: observation space Minari decodes observations with.
        action_space: action space of the environment.
        metadata: JSON-able user metadata (label config, normalisation scale, …),
            stored under ``"metadata"`` in ``guardrl.json``.

    Raises:
        InvalidInputError: an episode is inconsistent or does not fit the spaces.
        ArtifactError: ``path`` holds something that is not a guardrl dataset.
    """
    path = Path(path).absolute()  # Minari joins relative paths twice
    if not episodes:
        raise InvalidInputError("episodes: expected at least one episode, got 0")
    layout: dict[str, Any] | None = None
    behaviours: list[str] = []
    for index, record in enumerate(episodes):
        if not isinstance(record, EpisodeRecord):
            raise InvalidInputError(
                f"episodes[{index}]: expected an EpisodeRecord, got {type(record).__name__}"
            )
        try:
            record.validate()
            _check_spaces(record, observation_space, action_space)
        except InvalidInputError as exc:
            raise InvalidInputError(f"episodes[{index}].{exc}") from exc
        this = _layout(record)
        if layout is None:
            layout = this
        elif this != layout:
            diff = sorted(k for k in layout if layout[k] != this[k])
            raise InvalidInputError(
                f"episodes[{index}]: keys, trailing shapes or dtypes of {diff} differ from "
                f"episode 0: expected {[layout[k] for k in diff]}, got {[this[k] for k in diff]}"
            )
        if record.behaviour not in behaviours:
            behaviours.append(record.behaviour)
    assert layout is not None
    if path.exists() and not (path / GUARDRL_FILE).is_file():
        if not path.is_dir() or any(path.iterdir()):
            raise ArtifactError(
                f"{path} exists and is not a guardrl dataset (no {GUARDRL_FILE}); "
                "refusing to replace it"
            )

    from minari import __version__ as minari_version

    dataset_id = _dataset_id(path)
    env_spec = _env_spec(env_id, env_kwargs)
    steps = [len(r) for r in episodes]
    record_json: dict[str, Any] = {
        "format": DATASET_FORMAT,
        "format_version": FORMAT_VERSION,
        "guardrl_version": __version__,
        "minari_version": minari_version,
        "minari_root": MINARI_DIR,
        "dataset_id": dataset_id,
        "env_id": env_id,
        "env_kwargs": dict(env_kwargs),
        "env_spec_stored": env_spec is not None,
        "behaviours": behaviours,
        "n_episodes": len(episodes),
        "n_transitions": int(sum(steps)),
        "observation_keys": (
            list(layout["observations"]) if isinstance(layout["observations"], dict) else None
        ),
        "safety_keys": list(layout["safety"]),
        "layout": layout,
        "metadata": dict(metadata),
    }
    description = (
        f"guardrl offline safety dataset for {env_id}: {len(episodes)} episodes, "
        f"{sum(steps)} transitions, behaviours {behaviours}"
    )
    with atomic_dir(path) as tmp:
        _write_minari(
            minari_root(tmp),
            dataset_id,
            episodes,
            behaviours,
            env_spec=env_spec,
            observation_space=observation_space,
            action_space=action_space,
            description=description,
        )
        atomic_write_json(tmp / GUARDRL_FILE, to_jsonable(record_json))
    return path


def _read_record(path: Path) -> dict[str, Any]:
    path = Path(path).absolute()
    if not path.exists():
        raise ArtifactError(f"no dataset at {path}; run `guardrl collect TASK` first")
    if not path.is_dir():
        raise ArtifactError(f"{path} is not a guardrl dataset: expected a folder, got a file")
    record_file = path / GUARDRL_FILE
    if not record_file.is_file():
        raise ArtifactError(f"{path} is not a guardrl dataset: missing {GUARDRL_FILE}")
    try:
        record = json.loads(record_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{record_file} is unreadable or truncated: {exc}") from exc
    if not isinstance(record, dict) or record.get("format") != DATASET_FORMAT:
        raise ArtifactError(
            f"{path} is not a guardrl dataset: {GUARDRL_FILE} has no 'format': {DATASET_FORMAT!r}"
        )
    missing = [k for k in ("dataset_id", "behaviours", "n_episodes") if k not in record]
    if missing:
        raise ArtifactError(f"{record_file} is missing the keys {missing}")
    if int(record.get("format_version", 0)) > FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: dataset format version {record['format_version']} is newer than this "
            f"guardrl supports ({FORMAT_VERSION}); upgrade guardrl"
        )
    return record


def _ordered(values: Mapping[str, np.ndarray], order: Sequence[str] | None) -> dict[str, Any]:
    keys = [k for k in (order or []) if k in values]
    keys += [k for k in values if k not in keys]
    return {k: values[k] for k in keys}


def load_episodes(path: Path) -> tuple[list[EpisodeRecord], dict[str, Any]]:
    """Read a dataset written by :func:`save_dataset` back through Minari.

    Returns the episodes (arrays bitwise identical to what was saved) and the contents of
    ``guardrl.json``; the user metadata given to :func:`save_dataset` is under
    ``"metadata"``, the behaviour names under ``"behaviours"``.

    Raises:
        ArtifactError: ``path`` is missing, is not a guardrl dataset, or is damaged.
    """
    from minari import MinariDataset

    path = Path(path).absolute()
    record = _read_record(path)
    data_path = minari_root(path) / str(record["dataset_id"]) / "data"
    if not (data_path / "metadata.json").is_file():
        raise ArtifactError(
            f"{path} is not a complete guardrl dataset: missing the Minari data at {data_path}"
        )
    behaviours = [str(b) for b in record["behaviours"]]
    try:
        dataset = MinariDataset(data_path)
        raw = list(dataset.iterate_episodes())
        episode_meta = list(dataset.storage.get_episode_metadata(range(len(raw))))
    except (OSError, ValueError, KeyError, AssertionError) as exc:
        raise ArtifactError(f"{path}: Minari could not read {data_path}: {exc}") from exc
    if len(raw) != int(record["n_episodes"]):
        raise ArtifactError(
            f"{path}: expected {record['n_episodes']} episodes from {GUARDRL_FILE}, "
            f"Minari holds {len(raw)}"
        )
    episodes = []
    for index, (ep, meta) in enumerate(zip(raw, episode_meta, strict=True)):
        infos = ep.infos or {}
        if "safety" not in infos or "behaviour" not in infos:
            raise ArtifactError(
                f"{path}: Minari episode {index} has no 'safety'/'behaviour' infos; "
                "not written by guardrl"
            )
        codes = np.asarray(infos["behaviour"])
        name = str(meta.get("behaviour", ""))
        if codes.size == 0 or not 0 <= int(codes[0]) < len(behaviours):
            raise ArtifactError(f"{path}: episode {index} has an invalid behaviour code")
        if name and name != behaviours[int(codes[0])]:
            raise ArtifactError(
                f"{path}: episode {index} behaviour {name!r} disagrees with its code "
                f"{int(codes[0])} ({behaviours[int(codes[0])]!r})"
            )
        observations: Observation = ep.observations
        if isinstance(observations, dict):
            observations = _ordered(observations, record.get("observation_keys"))
        episode = EpisodeRecord(
            observations=observations,
            actions=np.asarray(ep.actions),
            rewards=np.asarray(ep.rewards),
            terminations=np.asarray(ep.terminations),
            truncations=np.asarray(ep.truncations),
            safety=_ordered(dict(infos["safety"]), record.get("safety_keys")),
            behaviour=behaviours[int(codes[0])],
        )
        try:
            episode.validate()
        except InvalidInputError as exc:
            raise ArtifactError(f"{path}: episode {index} is damaged: {exc}") from exc
        episodes.append(episode)
    return episodes, record


# --------------------------------------------------------------------------- flat view


@dataclass
class OfflineDataset:
    """Flat transition arrays ``t = 0 … T-1`` of every episode, for critic training.

    ``features``, ``hard``, ``soft`` and ``safety`` are taken at ``s_t``;
    ``next_features`` is φ(s_{t+1}); ``terminal`` is the termination flag of the
    transition (a truncation is not terminal); ``episode`` and ``step`` locate each row
    and ``behaviour`` indexes ``behaviour_names``.
    """

    features: np.ndarray
    actions: np.ndarray
    next_features: np.ndarray
    hard: np.ndarray
    soft: np.ndarray
    terminal: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    behaviour: np.ndarray
    behaviour_names: list[str]
    safety: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[EpisodeRecord], behaviour_names: Sequence[str] | None = None
    ) -> OfflineDataset:
        """Flatten ``episodes``; their safety dicts must hold ``features``, ``hard``, ``soft``.

        ``behaviour_names`` fixes the code order (default: order of first appearance).
        """
        if not episodes:
            raise InvalidInputError("episodes: expected at least one episode, got 0")
        names = list(behaviour_names) if behaviour_names is not None else []
        keys: list[str] | None = None
        parts: dict[str, list[np.ndarray]] = {}
        for index, record in enumerate(episodes):
            try:
                record.validate()
            except InvalidInputError as exc:
                raise InvalidInputError(f"episodes[{index}].{exc}") from exc
            missing = [k for k in _CORE_SAFETY if k not in record.safety]
            if missing:
                raise InvalidInputError(
                    f"episodes[{index}].safety: expected keys {list(_CORE_SAFETY)}, "
                    f"missing {missing}"
                )
            if keys is None:
                keys = list(record.safety)
            elif set(record.safety) != set(keys):
                raise InvalidInputError(
                    f"episodes[{index}].safety: expected keys {sorted(keys)}, "
                    f"got {sorted(record.safety)}"
                )
            feats = record.safety["features"]
            if feats.ndim != 2:
                raise InvalidInputError(
                    f"episodes[{index}].safety['features']: expected shape (T+1, F), "
                    f"got {feats.shape}"
                )
            for name in ("hard", "soft"):
                if record.safety[name].ndim != 1:
                    raise InvalidInputError(
                        f"episodes[{index}].safety[{name!r}]: expected shape (T+1,), "
                        f"got {record.safety[name].shape}"
                    )
            if record.behaviour not in names:
                if behaviour_names is not None:
                    raise InvalidInputError(
                        f"episodes[{index}].behaviour: expected one of {names}, "
                        f"got {record.behaviour!r}"
                    )
                names.append(record.behaviour)
            steps = len(record)
            columns = {
                "features": feats[:-1],
                "next_features": feats[1:],
                "actions": record.actions,
                "hard": record.safety["hard"][:-1],
                "soft": record.safety["soft"][:-1],
                "terminal": record.terminations.astype(np.float32),
                "episode": np.full(steps, index, dtype=np.int64),
                "step": np.arange(steps, dtype=np.int64),
                "behaviour": np.full(steps, names.index(record.behaviour), dtype=np.int64),
            }
            for key in keys:
                if key not in _CORE_SAFETY:
                    columns[f"safety.{key}"] = record.safety[key][:-1]
            for key, value in columns.items():
                parts.setdefault(key, []).append(value)
        try:
            flat = {key: np.concatenate(values, axis=0) for key, values in parts.items()}
        except ValueError as exc:
            raise InvalidInputError(
                f"episodes: trailing shapes differ between episodes: {exc}"
            ) from exc
        safety = {k[len("safety.") :]: v for k, v in flat.items() if k.startswith("safety.")}
        return cls(
            features=flat["features"],
            actions=flat["actions"],
            next_features=flat["next_features"],
            hard=flat["hard"],
            soft=flat["soft"],
            terminal=flat["terminal"],
            episode=flat["episode"],
            step=flat["step"],
            behaviour=flat["behaviour"],
            behaviour_names=names,
            safety=safety,
        )

    def __len__(self) -> int:
        """Number of transitions ``N``."""
        return int(self.features.shape[0])

    @property
    def n_episodes(self) -> int:
        """Number of distinct episodes present."""
        return int(np.unique(self.episode).size)

    def subset(self, mask: np.ndarray) -> OfflineDataset:
        """The transitions selected by a boolean mask or an index array."""
        return OfflineDataset(
            features=self.features[mask],
            actions=self.actions[mask],
            next_features=self.next_features[mask],
            hard=self.hard[mask],
            soft=self.soft[mask],
            terminal=self.terminal[mask],
            episode=self.episode[mask],
            step=self.step[mask],
            behaviour=self.behaviour[mask],
            behaviour_names=list(self.behaviour_names),
            safety={k: v[mask] for k, v in self.safety.items()},
        )

    def split_by_episode(
        self, fraction: float, rng: np.random.Generator
    ) -> tuple[OfflineDataset, OfflineDataset]:
        """Split into ``(train, test)`` with ``fraction`` of the episodes in ``train``.

        Whole episodes go to one side; with two or more episodes each side gets at least
        one.  Episode indices keep their original values.
        """
        if not 0.0 < float(fraction) < 1.0:
            raise InvalidInputError(f"fraction: expected a value in (0, 1), got {fraction}")
        ids = np.unique(self.episode)
        if ids.size < 2:
            raise InvalidInputError(
                f"split_by_episode: expected at least 2 episodes, got {ids.size}"
            )
        n_train = int(np.clip(round(float(fraction) * ids.size), 1, ids.size - 1))
        train_ids = rng.permutation(ids)[:n_train]
        in_train = np.isin(self.episode, train_ids)
        return self.subset(in_train), self.subset(~in_train)

    def composition(self) -> dict[str, Any]:
        """Share of transitions and episodes per behaviour, and hard-label rates.

        The hard-label rate is the fraction of transitions whose ``hard`` label is
        positive; it is ``None`` for a behaviour with no transitions.
        """
        n = len(self)
        unsafe = np.asarray(self.hard) > 0
        n_episodes = self.n_episodes
        per: dict[str, dict[str, Any]] = {}
        for code, name in enumerate(self.behaviour_names):
            mask = self.behaviour == code
            count = int(mask.sum())
            episodes = int(np.unique(self.episode[mask]).size)
            per[name] = {
                "transitions": count,
                "episodes": episodes,
                "transition_share": count / n if n else 0.0,
                "episode_share": episodes / n_episodes if n_episodes else 0.0,
                "hard_rate": float(unsafe[mask].mean()) if count else None,
            }
        return {
            "transitions": n,
            "episodes": n_episodes,
            "hard_rate": float(unsafe.mean()) if n else None,
            "behaviours": per,
        }

    def critic_arrays(self) -> dict[str, np.ndarray]:
        """Contiguous float32 arrays for the critic: features, actions, next_features,
        hard, soft, terminal."""
        return {
            name: np.ascontiguousarray(getattr(self, name), dtype=np.float32)
            for name in ("features", "actions", "next_features", "hard", "soft", "terminal")
        }


def load_dataset(path: Path) -> OfflineDataset:
    """Load the dataset at ``path`` as flat transitions (see :func:`load_episodes`)."""
    episodes, record = load_episodes(path)
    return OfflineDataset.from_episodes(episodes, behaviour_names=record["behaviours"])
