"""Per-intervention counterfactuals: what one decision of the guard changed.

The evaluation tables compare whole policies (Nominal vs Guardrail on the same seeds), so
they say that the guarded policy collides less, not that a given intervention prevented a
collision; the thesis names the lack of per-intervention counterfactuals as a limitation of
its causal reading (Sec. 5.4). This module measures them.

Protocol, per training seed (:func:`counterfactual_points`):

1. **Record.** The guarded policy (:class:`~guardrl.evaluation.rollout.GuardedPolicy`, the
   guard as evaluated) runs one episode per evaluation seed exactly as
   :func:`~guardrl.evaluation.rollout.run_episode` does, and the tier of every decision is
   recorded (:func:`record_episode`), with the guard's state at each episode start.
2. **Choose.** For each tier group of :data:`TIER_GROUPS` (``soft``: accepted soft
   corrections, ``recovery``: Recovery steps, entry and lock; ``passed``: the nominal kept,
   tiers ``nominal`` and ``gated``, the control) at most ``per_tier`` branch points are drawn
   uniformly without replacement from all eligible steps of all episodes, with a fixed
   generator (:func:`choose_points`).
3. **Replay and branch.** Each episode holding a branch point is replayed from its reset
   with the guard's recorded start state (:func:`branch_episode`); the replay is the
   recorded episode step for step (checked: its tiers must match). At a branch point t the
   simulator is snapshotted exactly before the decision (:func:`capture`), the guard decides
   (a_exec), and the episode is continued twice from the snapshot for ``horizon`` steps
   (:func:`run_branch`): (a) executing a_exec at t, (b) executing a_nom at t (box-clipped, as
   the guard executes a kept nominal). Both branches then continue with the same guarded
   policy. Optionally (``unguarded``) a reference branch (c) executes a_nom at t and the
   nominal alone after it: what the guard as a whole does from that state over the horizon,
   against which the one intervention's effect can be read. The main line resumes from the
   snapshot with a_exec.

Same noise in both branches: the guard's state is restored to the *same* value at the start
of both branches: its state right after its decision at t (:func:`guard_state`: the
candidate generator's bit-generator state, the Recovery lock's ``active``/``steps``, the
hand-over steps left and the warm-start ``warm``/``offset``). So the only difference between
the branches is the action executed at t; a Recovery lock that the decision at t started or
continued stays in force in branch (b) as well, and the guard's decisions from t+1 on are
its deployed decisions in whatever state each branch reaches, drawing from the same
generator state. (Restoring the state *before* the decision for branch (b) would re-run
nothing, since (b) does not ask the guard at t; what would differ is the lock and warm start
the decision set, which would then make (b) a different guard, not a different action.) The
effect measured is therefore that of one intervention, holding the rest of the guard fixed,
not that of the guard as a whole over the horizon. The nominals guardrl loads (behaviour
cloning, SAC + HER) are deterministic functions of the observation (their ``reset`` is a
no-op); a nominal with ``get_state()`` / ``set_state(state)`` is restored with the guard.

Branch outcomes: a branch hits if any state it reaches is a hard frame (``task.hard`` of the
resulting state's geometry, exactly as ``run_episode`` counts collisions); its minimum
clearance is over the states it reaches (not the shared branch-point state). A branch stops
early where the episode would (success, or the time limit: the wrappers' step counters are
part of the snapshot), with the hits it has seen.

The second outcome is whether the guard *enters Recovery*. Where a one-step lapse is caught
by the guard's next decisions, neither branch hits and the hit outcome cannot show what the
preventive (soft) tier does inside the full guard; its purpose (thesis Sec. 4.5.1) is to
act early so that the emergency Recovery tier is needed rarely. A guarded branch records
the guard's decision at every state it reaches, s_{t+1} … s_{t+H} (the one at s_{t+H} is
decided, not executed; none at a state where the episode ended): its tier and
``Decision.lock_steps``. A *Recovery entry* is a decision of tier ``recovery`` that starts a
lock, ``lock_steps == 1`` (:func:`recovery_entries`; a lock released and entered again at
one step counts as an entry, as the guard starts a new lock there). The decision at t is
shared by both branches and not counted. For the ``recovery`` group a lock that the
decision at t started or continued is in force at t+1 in both branches (the guard's state
is shared), so Recovery steps follow in both and an entry within H is mostly a
*re-entry* after that lock released; the group's entry effect says whether executing
a_nom instead of the Recovery action at t makes a later lock more likely, not whether the
lock at t was needed.

Per tier (:func:`summarize_points`): P(hit) of each branch, the paired effect
p_hit_nominal − p_hit_executed with a 95% paired bootstrap CI over branch points, the mean
clearance gain (min clearance of (a) minus that of (b)); P(Recovery entry within H) of
each branch, the paired ``recovery_effect`` p_recovery_nominal − p_recovery_executed with
its CI, and the mean number of Recovery steps within H of each branch. For the ``passed``
control a_exec = a_nom, so both branches are the same trajectory and both effects are
exactly 0 (a check of the machinery). Branch (a) reproduces the recording when its
clearances and its decisions' tiers are bitwise those of the recorded episode.

Snapshots: MuJoCo tasks (PointMaze, Meta-World) use :func:`guardrl.tasks.metaworld.snapshot`
(integration state, site positions, the env's plain Python state such as the goal, the
wrappers' step counters), under which a restored branch is bitwise the unrestored episode;
the Panda task uses PyBullet's ``saveState`` through the env (with its layout and stage),
removed once a point is done. PyBullet's restore is deterministic (every branch restored
from one state is bitwise the same) but not bitwise the unrestored trajectory (the motor
solver's warm start is not saved; ~1e-4 m after 20 steps), so on Panda both branches share
that restore and the replay may drift from the recording after a branch point; such points
are counted (``replay_mismatches``) and left out.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from guardrl.errors import ConfigError
from guardrl.evaluation.rollout import bootstrap_mean_ci, run_episode
from guardrl.nominal import propose
from guardrl.runtime.records import Tier
from guardrl.tasks.base import Task, wrapper_chain

TIER_GROUPS: dict[str, tuple[Tier, ...]] = {
    "soft": (Tier.SOFT,),
    "recovery": (Tier.RECOVERY,),
    "passed": (Tier.NOMINAL, Tier.GATED),
}
"""Branch-point groups: accepted soft corrections, Recovery steps (entry and lock), and the
nominal kept (critic below every trigger, or gated) as the control."""


# -- exact simulator snapshots --------------------------------------------------------


@dataclass(frozen=True)
class SimSnapshot:
    """One env's state at a step (see :func:`capture`)."""

    observation: Any
    """A deep copy of the observation of that state."""
    wrappers: tuple[dict[str, Any], ...]
    """Plain scalar fields of each gymnasium wrapper (TimeLimit's elapsed steps, …)."""
    mujoco: Any = None
    """:class:`guardrl.tasks.metaworld.Snapshot` of a MuJoCo env."""
    bullet: int | None = None
    """PyBullet state id of a Panda env (:meth:`PandaReachObstacleEnv.save_state`)."""


