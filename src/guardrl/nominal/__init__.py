"""Frozen nominal policies (Sec. 4.4): the one nominal interface, behaviour cloning, SAC+HER.

Anything the guardrail can ask for an action is a nominal: the guardrail treats it as a
black box and never updates it. :func:`propose` is the one way every loop asks, and it
accepts, in this order of preference:

* an object with ``act(obs, geometry)`` (a scripted controller that reads the safety
  geometry the loop computes anyway);
* a callable ``policy(obs) -> action`` (:class:`Policy`; the BC and SAC+HER nominals);
* a Stable-Baselines3 model, or anything with ``predict(obs, deterministic=True)``
  returning ``(action, state)``. A model is asked with the env's observation as it is; a
  dictionary-observation (HER) model on a task with flat observations (Panda) needs
  :func:`guardrl.nominal.load.sb3_nominal`, which converts them through the task's
  ``goal_dict`` and checks the model's spaces against the env's. A saved model
  (``model.save("model.zip")``) loads with :func:`guardrl.nominal.load.load_nominal`.

:func:`sample_action` is the stochastic variant online learning explores with
(:class:`StochasticPolicy`; a nominal without ``sample`` is used greedily).
:mod:`guardrl.nominal.load` reads a saved nominal of any kind.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    """A nominal policy: maps a raw env observation to an action."""

    def __call__(self, obs: Any) -> np.ndarray: ...


@runtime_checkable
class StochasticPolicy(Policy, Protocol):
    """A nominal policy that can also sample (used for online data collection)."""

    def sample(self, obs: Any, rng: np.random.Generator) -> np.ndarray: ...


def propose(nominal: Any, obs: Any, geometry: Any = None) -> np.ndarray:
    """The nominal's proposal a_nom for ``obs`` (see the module docstring for what counts as
    a nominal); ``geometry`` is passed to ``act`` when the nominal has one and it is given."""
    act = getattr(nominal, "act", None)
    if geometry is not None and callable(act):
        return np.asarray(act(obs, geometry))
    if callable(nominal):
        return np.asarray(nominal(obs))
    predict = getattr(nominal, "predict", None)
    if callable(predict):
        space = getattr(nominal, "observation_space", None)
        if isinstance(getattr(space, "spaces", None), dict) and not isinstance(obs, dict):
            raise TypeError(f"{type(nominal).__name__} reads dictionary observations, got "
                            f"{type(obs).__name__}; bind it to the task with "
                            "guardrl.nominal.load.sb3_nominal(task, model, env)")
        return np.asarray(predict(obs, deterministic=True)[0])
    raise TypeError(f"not a nominal policy: {type(nominal).__name__} has no act(obs, geometry), "
                    "__call__(obs) or predict(obs)")


def greedy_action(nominal: Any, obs: Any) -> np.ndarray:
    """The nominal's greedy proposal for ``obs`` as float32 (no geometry)."""
    return np.asarray(propose(nominal, obs), dtype=np.float32)


def sample_action(nominal: Any, obs: Any, rng: np.random.Generator) -> np.ndarray:
    """A sampled proposal (float32) when the nominal can sample, else its greedy one."""
    sampler = getattr(nominal, "sample", None)
    if callable(sampler):
        return np.asarray(sampler(obs, rng), dtype=np.float32)
    return greedy_action(nominal, obs)


__all__ = ["Policy", "StochasticPolicy", "greedy_action", "propose", "sample_action"]
