"""One way to load a frozen nominal, whatever trained it (see ``docs/nominal.md``).

:func:`nominal_factory` reads a saved nominal and returns a :class:`NominalFactory`
(``env -> policy``, with ``source``: what was loaded, for the results files). The file's
suffix decides how it is read:

* ``.zip``: a Stable-Baselines3 model (:func:`load_sb3_model`; the algorithm is read from
  the zip unless given), bound to the env by :func:`sb3_nominal`;
* anything else: a guardrl nominal checkpoint, dispatched on its ``format`` (behaviour
  cloning, :mod:`guardrl.nominal.bc`; SAC + HER, :mod:`guardrl.nominal.sac_her`).

Either way the policy is a ``guardrl.nominal.Policy`` with ``batch`` (the SB3 and SAC+HER
ones) and ``sample`` (the guardrl ones) as the online learner needs. :func:`load_nominal`
is the factory applied to one env: the policy itself. Stable-Baselines3 is imported only
when a zip is loaded.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from guardrl.errors import ArtifactError, ConfigError
from guardrl.nominal import bc, sac_her
from guardrl.nominal.bc import read_nominal_checkpoint
from guardrl.tasks.base import Task

NOMINAL_CHECKPOINT = Path("nominal") / "actor.pt"
"""Where a run folder keeps its frozen nominal, whatever its format."""

SB3_SUFFIX = ".zip"
"""A nominal file with this suffix is a Stable-Baselines3 model (``model.save(path)``)."""

SB3_FORMAT = "stable_baselines3"
"""``NominalFactory.source["format"]`` of a Stable-Baselines3 model."""

SB3_ALGORITHMS = ("SAC", "TD3", "DDPG", "PPO", "A2C")
"""The Stable-Baselines3 algorithms with continuous (Box) actions a zip may hold."""

_PREDICT_ONLY = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0,
                 "clip_range": lambda _: 0.0, "replay_buffer_class": None,
                 "replay_buffer_kwargs": {}, "buffer_size": 1}
"""``custom_objects`` for a model loaded to predict: no schedules to unpickle (they may
not unpickle across Python versions), and a one-slot plain replay buffer instead of the
saved one (SB3 cannot rebuild a ``HerReplayBuffer`` without the training env)."""


@dataclass(frozen=True)
class NominalFactory:
    """``env -> frozen nominal``, with ``source``: the file it came from (``path``,
    ``sha256``), its ``format`` and, for an SB3 model, its ``algorithm``."""

    make: Callable[[Any], Any]
    source: dict[str, Any] = field(default_factory=dict)

    def __call__(self, env: Any) -> Any:
        return self.make(env)


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def nominal_factory(task: Task, checkpoint: Path, algo: str | None = None) -> NominalFactory:
    """The :class:`NominalFactory` of the nominal saved at ``checkpoint``: an SB3 zip
    (``algo``: its algorithm, default read from the zip) or a guardrl checkpoint."""
    checkpoint = Path(checkpoint)
    if checkpoint.suffix == SB3_SUFFIX:
        model = load_sb3_model(checkpoint, algo)
        source: dict[str, Any] = {"path": str(checkpoint), "format": SB3_FORMAT,
                  "algorithm": type(model).__name__, "sha256": _sha256(checkpoint)}
        return NominalFactory(lambda env: sb3_nominal(task, model, env, str(checkpoint)),
                              source)
    if algo is not None:
        raise ConfigError(f"{checkpoint}: an algorithm ({algo!r}) is given only for a "
                          f"Stable-Baselines3 model (a {SB3_SUFFIX} file)")
    payload = read_nominal_checkpoint(checkpoint)
    found = payload.get("format")
    source = {"path": str(checkpoint), "format": str(found), "sha256": _sha256(checkpoint)}
    if found == bc.CHECKPOINT_FORMAT:
        actor, _ = bc.actor_from_payload(payload, checkpoint)
        return NominalFactory(lambda env: bc.make_nominal(task, env, actor), source)
    if found == sac_her.CHECKPOINT_FORMAT:
        policy, meta = sac_her.load_sac_her(payload, checkpoint)
        nominal = sac_her.make_sac_her_nominal(task, policy, meta)
        return NominalFactory(lambda env: nominal, source)
    raise ArtifactError(f"{checkpoint}: unknown nominal checkpoint format {found!r}; expected "
                        f"{bc.CHECKPOINT_FORMAT!r} or {sac_her.CHECKPOINT_FORMAT!r} (or a "
                        f"Stable-Baselines3 {SB3_SUFFIX})")


def run_nominal_factory(task: Task, run_dir: Path) -> NominalFactory:
    """:func:`nominal_factory` of a run folder's ``nominal/actor.pt``."""
    return nominal_factory(task, Path(run_dir) / NOMINAL_CHECKPOINT)