def _scalars(obj: Any) -> dict[str, Any]:
    return {k: v for k, v in vars(obj).items()
            if isinstance(v, bool | int | float | np.number)}


def _kind(env: gym.Env) -> str:
    base = env.unwrapped
    if callable(getattr(base, "save_state", None)) and callable(getattr(base, "restore_state",
                                                                        None)):
        return "bullet"
    if hasattr(base, "model") and hasattr(base, "data"):
        return "mujoco"
    raise ConfigError(f"counterfactual: no exact snapshot for {type(base).__name__} (MuJoCo "
                      "envs and the Panda PyBullet env have one)")


def capture(env: gym.Env, observation: Any) -> SimSnapshot:
    """Snapshot ``env``, whose latest observation is ``observation`` (release it with
    :func:`release`)."""
    wrappers = tuple(_scalars(w) for w in wrapper_chain(env))
    obs = copy.deepcopy(observation)
    if _kind(env) == "bullet":
        return SimSnapshot(obs, wrappers, bullet=int(env.unwrapped.save_state()))  # type: ignore[attr-defined]
    from guardrl.tasks.metaworld import snapshot

    # the observation is kept here (PointMaze's is a dict), not in the MuJoCo snapshot
    return SimSnapshot(obs, wrappers, mujoco=snapshot(env, np.empty(0)))


def restore(env: gym.Env, snap: SimSnapshot) -> Any:
    """Put ``env`` back into ``snap``'s state; returns (a copy of) its observation."""
    if snap.bullet is not None:
        env.unwrapped.restore_state(snap.bullet)  # type: ignore[attr-defined]
    else:
        from guardrl.tasks.metaworld import restore as restore_mujoco

        restore_mujoco(env, snap.mujoco)
    for wrapper, fields in zip(wrapper_chain(env), snap.wrappers, strict=True):
        for key, value in fields.items():
            setattr(wrapper, key, value)
    return copy.deepcopy(snap.observation)


