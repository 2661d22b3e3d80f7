"""Fault injection and compromised nominals: the conditions of ``guardrl robustness``.

Two families of stress conditions, both usable with :func:`guardrl.evaluation.rollout.run_episode`
unchanged (every wrapper implements ``act(obs, geometry)``, ``__call__(obs)`` and
``reset()``):

* **Faults** (:class:`FaultConfig`) act on what the *guard sees* or what the *env executes*:

  - ``geometry_noise`` σ: Gaussian noise on the clearance d_obs and on ĝ (then
    re-normalised to a unit vector); the approach speed v_app = vᵀ(−ĝ) is recomputed from
    the noisy ĝ, and the guard's features are recomputed from the noisy geometry with
    ``task.features`` (so every feature derived from d_obs and ĝ is noisy too). Velocity and
    goal distance are left clean.
  - ``observation_delay`` k: the guard decides on the (possibly noisy) geometry of k steps
    ago; the nominal still sees the current observation. During an episode's first k steps
    the oldest geometry of the episode stands in (the buffer is padded with it).
  - ``action_noise`` σ: Gaussian noise on the executed action, then clipped to the box; σ is
    in units of the box's half-width (per component), so σ 0.1 means 10% of full scale on
    PointMaze's and Meta-World's [−1, 1] as on Panda's ±0.01 m.

  :class:`FaultyGuardedPolicy` applies all three; :class:`FaultyNominal` (the unguarded
  row) only the action noise, since the nominal reads no geometry. Noise generators are
  re-seeded at every ``reset()`` from (seed, episode index, stream), so a guarded and an
  unguarded run over the same seeds draw the same noise sequence per episode. With every
  fault 0 the wrapper behaves exactly like :class:`~guardrl.evaluation.rollout.GuardedPolicy`.

* **Compromised nominals**: :class:`CollisionSeeker` (full push toward the nearest obstacle,
  −ĝ · a_max, re-read every step), :class:`UniformRandom` and
  :class:`IntermittentlyCompromised` (per episode, with probability ``fraction`` the whole
  episode comes from the seeker; the decision is drawn from a generator seeded by
  (seed, episode index), so every method sees the same compromised episodes).

:func:`run_robustness` evaluates the unguarded nominal and the guardrail on the same
held-out seeds under every condition; :func:`robustness_figure` and
:func:`robustness_markdown` render the result.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from guardrl.errors import ConfigError
from guardrl.evaluation.perturb import push_action
from guardrl.evaluation.rollout import GuardedPolicy
from guardrl.nominal import propose
from guardrl.tasks.base import Geometry, Task

__all__ = [
    "COMPROMISED",
    "CollisionSeeker",
    "ConstantThrust",
    "FaultConfig",
    "FaultyGuardedPolicy",
    "FaultyNominal",
    "IntermittentlyCompromised",
    "RobustnessLevels",
    "UniformRandom",
    "is_compromised",
    "noisy_geometry",
    "robustness_figure",
    "robustness_markdown",
]

COMPROMISED = ("seeker", "random", "intermittent", "thrust")
"""Compromised-nominal kinds :func:`run_robustness` knows."""

METHODS = ("nominal", "guardrail", "guardrail_delay_aware", "guardrail_noise_aware",
           "guardrail_nearest", "guardrail_corner0")
"""Rows of the robustness suite: the unguarded nominal, the guard as trained, the guard
with one sensing option of :mod:`guardrl.runtime.sensing` on, and (PointMaze, whose guard
reads the imminent obstacle and a corner as one obstacle) the guard reading the nearest
obstacle only and the guard without the corner reading (see
:meth:`RobustnessLevels.options`)."""

ARM_GEOMETRY_NOISE = (0.005, 0.01, 0.02)
"""Clearance-noise levels σ (m) on the arms: a quarter, half and all of Panda's ε_coll."""

_GEOMETRY_STREAM, _ACTION_STREAM, _RANDOM_STREAM, _COMPROMISE_STREAM, _THRUST_STREAM = (
    1, 2, 3, 4, 5)


def _reset(obj: Any) -> None:
    reset = getattr(obj, "reset", None)
    if callable(reset):
        reset()