def load_nominal(task: Task, checkpoint: Path, env: Any, algo: str | None = None) -> Any:
    """The frozen nominal saved at ``checkpoint`` (an SB3 zip or a guardrl checkpoint),
    bound to ``env``: a ``guardrl.nominal.Policy``."""
    return nominal_factory(task, checkpoint, algo)(env)


# -- Stable-Baselines3 ------------------------------------------------------------------


def sb3_algorithm(path: Path) -> str:
    """The algorithm of the SB3 zip at ``path``, read from its ``data`` entry (the module of
    its ``policy_class``; PPO/A2C and TD3/DDPG share policy classes and are told apart by
    the hyperparameters only one of them saves or sets)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
        module = str(data["policy_class"]["__module__"])
    except (zipfile.BadZipFile, KeyError, TypeError, ValueError, OSError) as exc:
        raise ArtifactError(f"{path} is not a Stable-Baselines3 model zip (no readable "
                            f"'data' entry with a policy_class): {exc}") from exc
    if module == "stable_baselines3.sac.policies":
        return "SAC"
    if module == "stable_baselines3.td3.policies":
        # DDPG is TD3 with one critic update per actor update and no target smoothing clip
        return "DDPG" if data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0.0 \
            else "TD3"
    if module == "stable_baselines3.common.policies":
        return "PPO" if "clip_range" in data else "A2C"
    raise ConfigError(f"{path}: cannot tell the algorithm of a model whose policy class comes "
                      f"from {module}; name it (--nominal-algo, one of "
                      f"{', '.join(SB3_ALGORITHMS)})")


def load_sb3_model(path: Path, algo: str | None = None) -> Any:
    """The Stable-Baselines3 model saved at ``path`` (``model.save``), on the CPU, loaded to
    predict only; ``algo`` names its algorithm (one of :data:`SB3_ALGORITHMS`), default
    :func:`sb3_algorithm`. Unpickles the zip's objects: load only models you trust."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"no Stable-Baselines3 model at {path}")
    name = sb3_algorithm(path) if algo is None else algo.upper()
    if name not in SB3_ALGORITHMS:
        raise ConfigError(f"unknown Stable-Baselines3 algorithm {algo!r} for {path}; choose "
                          f"from {', '.join(SB3_ALGORITHMS)}")
    try:
        import stable_baselines3
    except ImportError as exc:
        raise ConfigError(f"{path} is a Stable-Baselines3 model, but stable_baselines3 is not "
                          "installed (pip install stable-baselines3)") from exc
    cls = getattr(stable_baselines3, name)
    try:
        return cls.load(path, device="cpu", custom_objects=dict(_PREDICT_ONLY))
    except Exception as exc:  # SB3 raises many types (assertions, KeyError, pickle errors)
        raise ArtifactError(f"cannot load {path} as a Stable-Baselines3 {name} model: "
                            f"{type(exc).__name__}: {exc}") from exc