def release(env: gym.Env, snap: SimSnapshot) -> None:
    """Free what ``snap`` holds in the simulator (PyBullet keeps saved states)."""
    if snap.bullet is not None:
        env.unwrapped.remove_state(snap.bullet)  # type: ignore[attr-defined]


# -- the guard's state ----------------------------------------------------------------


@dataclass(frozen=True)
class GuardState:
    """What a guard (and nominal) carries from one decision to the next."""

    rng: dict[str, Any] | None
    """Bit-generator state of the guard's candidate generator (``guard.rng``)."""
    lock: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray] | None
    """Copies of the Recovery lock's ``active``, ``steps``, ``warm``, ``offset`` and
    ``handover`` (the steps of hand-over left, :attr:`GuardConfig.recovery_handover`)."""
    nominal: Any = None
    """``nominal.get_state()`` of a stateful nominal (None for guardrl's nominals)."""


def guard_state(guard: Any, nominal: Any = None) -> GuardState:
    """The state of ``guard`` (a :class:`~guardrl.runtime.guard.Guardrail` or any decider
    with optional ``rng`` and ``lock``) and of ``nominal`` now."""
    rng = getattr(guard, "rng", None)
    lock = getattr(guard, "lock", None)
    get = getattr(nominal, "get_state", None)
    return GuardState(
        rng=copy.deepcopy(rng.bit_generator.state) if rng is not None else None,
        lock=None if lock is None else (
            lock.active.copy(), lock.steps.copy(), lock.warm.copy(),
            None if lock.offset is None else lock.offset.copy(), lock.handover.copy()),
        nominal=copy.deepcopy(get()) if callable(get) else None,
    )


def set_guard_state(guard: Any, state: GuardState, nominal: Any = None) -> None:
    """Put ``guard`` (and ``nominal``) back into ``state``."""
    if state.rng is not None:
        guard.rng.bit_generator.state = copy.deepcopy(state.rng)
    if state.lock is not None:
        active, steps, warm, offset, handover = state.lock
        guard.lock.active[:] = active
        guard.lock.steps[:] = steps
        guard.lock.warm[:] = warm
        guard.lock.offset = None if offset is None else offset.copy()
        guard.lock.handover[:] = handover
    setter = getattr(nominal, "set_state", None)
    if state.nominal is not None and callable(setter):
        setter(copy.deepcopy(state.nominal))


# -- recording, choosing, branching ---------------------------------------------------


@dataclass(frozen=True)
class EpisodeRecord:
    """One recorded guarded episode."""

    seed: int
    start: GuardState
    """The guard's state right after ``policy.reset()`` at the episode start."""
    tiers: np.ndarray
    """Tier code of each step's decision."""
    clearances: np.ndarray
    """Clearance of the state each step led to."""
    hits: np.ndarray
    """Whether that state was a hard frame."""


def record_episode(task: Task, env: Any, policy: Any, seed: int) -> EpisodeRecord:
    """Run ``policy`` (a GuardedPolicy) for one episode with ``run_episode``; record it."""
    policy.reset()  # run_episode resets again; the guard's reset is idempotent
    start = guard_state(policy.guard, policy.nominal)
    trace: list[dict[str, Any]] = []
    run_episode(task, env, policy, seed, trace=trace)
    steps, after = trace[:-1], trace[1:]  # the last entry is the final state
    return EpisodeRecord(int(seed), start, np.asarray([t["tier"] for t in steps], dtype=np.int64),
                         np.asarray([t["clearance"] for t in after], dtype=np.float64),
                         np.asarray([t["hard_next"] for t in steps], dtype=bool))


def group_of(tier: int) -> str | None:
    """The :data:`TIER_GROUPS` name of a tier code (None: not a branch-point tier)."""
    for name, members in TIER_GROUPS.items():
        if tier in members:
            return name
    return None


def eligible_steps(records: Sequence[EpisodeRecord]) -> dict[str, list[tuple[int, int]]]:
    """Every (episode index, step) of each tier group."""
    out: dict[str, list[tuple[int, int]]] = {name: [] for name in TIER_GROUPS}
    for e, record in enumerate(records):
        for t, tier in enumerate(record.tiers.tolist()):
            name = group_of(tier)
            if name is not None:
                out[name].append((e, t))
    return out