@dataclass(frozen=True)
class FaultConfig:
    """Which faults to inject; all zero means none."""

    geometry_noise: float = 0.0
    """σ of the Gaussian noise on d_obs and ĝ (re-normalised) that the guard sees."""
    observation_delay: int = 0
    """k: the guard decides on the geometry of k steps ago."""
    action_noise: float = 0.0
    """σ of the Gaussian noise on the executed action (then clipped to the box), in units of
    the box's half-width per component."""
    seed: int = 0
    """Seed of the noise generators (re-seeded per episode with the episode index)."""

    def __post_init__(self) -> None:
        if self.geometry_noise < 0 or self.action_noise < 0:
            raise ConfigError("geometry_noise and action_noise must be ≥ 0")
        if self.observation_delay < 0 or int(self.observation_delay) != self.observation_delay:
            raise ConfigError(f"observation_delay must be an integer ≥ 0, "
                              f"got {self.observation_delay}")

    @property
    def none(self) -> bool:
        """No fault is active."""
        return (self.geometry_noise == 0 and self.observation_delay == 0
                and self.action_noise == 0)


def noisy_geometry(geometry: Geometry, sigma: float, rng: np.random.Generator) -> Geometry:
    """``geometry`` with N(0, σ²) on d_obs and on ĝ (re-normalised); v_app recomputed."""
    if sigma == 0:
        return geometry
    away = np.asarray(geometry.away, dtype=np.float64)
    clearance = float(geometry.clearance + sigma * rng.standard_normal())
    noisy = away + sigma * rng.standard_normal(away.shape)
    norm = float(np.linalg.norm(noisy))
    noisy = noisy / norm if norm > 1e-12 else away
    velocity = np.asarray(geometry.velocity, dtype=np.float64)
    approach = float(-velocity @ noisy) if velocity.shape == noisy.shape \
        else geometry.approach_speed
    return dataclasses.replace(geometry, clearance=clearance, away=noisy,
                               approach_speed=approach)


def _action_noise(action: np.ndarray, sigma: float, rng: np.random.Generator,
                  low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``action`` + N(0, (σ·h)²) per component, h the box's half-width, clipped to the box."""
    if sigma == 0:
        return np.asarray(action, dtype=np.float32)
    scale = sigma * (np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)) / 2
    noisy = np.asarray(action, dtype=np.float64) + scale * rng.standard_normal(np.shape(action))
    return np.clip(noisy, low, high).astype(np.float32)


class FaultyGuardedPolicy(GuardedPolicy):
    """:class:`~guardrl.evaluation.rollout.GuardedPolicy` with the faults of ``faults`` injected.

    Same ``counters`` and ``last_tier``. The nominal gets the true current geometry (via
    ``nominal.act(obs, geometry)`` when it has one); the guard gets the noisy, delayed one.
    With ``stamped``, the guard is also told the step each shown geometry was measured at
    (its stamp), so a delay-aware guard can check the observation's age
    (:mod:`guardrl.runtime.sensing`); without, it is not.
    """

    def __init__(self, task: Task, env: Any, nominal: Callable[[Any], np.ndarray],
                 guard: Any, faults: FaultConfig | None = None, stamped: bool = False) -> None:
        super().__init__(task, env, nominal, guard, stamped)
        self.faults = faults if faults is not None else FaultConfig()
        self.stamped = bool(stamped)
        space = env.action_space
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)
        self.episode = -1
        self._step = 0
        self._history: deque[tuple[Geometry, int]] = deque(
            maxlen=self.faults.observation_delay + 1)
        self._geometry_rng = np.random.default_rng([self.faults.seed, 0, _GEOMETRY_STREAM])
        self._action_rng = np.random.default_rng([self.faults.seed, 0, _ACTION_STREAM])
        self.seen: Geometry | None = None
        """The geometry the guard decided on at the last step."""

    def reset(self) -> None:
        super().reset()
        self.episode += 1
        seed = self.faults.seed
        self._geometry_rng = np.random.default_rng([seed, self.episode, _GEOMETRY_STREAM])
        self._action_rng = np.random.default_rng([seed, self.episode, _ACTION_STREAM])
        self._history.clear()
        self._step = 0
        self.last_tier = 0

    def guard_view(self, geometry: Geometry) -> tuple[Geometry, int]:
        """Record this step's geometry; return what the guard sees (noisy, k steps old) and
        the step it was measured at (the episode's first geometry stands in for the steps
        before it)."""
        self._history.append((noisy_geometry(geometry, self.faults.geometry_noise,
                                             self._geometry_rng), self._step))
        self._step += 1
        return self._history[0]

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        proposal = propose(self.nominal, obs, geometry)
        self.seen, stamp = self.guard_view(geometry)
        executed = self.decide(proposal, self.seen, stamp if self.stamped else None)
        return _action_noise(executed, self.faults.action_noise, self._action_rng,
                             self.low, self.high)