class SB3Nominal:
    """A Stable-Baselines3 model as a nominal: ``model.predict(obs, deterministic=True)``
    on the env's observation, through ``to_model`` where the model reads another form of it
    (a HER model's goal dictionary on a task with flat observations)."""

    def __init__(self, model: Any, to_model: Callable[[Any], Any] | None = None,
                 source: str = "") -> None:
        self.model, self.to_model, self.source = model, to_model, source

    def reset(self) -> None:
        """Stateless; present for the policy protocol."""

    def _predict(self, obs: Any) -> np.ndarray:
        import torch

        with torch.no_grad():
            action, _ = self.model.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        """The model's deterministic action for one env observation."""
        return self._predict(obs if self.to_model is None else self.to_model(obs))

    def batch(self, observations: list[Any]) -> np.ndarray:
        """Deterministic actions for many env observations in one forward pass."""
        if observations and isinstance(observations[0], dict):
            stacked: Any = {k: np.stack([np.asarray(o[k]) for o in observations])
                            for k in observations[0]}
        else:
            stacked = np.stack([np.asarray(o, dtype=np.float32) for o in observations])
        return self._predict(stacked if self.to_model is None else self.to_model(stacked))


def _shapes(space: Any) -> Any:
    """A space's shape, or {key: shape} of a Dict space (None: neither)."""
    spaces = getattr(space, "spaces", None)
    if isinstance(spaces, dict):
        return {k: tuple(v.shape) for k, v in spaces.items()}
    shape = getattr(space, "shape", None)
    return None if shape is None else tuple(shape)


def sb3_nominal(task: Task, model: Any, env: Any, source: str = "") -> SB3Nominal:
    """Bind an SB3 model (anything with ``predict`` and SB3's ``observation_space`` /
    ``action_space``) to ``env`` as a nominal, after checking it fits.

    The model's action space must be the env's Box (same shape and bounds: the guard and the
    env read actions in those units). Its observation space must be the env's (passed
    through), or, for a dictionary model on a flat-observation env, the dictionary of the
    task's ``goal_dict`` (the SB3 + HER observation; Panda). Anything else raises
    :class:`~guardrl.errors.ConfigError` naming ``source`` (the model's file)."""
    import gymnasium as gym

    what = source or type(model).__name__
    act_space, env_act = model.action_space, env.action_space
    if not isinstance(act_space, gym.spaces.Box) or not isinstance(env_act, gym.spaces.Box):
        raise ConfigError(f"nominal {what}: guardrl guards continuous (Box) actions; the model "
                          f"acts in {act_space}, the env in {env_act}")
    if act_space.shape != env_act.shape or not (
            np.allclose(act_space.low, env_act.low) and np.allclose(act_space.high, env_act.high)):
        raise ConfigError(f"nominal {what}: the model's action space {act_space} is not the "
                          f"env's {env_act} (task {task.name})")
    model_obs, env_obs = _shapes(model.observation_space), _shapes(env.observation_space)
    if model_obs == env_obs:
        return SB3Nominal(model, None, source)
    to_dict = getattr(task, "goal_dict", None)
    if isinstance(model_obs, dict) and isinstance(env_obs, tuple) and callable(to_dict):
        sample = to_dict(np.zeros(env_obs, dtype=np.float32))
        if {k: tuple(np.shape(v)) for k, v in sample.items()} == model_obs:
            return SB3Nominal(model, to_dict, source)
        raise ConfigError(f"nominal {what}: the model reads observations {model_obs}, but "
                          f"task {task.name}'s goal_dict makes "
                          f"{ {k: np.shape(v) for k, v in sample.items()} }")
    hint = "" if callable(to_dict) or not isinstance(model_obs, dict) else (
        f"; task {task.name} defines no goal_dict to make a dictionary observation")
    raise ConfigError(f"nominal {what}: the model reads observations {model_obs}, the env of "
                      f"task {task.name} gives {env_obs}{hint}; wrap the model in a callable "
                      "obs -> action that converts them")