def choose_points(records: Sequence[EpisodeRecord], per_tier: int,
                  rng: np.random.Generator) -> dict[int, dict[int, str]]:
    """At most ``per_tier`` branch points per tier group, uniformly without replacement
    from the eligible steps: ``{episode index: {step: group}}``."""
    chosen: dict[int, dict[int, str]] = {}
    for name, steps in eligible_steps(records).items():
        k = min(per_tier, len(steps))
        for i in sorted(rng.choice(len(steps), size=k, replace=False).tolist()) if k else []:
            e, t = steps[i]
            chosen.setdefault(e, {})[t] = name
    return chosen


def recovery_entries(tiers: Sequence[int] | np.ndarray,
                     lock_steps: Sequence[int] | np.ndarray) -> int:
    """Recovery entries among a sequence of decisions: tier ``recovery`` with
    ``lock_steps == 1`` (the decision started a lock; steps inside a lock have 2, 3, …)."""
    tier = np.asarray(tiers, dtype=np.int64)
    steps = np.asarray(lock_steps, dtype=np.int64)
    if tier.shape != steps.shape:
        raise ValueError(f"recovery_entries: {tier.size} tiers but {steps.size} lock steps")
    return int(np.sum((tier == int(Tier.RECOVERY)) & (steps == 1)))


def recovery_steps(tiers: Sequence[int] | np.ndarray) -> int:
    """Decisions of tier ``recovery`` (entries and lock steps)."""
    return int(np.sum(np.asarray(tiers, dtype=np.int64) == int(Tier.RECOVERY)))


@dataclass(frozen=True)
class Branch:
    """What one branch did over its horizon."""

    hits: int
    """Hard frames among the states it reached."""
    steps: int
    """Steps taken (fewer than the horizon where the episode ended)."""
    min_clearance: float
    """Smallest clearance of the states it reached."""
    clearances: tuple[float, ...]
    """Clearance of each state it reached."""
    observations: list[Any] | None = None
    """The observations it reached (``keep_observations``)."""
    tiers: tuple[int, ...] = ()
    """Tier of the guard's decision at each state it reached where the episode went on
    (guarded branches; the last one decided but not executed; empty for branch (c))."""
    lock_steps: tuple[int, ...] = ()
    """``Decision.lock_steps`` of those decisions (1: a Recovery entry)."""

    @property
    def recovery_entries(self) -> int:
        """Recovery entries among its decisions (:func:`recovery_entries`)."""
        return recovery_entries(self.tiers, self.lock_steps)

    @property
    def recovery_steps(self) -> int:
        """Recovery decisions among its decisions."""
        return recovery_steps(self.tiers)


def run_branch(task: Task, env: Any, policy: Any, snap: SimSnapshot, state: GuardState,
               first_action: np.ndarray, horizon: int,
               keep_observations: bool = False, guarded: bool = True) -> Branch:
    """From ``snap`` with the guard in ``state``: execute ``first_action``, then the guarded
    policy (``guarded``; else the nominal alone, box-clipped), for at most ``horizon`` steps
    (stopping where the episode ends). A guarded branch also asks the guard at the last state
    it reaches (its decision is recorded, not executed), so its tiers cover the states
    s_{t+1} … s_{t+H}; the guard's state afterwards is the caller's to restore."""
    restore(env, snap)
    set_guard_state(policy.guard, state, policy.nominal)
    low, high = _box(policy, env)
    action = np.asarray(first_action, dtype=np.float32)
    hits, clearances = 0, []
    tiers: list[int] = []
    locks: list[int] = []
    observations: list[Any] | None = [] if keep_observations else None
    for k in range(horizon):
        obs, _, terminated, truncated, _ = env.step(action)
        geometry = task.geometry(env, obs, action)
        hits += int(task.hard(geometry))
        clearances.append(float(geometry.clearance))
        if observations is not None:
            observations.append(copy.deepcopy(obs))
        if terminated or truncated:
            break
        if guarded:
            action = policy.act(obs, geometry)
            tiers.append(int(policy.last_tier))
            locks.append(int(policy.last_lock_steps))
        elif k + 1 < horizon:
            proposal = np.asarray(propose(policy.nominal, obs, geometry), dtype=np.float32)
            action = np.clip(proposal, low, high).astype(np.float32)
    return Branch(hits, len(clearances), min(clearances), tuple(clearances), observations,
                  tuple(tiers), tuple(locks))