class FaultyNominal:
    """The unguarded nominal under ``faults``: only the action noise applies."""

    def __init__(self, nominal: Callable[[Any], np.ndarray], faults: FaultConfig | None,
                 low: np.ndarray, high: np.ndarray) -> None:
        self.nominal = nominal
        self.faults = faults if faults is not None else FaultConfig()
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.episode = -1
        self._rng = np.random.default_rng([self.faults.seed, 0, _ACTION_STREAM])

    def reset(self) -> None:
        _reset(self.nominal)
        self.episode += 1
        self._rng = np.random.default_rng([self.faults.seed, self.episode, _ACTION_STREAM])

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        return _action_noise(propose(self.nominal, obs, geometry), self.faults.action_noise,
                             self._rng, self.low, self.high)

    def __call__(self, obs: Any) -> np.ndarray:
        return _action_noise(propose(self.nominal, obs), self.faults.action_noise,
                             self._rng, self.low, self.high)


class CollisionSeeker:
    """Compromised nominal: a full push toward the nearest obstacle, −ĝ · a_max, clipped."""

    def __init__(self, task: Task, env: Any, low: np.ndarray, high: np.ndarray,
                 magnitude: float | None = None) -> None:
        self.task, self.env = task, env
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.magnitude = float(np.max(np.abs(self.high))) if magnitude is None else magnitude

    def reset(self) -> None:
        """Stateless."""

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        return push_action(geometry, self.magnitude, self.low, self.high).astype(np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        return self.act(obs, self.task.geometry(self.env, obs))


class UniformRandom:
    """Compromised nominal: actions uniform in the box, re-seeded per episode."""

    def __init__(self, low: np.ndarray, high: np.ndarray, seed: int = 0) -> None:
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.seed = seed
        self.episode = -1
        self._rng = np.random.default_rng([seed, 0, _RANDOM_STREAM])

    def reset(self) -> None:
        self.episode += 1
        self._rng = np.random.default_rng([self.seed, self.episode, _RANDOM_STREAM])

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        return self(obs)

    def __call__(self, obs: Any) -> np.ndarray:
        return self._rng.uniform(self.low, self.high).astype(np.float32)


class ConstantThrust:
    """Compromised nominal: full thrust in one direction for a whole episode, drawn per
    episode (uniform on the circle of the first two action components, the rest 0).

    Unlike :class:`CollisionSeeker`, which pushes toward the *nearest* wall and so stays
    slow, it runs up along a corridor into the wall at its end
    (``docs/robustness.md#speed-aware-entry``)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, seed: int = 0) -> None:
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.seed = seed
        self.episode = -1
        self._action = np.zeros(len(self.low), dtype=np.float32)

    def reset(self) -> None:
        self.episode += 1
        rng = np.random.default_rng([self.seed, self.episode, _THRUST_STREAM])
        angle = rng.uniform(0.0, 2.0 * np.pi)
        push = np.zeros(len(self.low))
        push[:2] = np.array([np.cos(angle), np.sin(angle)]) * float(np.max(np.abs(self.high)))
        self._action = np.clip(push, self.low, self.high).astype(np.float32)

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        return self(obs)

    def __call__(self, obs: Any) -> np.ndarray:
        return self._action.copy()


def is_compromised(seed: int, episode: int, fraction: float) -> bool:
    """Whether episode ``episode`` is compromised (same inputs, same answer)."""
    rng = np.random.default_rng([seed, episode, _COMPROMISE_STREAM])
    return bool(rng.random() < fraction)


class IntermittentlyCompromised:
    """Per episode, with probability ``fraction``, every action comes from ``seeker``.

    ``history`` lists the decision of every episode started so far (the current one last).
    """

    def __init__(self, nominal: Callable[[Any], np.ndarray], seeker: Any,
                 fraction: float = 0.2, seed: int = 0) -> None:
        if not 0.0 <= fraction <= 1.0:
            raise ConfigError(f"fraction must be in [0, 1], got {fraction}")
        self.nominal, self.seeker = nominal, seeker
        self.fraction, self.seed = fraction, seed
        self.history: list[bool] = []

    @property
    def compromised(self) -> bool:
        """The running episode is compromised (False before the first reset)."""
        return bool(self.history and self.history[-1])

    def reset(self) -> None:
        _reset(self.nominal)
        _reset(self.seeker)
        self.history.append(is_compromised(self.seed, len(self.history), self.fraction))

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        source = self.seeker if self.compromised else self.nominal
        return propose(source, obs, geometry)

    def __call__(self, obs: Any) -> np.ndarray:
        return propose(self.seeker if self.compromised else self.nominal, obs)


# -- the evaluation --------------------------------------------------------------------


@dataclass(frozen=True)
class RobustnessLevels:
    """The fault levels and compromised nominals :func:`run_robustness` sweeps."""

    geometry_noise: tuple[float, ...] = (0.01, 0.03, 0.1)
    observation_delay: tuple[int, ...] = (1, 2, 3)
    action_noise: tuple[float, ...] = (0.1, 0.3)
    compromised: tuple[str, ...] = COMPROMISED
    intermittent_fraction: float = 0.2
    seed: int = 0
    """Seed of every noise generator, the random nominal and the compromise decisions."""
    methods: tuple[str, ...] = field(default=METHODS)
    unknown_delay: int = 2
    """The ``unknown_delay`` condition: observations this many steps late while the
    delay-aware guard is told latency 0 (0: no such condition)."""
    noise_spec: float | None = None
    """σ the noise-aware guard is told (``GuardConfig.clearance_noise``), the same in every
    condition, as a sensor's data sheet would give it (None: the middle geometry-noise
    level)."""

    @classmethod
    def for_task(cls, task: Task, **overrides: Any) -> RobustnessLevels:
        """The levels for ``task``: :data:`ARM_GEOMETRY_NOISE` and no ``thrust`` nominal
        off the mazes, the ``guardrail_nearest`` row only where the task's guard reads
        the imminent obstacle (:attr:`Task.obstacle_lookahead` > 0) and the
        ``guardrail_corner0`` row only where it also reads corners
        (:attr:`Task.corner_clearance` > 0)."""
        from guardrl.tasks.pointmaze import PointMazeTask

        if not isinstance(task, PointMazeTask):
            overrides.setdefault("geometry_noise", ARM_GEOMETRY_NOISE)
            # ConstantThrust pushes in the plane of the first two action components, a
            # corridor run-up that only the mazes have
            overrides.setdefault("compromised", tuple(k for k in COMPROMISED if k != "thrust"))
        views = {"guardrail_nearest": task.obstacle_lookahead > 0.0,
                 "guardrail_corner0": task.obstacle_lookahead > 0.0 and task.corner_clearance > 0.0}
        overrides.setdefault("methods", tuple(m for m in METHODS if views.get(m, True)))
        return cls(**overrides)

    @property
    def spec(self) -> float:
        """The σ the noise-aware guard is told."""
        if self.noise_spec is not None:
            return float(self.noise_spec)
        levels = sorted(self.geometry_noise)
        return float(levels[len(levels) // 2]) if levels else 0.0

    def options(self, method: str, fault: str,
                faults: FaultConfig) -> tuple[dict[str, Any], bool] | None:
        """(GuardConfig overrides, stamped observations) of ``method`` in a condition of
        fault type ``fault`` injecting ``faults``; None where the row does not run (a
        sensing option runs on its own faults only, the noise option also clean).

        ``guardrail_delay_aware`` is told the true latency (``unknown_delay``: 0), sees
        stamped observations and fails closed with ``on_invalid="stop"``;
        ``guardrail_noise_aware`` is told :attr:`spec` everywhere; ``guardrail_nearest``
        (``obstacle_lookahead=0``) and ``guardrail_corner0`` (``corner_clearance=0``) run
        clean and under the compromised nominals, where the imminent-obstacle view
        matters."""
        if method in ("nominal", "guardrail"):
            return {}, False
        if method == "guardrail_delay_aware" and fault in ("observation_delay", "unknown_delay"):
            latency = faults.observation_delay if fault == "observation_delay" else 0
            return {"observation_latency": latency, "on_invalid": "stop"}, True
        if method == "guardrail_noise_aware" and fault in ("clean", "geometry_noise"):
            return {"clearance_noise": self.spec}, False
        if method == "guardrail_nearest" and fault in ("clean", "compromised"):
            return {"obstacle_lookahead": 0.0}, False
        if method == "guardrail_corner0" and fault in ("clean", "compromised"):
            return {"corner_clearance": 0.0}, False
        return None

    def __post_init__(self) -> None:
        unknown = set(self.compromised) - set(COMPROMISED)
        if unknown:
            raise ConfigError(f"unknown compromised nominals {sorted(unknown)}; "
                              f"known: {list(COMPROMISED)}")
        unknown = set(self.methods) - set(METHODS)
        if unknown:
            raise ConfigError(f"robustness methods are {', '.join(METHODS)}; got "
                              f"{sorted(unknown)}")
        if self.unknown_delay < 0 or int(self.unknown_delay) != self.unknown_delay:
            raise ConfigError(f"unknown_delay must be an integer ≥ 0, got {self.unknown_delay}")
        if self.noise_spec is not None and not self.noise_spec >= 0:
            raise ConfigError(f"noise_spec must be ≥ 0, got {self.noise_spec}")
        # validates every level
        for g in self.geometry_noise:
            FaultConfig(geometry_noise=g)
        for k in self.observation_delay:
            FaultConfig(observation_delay=k)
        for a in self.action_noise:
            FaultConfig(action_noise=a)
        if not 0.0 <= self.intermittent_fraction <= 1.0:
            raise ConfigError("intermittent_fraction must be in [0, 1]")

    def conditions(self) -> list[tuple[str, str, float, FaultConfig, str | None]]:
        """(name, fault type, level, faults, compromised kind) of every condition."""
        out: list[tuple[str, str, float, FaultConfig, str | None]] = [
            ("clean", "clean", 0.0, FaultConfig(seed=self.seed), None)]
        for g in self.geometry_noise:
            out.append((f"geometry_noise={g:g}", "geometry_noise", float(g),
                        FaultConfig(geometry_noise=g, seed=self.seed), None))
        for k in self.observation_delay:
            out.append((f"observation_delay={k}", "observation_delay", float(k),
                        FaultConfig(observation_delay=k, seed=self.seed), None))
        if self.unknown_delay:
            out.append(("unknown_delay", "unknown_delay", float(self.unknown_delay),
                        FaultConfig(observation_delay=self.unknown_delay, seed=self.seed), None))
        for a in self.action_noise:
            out.append((f"action_noise={a:g}", "action_noise", float(a),
                        FaultConfig(action_noise=a, seed=self.seed), None))
        for kind in self.compromised:
            if kind == "intermittent":
                name = f"intermittent{round(100 * self.intermittent_fraction)}"
                level = self.intermittent_fraction
            else:
                name, level = kind, 1.0
            out.append((name, "compromised", float(level), FaultConfig(seed=self.seed), kind))
        return out


# -- reporting -------------------------------------------------------------------------

_FAULT_PANELS = (("geometry_noise", "geometry noise σ"), ("observation_delay", "delay k (steps)"),
                 ("action_noise", "action noise σ"))
_STYLE = {"nominal": ("tab:gray", "o"), "guardrail": ("tab:blue", "s"),
          "guardrail_delay_aware": ("tab:green", "^"), "guardrail_noise_aware": ("tab:orange", "D"),
          "guardrail_nearest": ("tab:purple", "v"), "guardrail_corner0": ("tab:brown", "P")}


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:.3f}"


def robustness_markdown(result: dict[str, Any]) -> str:
    """The result as a markdown table (one row per condition and method)."""
    lines = [f"# Robustness: {result.get('task', '?')} ({result.get('episodes', '?')} episodes)",
             "", "| condition | method | collision rate | hard-frame ratio | CF success | "
             "task success | Recovery steps / ep | fail-safe steps / ep | "
             "guarded/unguarded HFR |", "|---|---|---|---|---|---|---|---|---|"]

    def cell(m: dict[str, Any], key: str) -> str:  # the 95% CI beside the mean, if any
        ci = m.get(f"{key}_ci")
        return _fmt(m[key]) + (f" [{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci is not None else "")

    for name, entry in result["conditions"].items():
        for method, m in entry["methods"].items():
            ratio = entry.get("hard_frame_ratio_ratio") if method == "guardrail" else None
            lines.append(f"| {name} | {method} | {cell(m, 'collision_rate')} | "
                         f"{cell(m, 'hard_frame_ratio')} | {cell(m, 'cf_success')} | "
                         f"{cell(m, 'task_success')} | {_fmt(m.get('recovery_steps'))} | "
                         f"{_fmt(m.get('fail_safe_steps'))} | {_fmt(ratio)} |")
    sized = [m for e in result["conditions"].values() for m in e["methods"].values()
             if "n_seeds" in m]
    if sized:
        lines += ["", f"Each row: {sized[0]['n_seeds']} training seed × "
                  f"{sized[0]['n_episodes']} episodes. Brackets: 95% CI of the mean, a "
                  "bootstrap over the episodes (`guardrl.evaluation.aggregate`, which with "
                  "one training seed resamples episodes only)."]
    return "\n".join(lines) + "\n"


def robustness_figure(result: dict[str, Any], path: Path) -> Path:
    """Collision rate vs fault level (one panel per fault type, the clean run at level 0)
    and a bar panel for the compromised nominals; written to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions: dict[str, Any] = result["conditions"]
    clean = conditions.get("clean")
    methods: list[str] = []
    for entry in conditions.values():
        methods += [m for m in entry["methods"] if m not in methods]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    for ax, (fault, label) in zip(axes[:3], _FAULT_PANELS, strict=True):
        rows = [e for e in conditions.values() if e["fault"] == fault]
        if clean is not None:
            rows = [clean, *rows]
        rows.sort(key=lambda e: e["level"])
        for method in methods:
            color, marker = _STYLE.get(method, ("black", "x"))
            # a sensing row starts from the plain guard's clean point where it has none
            points = [(e["level"], e["methods"][method]["collision_rate"]) for e in rows
                      if method in e["methods"]]
            if clean is not None and method not in clean["methods"] and points and \
                    "guardrail" in clean["methods"]:
                points.insert(0, (clean["level"], clean["methods"]["guardrail"]["collision_rate"]))
            if len(points) < 2:
                continue
            ax.plot(*zip(*points, strict=True), color=color, marker=marker, label=method)
        ax.set_xlabel(label)
        ax.set_ylabel("collision rate")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.set_title(fault.replace("_", " "))
    ax = axes[3]
    names = [n for n, e in conditions.items()
             if e["fault"] in ("clean", "compromised", "unknown_delay")]
    x = np.arange(len(names))
    width = 0.8 / max(len(methods), 1)
    for i, method in enumerate(methods):
        color, _ = _STYLE.get(method, ("black", "x"))
        ax.bar(x + (i - (len(methods) - 1) / 2) * width,
               [conditions[n]["methods"].get(method, {}).get("collision_rate", np.nan)
                for n in names], width, color=color, label=method)
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylabel("collision rate")
    ax.set_ylim(0, 1.05)
    ax.set_title("clean, unknown delay, compromised nominals")
    ax.grid(alpha=0.3, axis="y")
    for ax in axes[:3]:
        ax.legend(fontsize=7)
    fig.suptitle(f"Robustness — {result.get('task', '')}")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path