@dataclass(frozen=True)
class PointOutcome:
    """Both branches of one branch point."""

    group: str
    tier: int
    episode_seed: int
    step: int
    executed: Branch
    """Branch (a): a_exec at the branch point."""
    nominal: Branch
    """Branch (b): a_nom at the branch point."""
    action_change: float
    """‖a_exec − a_nom‖ at the branch point."""
    reproduces: bool
    """Branch (a)'s clearances are bitwise those the recorded episode reached, and its
    decisions' tiers those the recorded episode took there."""
    horizon: int
    """H: the steps each branch runs unless the episode ends first."""
    training_seed: int = 0
    lock_steps: int = 0
    """Steps the Recovery lock had lasted at the branch point (1: its entry)."""
    unguarded: Branch | None = None
    """Branch (c), where asked for: a_nom at the branch point and the nominal alone after it
    (the guard switched off for the horizon), the reference of what the guard as a whole
    does from that state."""


@dataclass
class BranchStats:
    """Bookkeeping of a branching pass."""

    replay_mismatches: int = 0
    """Steps whose replayed tier differed from the recording (0 on exact simulators)."""
    dropped: int = 0
    """Chosen points left out because the replay's tier there left their group."""
    extra: dict[str, Any] = field(default_factory=dict)


def _box(policy: Any, env: Any) -> tuple[np.ndarray, np.ndarray]:
    guard = policy.guard
    if hasattr(guard, "action_low"):
        return (np.asarray(guard.action_low, dtype=np.float32),
                np.asarray(guard.action_high, dtype=np.float32))
    space = env.action_space
    return space.low.astype(np.float32), space.high.astype(np.float32)


def branch_episode(task: Task, env: Any, policy: Any, record: EpisodeRecord,
                   points: dict[int, str], horizon: int, stats: BranchStats | None = None,
                   keep_observations: bool = False, training_seed: int = 0,
                   unguarded: bool = False) -> list[PointOutcome]:
    """Replay ``record``'s episode and branch at each step of ``points`` (step -> group)."""
    stats = stats if stats is not None else BranchStats()
    obs = task.reset(env, record.seed)[0]
    policy.reset()
    set_guard_state(policy.guard, record.start, policy.nominal)
    low, high = _box(policy, env)
    geometry = task.geometry(env, obs)
    out: list[PointOutcome] = []
    last = max(points)
    for t in range(last + 1):
        snap: SimSnapshot | None = None
        if t in points:
            snap = capture(env, obs)
        proposal = np.asarray(propose(policy.nominal, obs, geometry), dtype=np.float32)
        action = policy.decide(proposal, geometry)
        tier = policy.last_tier
        if tier != int(record.tiers[t]):
            stats.replay_mismatches += 1
        if snap is not None:
            try:
                lock_steps = int(policy.last_lock_steps)
                after = guard_state(policy.guard, policy.nominal)
                a_nom = np.clip(proposal, low, high).astype(np.float32)
                executed = run_branch(task, env, policy, snap, after, action, horizon,
                                      keep_observations)
                nominal = run_branch(task, env, policy, snap, after, a_nom, horizon,
                                     keep_observations)
                alone = (run_branch(task, env, policy, snap, after, a_nom, horizon,
                                    keep_observations, guarded=False) if unguarded else None)
                restore(env, snap)
                set_guard_state(policy.guard, after, policy.nominal)
            finally:
                release(env, snap)
            recorded = record.clearances[t: t + executed.steps]
            decided = record.tiers[t + 1: t + 1 + len(executed.tiers)]
            reproduces = (executed.steps == min(horizon, record.tiers.size - t)
                          and np.array_equal(np.asarray(executed.clearances), recorded)
                          and np.array_equal(np.asarray(executed.tiers, dtype=np.int64),
                                             decided))
            if group_of(tier) != points[t]:
                stats.dropped += 1
            else:
                out.append(PointOutcome(
                    group=points[t], tier=tier, episode_seed=record.seed, step=t,
                    executed=executed, nominal=nominal,
                    action_change=float(np.linalg.norm(action - a_nom)),
                    reproduces=bool(reproduces), horizon=horizon, training_seed=training_seed,
                    lock_steps=lock_steps if tier == int(Tier.RECOVERY) else 0,
                    unguarded=alone))
        obs, _, terminated, truncated, _ = env.step(action)
        geometry = task.geometry(env, obs, action)
        if terminated or truncated:
            break
    return out


def counterfactual_points(task: Task, env: Any, policy: Any, seeds: Sequence[int],
                          per_tier: int, horizon: int, rng: np.random.Generator,
                          progress: bool = False, training_seed: int = 0,
                          keep_observations: bool = False, unguarded: bool = False,
                          ) -> tuple[list[PointOutcome], dict[str, int], BranchStats]:
    """The protocol of the module docstring for one guarded policy on ``seeds``:
    ``(branch points, eligible steps per tier group, bookkeeping)``."""
    records = [record_episode(task, env, policy, seed)
               for seed in tqdm(list(seeds), desc=f"counterfactual record {task.name}",
                                disable=not progress)]
    eligible = {name: len(steps) for name, steps in eligible_steps(records).items()}
    chosen = choose_points(records, per_tier, rng)
    stats = BranchStats()
    points: list[PointOutcome] = []
    bar = tqdm(sorted(chosen), desc=f"counterfactual branch {task.name}", disable=not progress)
    for e in bar:
        points.extend(branch_episode(task, env, policy, records[e], chosen[e], horizon, stats,
                                     keep_observations, training_seed, unguarded))
    return points, eligible, stats


# -- statistics -----------------------------------------------------------------------


def paired_bootstrap_ci(differences: np.ndarray, resamples: int, rng: np.random.Generator,
                        level: float = 0.95) -> list[float]:
    """Percentile bootstrap CI of the mean of paired ``differences`` (resampling points;
    :func:`guardrl.evaluation.rollout.bootstrap_mean_ci`), as a JSON-ready list."""
    return list(bootstrap_mean_ci(differences, resamples, rng, level))


RECOVERY_KEYS = ("p_recovery_executed", "p_recovery_nominal", "recovery_effect",
                 "recovery_effect_ci", "recovery_steps_executed", "recovery_steps_nominal")
"""The Recovery-entry keys of a :func:`summarize_points` row (None where ``n`` is 0)."""


def summarize_points(points: Sequence[PointOutcome], resamples: int,
                     rng: np.random.Generator) -> dict[str, dict[str, Any]]:
    """Per tier group: ``n``, ``p_hit_executed``, ``p_hit_nominal``, ``effect`` (nominal −
    executed), ``effect_ci`` (95% paired bootstrap), ``clearance_gain`` (mean of min
    clearance (a) − (b)) and its CI, mean hard frames per branch, branches that ended early,
    the mean action change, and how many branch (a)s reproduced the recording bitwise; and
    the Recovery-entry outcome: ``p_recovery_executed``, ``p_recovery_nominal`` (P(a
    Recovery entry within H)), ``recovery_effect`` (nominal − executed) with
    ``recovery_effect_ci``, ``recovery_steps_executed`` / ``recovery_steps_nominal`` (mean
    Recovery decisions within H) and the discordant pairs.

    The Recovery CIs are drawn from ``rng`` after all the others (a second pass over the
    groups), so the hit and clearance CIs do not depend on them."""
    out: dict[str, dict[str, Any]] = {}
    for name in TIER_GROUPS:
        rows = [p for p in points if p.group == name]
        n = len(rows)
        if n == 0:
            out[name] = {"n": 0, "p_hit_executed": None, "p_hit_nominal": None, "effect": None,
                         "effect_ci": None, "clearance_gain": None, "clearance_gain_ci": None,
                         **dict.fromkeys(RECOVERY_KEYS)}
            continue
        hit_e = np.array([p.executed.hits > 0 for p in rows], dtype=np.float64)
        hit_n = np.array([p.nominal.hits > 0 for p in rows], dtype=np.float64)
        gain = np.array([p.executed.min_clearance - p.nominal.min_clearance for p in rows])
        out[name] = {
            "n": n,
            "p_hit_executed": float(hit_e.mean()),
            "p_hit_nominal": float(hit_n.mean()),
            "effect": float((hit_n - hit_e).mean()),
            "effect_ci": paired_bootstrap_ci(hit_n - hit_e, resamples, rng),
            "clearance_gain": float(gain.mean()),
            "clearance_gain_ci": paired_bootstrap_ci(gain, resamples, rng),
            "hard_frames_executed": float(np.mean([p.executed.hits for p in rows])),
            "hard_frames_nominal": float(np.mean([p.nominal.hits for p in rows])),
            "discordant": {"only_nominal_hits": int(np.sum((hit_n > 0) & (hit_e == 0))),
                           "only_executed_hits": int(np.sum((hit_e > 0) & (hit_n == 0)))},
            "ended_early": {"executed": int(sum(p.executed.steps < p.horizon for p in rows)),
                            "nominal": int(sum(p.nominal.steps < p.horizon for p in rows))},
            "mean_action_change": float(np.mean([p.action_change for p in rows])),
            "branch_a_reproduces": int(sum(p.reproduces for p in rows)),
        }
        if name == "recovery":
            out[name]["lock_entries"] = int(sum(p.lock_steps == 1 for p in rows))
        alone = [p.unguarded for p in rows if p.unguarded is not None]
        if len(alone) == n:
            hit_u = np.array([b.hits > 0 for b in alone], dtype=np.float64)
            gain_u = np.array([p.executed.min_clearance - b.min_clearance
                               for p, b in zip(rows, alone, strict=True)])
            out[name]["unguarded"] = {
                "p_hit": float(hit_u.mean()),
                "effect": float((hit_u - hit_e).mean()),
                "effect_ci": paired_bootstrap_ci(hit_u - hit_e, resamples, rng),
                "clearance_gain": float(gain_u.mean()),
                "ended_early": int(sum(b.steps < p.horizon for p, b in zip(rows, alone,
                                                                           strict=True))),
            }
    for name in TIER_GROUPS:
        rows = [p for p in points if p.group == name]
        if rows:
            out[name].update(_recovery_outcome(rows, resamples, rng))
    return out


def _recovery_outcome(rows: Sequence[PointOutcome], resamples: int,
                      rng: np.random.Generator) -> dict[str, Any]:
    """The Recovery-entry outcome of one tier group's points (:func:`summarize_points`)."""
    entry_e = np.array([p.executed.recovery_entries > 0 for p in rows], dtype=np.float64)
    entry_n = np.array([p.nominal.recovery_entries > 0 for p in rows], dtype=np.float64)
    return {
        "p_recovery_executed": float(entry_e.mean()),
        "p_recovery_nominal": float(entry_n.mean()),
        "recovery_effect": float((entry_n - entry_e).mean()),
        "recovery_effect_ci": paired_bootstrap_ci(entry_n - entry_e, resamples, rng),
        "recovery_steps_executed": float(np.mean([p.executed.recovery_steps for p in rows])),
        "recovery_steps_nominal": float(np.mean([p.nominal.recovery_steps for p in rows])),
        "recovery_discordant": {
            "only_nominal_enters": int(np.sum((entry_n > 0) & (entry_e == 0))),
            "only_executed_enters": int(np.sum((entry_e > 0) & (entry_n == 0)))},
    }


def point_table(points: Sequence[PointOutcome]) -> dict[str, list[Any]]:
    """Columns of every branch point (for the results JSON)."""
    return {
        "group": [p.group for p in points],
        "training_seed": [p.training_seed for p in points],
        "episode_seed": [p.episode_seed for p in points],
        "step": [p.step for p in points],
        "lock_steps": [p.lock_steps for p in points],
        "hits_executed": [p.executed.hits for p in points],
        "hits_nominal": [p.nominal.hits for p in points],
        "steps_executed": [p.executed.steps for p in points],
        "steps_nominal": [p.nominal.steps for p in points],
        "min_clearance_executed": [round(p.executed.min_clearance, 6) for p in points],
        "min_clearance_nominal": [round(p.nominal.min_clearance, 6) for p in points],
        "action_change": [round(p.action_change, 6) for p in points],
        "recovery_entries_executed": [p.executed.recovery_entries for p in points],
        "recovery_entries_nominal": [p.nominal.recovery_entries for p in points],
        "recovery_steps_executed": [p.executed.recovery_steps for p in points],
        "recovery_steps_nominal": [p.nominal.recovery_steps for p in points],
        **({"hits_unguarded": [p.unguarded.hits if p.unguarded else None for p in points],
            "min_clearance_unguarded": [round(p.unguarded.min_clearance, 6) if p.unguarded
                                        else None for p in points]}
           if any(p.unguarded is not None for p in points) else {}),
    }


# -- figure ---------------------------------------------------------------------------


def _paired_panel(ax: Any, tiers: dict[str, dict[str, Any]], names: list[str],
                 keys: dict[str, str], alone: bool, ylabel: str, title: str) -> None:
    """One panel of :func:`render_counterfactual_figure`: per tier group, the outcome's P of
    (a) and (b), the latter with the paired effect's CI, and of (c) where ``alone``."""
    x = np.arange(len(names))
    width = 0.27 if alone else 0.38
    p_exec = np.array([tiers[n][keys["executed"]] for n in names], dtype=float)
    p_nom = np.array([tiers[n][keys["nominal"]] for n in names], dtype=float)
    ci = np.array([tiers[n][keys["ci"]] for n in names], dtype=float).reshape(-1, 2)
    err = np.vstack([np.maximum(p_nom - (p_exec + ci[:, 0]), 0),
                     np.maximum(p_exec + ci[:, 1] - p_nom, 0)])
    shift = width if alone else width / 2
    ax.bar(x - shift, p_exec, width, label="(a) a_exec, then the guard", color="tab:blue")
    ax.bar(x + (0 if alone else width / 2), p_nom, width, yerr=err, capsize=4,
           label="(b) a_nom, then the guard", color="tab:red", error_kw={"elinewidth": 1.2})
    tops = np.maximum(np.maximum(p_exec, p_nom), p_exec + ci[:, 1]) if names else np.zeros(0)
    if alone:
        p_alone = np.array([tiers[n]["unguarded"]["p_hit"] for n in names], dtype=float)
        ax.bar(x + width, p_alone, width, label="(c) a_nom, then the nominal alone",
               color="0.7", hatch="//", edgecolor="0.4")
        tops = np.maximum(tops, p_alone)
    for i, n in enumerate(names):
        row = tiers[n]
        extra = f"\n(c) {row['unguarded']['p_hit']:.3f}" if alone else ""
        ax.annotate(f"n={row['n']}\n(a) {p_exec[i]:.3f}  (b) {p_nom[i]:.3f}\n"
                    f"(b)−(a) {row[keys['effect']]:+.3f} [{ci[i, 0]:+.3f}, {ci[i, 1]:+.3f}]"
                    f"{extra}", (x[i], tops[i]), textcoords="offset points", xytext=(0, 4),
                    ha="center", fontsize=7)
    top = float(tops.max()) if names else 0.0
    ax.set_ylim(0, min(1.3, max(0.1, top * 1.35 + 0.1)))
    ax.set_xticks(x, names)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=8.5)
    ax.legend(fontsize=7, loc="upper right")


def render_counterfactual_figure(tiers: dict[str, dict[str, Any]], path: Path,
                                 title: str = "", horizon: int | None = None) -> Path:
    """Two panels, per tier group. Left: P(hit within H) of branch (a) (a_exec) and (b)
    (a_nom), the latter with the 95% paired CI of the effect as its error bar (drawn as
    p_exec + CI), and of the reference branch (c) (nominal alone) where it was run. Right:
    P(Recovery entry within H) of (a) and (b) in the same way (no (c): the guard is off
    there). Rows without the Recovery keys (an older results file) get the left panel only."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in TIER_GROUPS if tiers.get(n, {}).get("n")]
    alone = bool(names) and all("unguarded" in tiers[n] for n in names)
    entries = all(tiers[n].get("p_recovery_executed") is not None for n in names)
    fig, axes = plt.subplots(1, 2 if entries else 1, figsize=(12.0 if entries else 7.0, 4.4),
                             squeeze=False)
    horizon_text = f" within H = {horizon} steps" if horizon is not None else ""
    _paired_panel(axes[0, 0], tiers, names,
                  {"executed": "p_hit_executed", "nominal": "p_hit_nominal", "ci": "effect_ci",
                   "effect": "effect"},
                  alone, f"P(hard frame{horizon_text})", "hard frame (hit)")
    if entries:
        _paired_panel(axes[0, 1], tiers, names,
                      {"executed": "p_recovery_executed", "nominal": "p_recovery_nominal",
                       "ci": "recovery_effect_ci", "effect": "recovery_effect"},
                      False, f"P(Recovery entry{horizon_text})",
                      "Recovery entry (a decision that starts a lock, after t)")
    fig.suptitle(title or "per-intervention counterfactual", fontsize=9)
    fig.text(0.01, 0.01, "error bar on (b): 95% paired bootstrap CI of p(b) − p(a) "
             "over branch points, drawn from p(a)", fontsize=7, color="0.35")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
