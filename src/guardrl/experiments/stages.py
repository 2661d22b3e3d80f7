"""One frozen config dataclass per pipeline stage; its fields are the CLI flags of
``guardrl STAGE TASK``."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from guardrl.baselines.recovery_rl import RecoveryRLConfig
from guardrl.data.collect import CollectConfig
from guardrl.errors import ConfigError
from guardrl.nominal.bc import (
    BCConfig,
)
from guardrl.nominal.sac_her import SACHERConfig
from guardrl.runtime.config import VARIANTS, GuardConfig
from guardrl.training.critic import (
    CriticConfig,
)
from guardrl.training.online import OnlineConfig
from guardrl.training.recovery import RecoveryConfig


@dataclass(frozen=True)
class CollectStage:
    """``guardrl collect TASK``: mixed-behaviour offline data with hard/soft labels."""

    task: str
    """Task name (``guardrl tasks`` lists them)."""
    run_dir: Path
    """Run folder; the dataset goes to ``run_dir/dataset``."""
    collect: CollectConfig = field(default_factory=CollectConfig)
    """Collection and label parameters."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class NominalStage:
    """``guardrl train-nominal TASK``: train the nominal (behaviour cloning of the expert,
    or SAC + HER for task success), freeze it, evaluate it."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; the actor goes to ``run_dir/nominal/actor.pt``."""
    bc: BCConfig = field(default_factory=BCConfig)
    """Behaviour-cloning parameters (``kind = bc``)."""
    kind: str = "bc"
    """How the nominal is trained: ``bc`` (PointMaze, Meta-World) or ``sac_her`` (Panda,
    Table B.5)."""
    sac_her: SACHERConfig = field(default_factory=SACHERConfig)
    """SAC + HER parameters (``kind = sac_her``)."""
    eval_episodes: int = 100
    """Held-out evaluation episodes (0 skips evaluation)."""
    results_dir: Path | None = None
    """Where to write ``<task>/nominal.json`` + ``.md`` (None: only the run folder)."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class CriticStage:
    """``guardrl train-critic TASK``: offline IQL-style critic, then held-out quality."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; reads ``run_dir/dataset``, writes ``run_dir/critic/``."""
    critic: CriticConfig
    """Critic architecture and training parameters (Table B.1)."""
    holdout_fraction: float = 0.2
    """Fraction of episodes held out for the quality report."""
    event_horizon: int = 5
    """K: the quality event is 'a hard frame among s_t … s_{t+K}'."""
    shuffled_control: bool = True
    """Also train on shuffled labels, as a sanity floor for the quality figures."""
    results_dir: Path | None = None
    """Where to write ``<task>/critic_quality.json`` + ``.md`` (None: only the run folder)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ConfigError(
                f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}"
            )
        if self.event_horizon < 0:
            raise ConfigError(f"event_horizon must be ≥ 0, got {self.event_horizon}")


@dataclass(frozen=True)
class CriticQualityStage:
    """``guardrl critic-quality TASK``: re-report the held-out quality of an already
    trained offline critic (and its shuffled-label control) without retraining it.

    Loads ``run_dir/critic/critic.pt`` (and ``shuffled.pt`` if present), splits
    ``run_dir/dataset`` exactly as ``guardrl train-critic`` did (the checkpoint's seed, the
    holdout fraction and event horizon recorded in ``run_dir/critic/config.json``, else
    the train-critic preset's), and rewrites ``run_dir/critic/quality.json``."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; reads ``run_dir/dataset`` and ``run_dir/critic/`` (critic.pt, shuffled.pt,
    config.json), rewrites ``run_dir/critic/quality.json``."""
    results_dir: Path | None = None
    """Where to write ``<task>/critic_quality.json`` + ``.md`` (None: only the run folder)."""


@dataclass(frozen=True)
class OnlineStage:
    """``guardrl train-guard TASK``: online guardrail learning from the offline critic."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; reads dataset/, nominal/, critic/; writes ``online/seed<seed>/``."""
    online: OnlineConfig
    """Online learning parameters (Table B.2)."""
    guard: GuardConfig
    """Guard cascade parameters (Table B.3)."""
    recovery: RecoveryConfig
    """Recovery Actor parameters (Table B.4)."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class EvaluateStage:
    """``guardrl evaluate TASK``: Nominal and each guard variant on identical held-out seeds."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with nominal/ and online/seed<k>/ for each training seed."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Online-training seeds to evaluate (mean and std over them)."""
    episodes: int = 100
    """Held-out evaluation episodes per training seed (the same seeds for every method)."""
    methods: tuple[str, ...] = ("nominal", "guardrail", "soft_only", "recovery_only")
    """Rows to evaluate: nominal and any of the guard variants."""
    results_dir: Path | None = None
    """Where to write ``<task>/<protocol>.json`` + ``.md`` + figures (None: run folder only)."""
    protocol: str = "guardrail"
    """Name of the results file (``guardrail``, ``narrow_wall``, ``perturbed``, …)."""
    perturb: bool = False
    """Velocity-perturbation stress test (Sec. 5.1.2.2): forced pushes toward the nearest
    wall, with 10-step post-perturbation survival reported as ``survival_10``."""
    nominal: Path | None = None
    """The nominal of every row instead of the run folder's ``nominal/actor.pt``: a
    Stable-Baselines3 model (``.zip``) or a guardrl nominal checkpoint (docs/nominal.md).
    The results file is then ``<protocol>_<file stem>.json``."""
    nominal_algo: str | None = None
    """Algorithm of a ``.zip`` nominal (SAC, TD3, DDPG, PPO, A2C); None: read from the zip."""
    pool: str = "evaluation"
    """Episode seeds: ``evaluation`` (the held-out seeds every result reports) or
    ``selection`` (the selection pool, for choosing a setting before it is reported)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if self.pool not in ("evaluation", "selection"):
            raise ConfigError(f"evaluate: pool must be 'evaluation' or 'selection', got "
                              f"{self.pool!r}")
        if self.nominal_algo is not None and (
                self.nominal is None or Path(self.nominal).suffix != ".zip"):
            raise ConfigError("evaluate: nominal_algo names the algorithm of a "
                              "Stable-Baselines3 --nominal MODEL.zip; give that too")
        unknown = [m for m in self.methods if m not in ("nominal", "dwa", *VARIANTS)
                   and split_method(m)[0] not in VARIANTS
                   and not _is_recovery_rl(m)]
        if unknown:
            raise ConfigError(f"unknown methods {sorted(unknown)}; choose from nominal, dwa, "
                              f"{', '.join(VARIANTS)} (each also as <variant>_uncalibrated or "
                              f"<variant>_exit_release), "
                              "recovery_rl, recovery_rl_eps<x>")
        if self.episodes < 1 or not self.training_seeds:
            raise ConfigError("evaluate needs episodes ≥ 1 and at least one training seed")


UNCALIBRATED = "_uncalibrated"
"""Suffix of a results row that deploys a variant with its trained (thesis) thresholds,
ignoring its ``triggers.json`` (:data:`guardrl.experiments.artifacts.TRIGGERS_FILE`): the
ablation row of the trigger calibration."""

EXIT_RELEASE = "_exit_release"
"""Suffix of a results row that deploys a variant with the thesis's Recovery release
(``recovery_release="exit"``): the ablation row of the ``"settled"`` release."""

HANDOVER = "_handover"
"""Row suffix: deploy with :attr:`GuardConfig.recovery_handover` = :data:`HANDOVER_STEPS`."""
HANDOVER_STEPS = 20
"""Hand-over length of the ``_handover`` rows: on Panda's selection pool (300 episodes, 3
guards) 5 / 10 / 20 steps gave 5 / 5 / 4 episodes with more than 3 Recovery entries,
against 12 without (``scripts/tier_funnel.py compare ... --suite handover``)."""

LONG_LOCK = "_lock20"
"""Row suffix: deploy with a Recovery lock of at most 20 steps (``recovery_max_lock``), the
last bound behind the release rule (PointMaze's preset has 8)."""

ALL_DIMS = "_all_dims"
"""Row suffix: deploy with a soft correction that may move every action component
(``held_action_dims=()``, the thesis), for a guard whose config holds some."""

VALUED_SUFFIXES: dict[str, str] = {
    "trust": "trust_radius",
    "corner": "corner_clearance",
}
"""Row suffixes ``_<name><value>`` that deploy with one guard field set to the value:
``_trust<δ>`` the trust radius δ (``trust_radius``), e.g. ``_trust0.25`` (a smaller
correction than Meta-World's preset 0.30) or ``_trust0.5`` (Table B.3's value on PointMaze,
whose preset widens it to 0.75); ``_corner<c>`` the corner view within clearance c
(``corner_clearance``, docs/robustness.md#corner-view), e.g. ``_corner0.45``."""

VALUED_SUFFIX = re.compile(r"_(" + "|".join(VALUED_SUFFIXES) + r")(\d+(?:\.\d+)?)$")
"""The pattern of :data:`VALUED_SUFFIXES`."""

SETTLED_RELEASE = "_settled_release"
"""Row suffix: deploy with the motion-and-risk Recovery release (``recovery_release=
"settled"``, PointMaze's preset) on a task whose preset releases at the exit clearance."""

NEAREST_OBSTACLE = "_nearest"
"""Row suffix: deploy reading the nearest obstacle only (``obstacle_lookahead=0``, Sec. 4.2),
for a task whose guard reads the imminent one (PointMaze)."""

ROW_DEPLOYS: dict[str, dict[str, dict[str, Any]]] = {
    EXIT_RELEASE: {"guard": {"recovery_release": "exit"}},
    HANDOVER: {"guard": {"recovery_handover": HANDOVER_STEPS}},
    LONG_LOCK: {"guard": {"recovery_max_lock": 20}},
    ALL_DIMS: {"guard": {"held_action_dims": ()}},
    SETTLED_RELEASE: {"guard": {"recovery_release": "settled"}},
    NEAREST_OBSTACLE: {"guard": {"obstacle_lookahead": 0.0}},
}
"""Row-name suffixes that deploy a trained guard with config overrides (one ablation each);
:data:`VALUED_SUFFIXES` are the ones with a value in them."""


def split_method(method: str) -> tuple[str, bool, dict[str, dict[str, Any]]]:
    """``(variant, calibrated, deploy)`` of a guard row name such as
    ``soft_only_uncalibrated`` or ``guardrail_exit_release`` (suffixes combine)."""
    calibrated = True
    deploy: dict[str, dict[str, Any]] = {}
    stripped = True
    while stripped:
        stripped = False
        if method.endswith(UNCALIBRATED):
            method, calibrated, stripped = method.removesuffix(UNCALIBRATED), False, True
        for suffix, overrides in ROW_DEPLOYS.items():
            if method.endswith(suffix):
                method, stripped = method.removesuffix(suffix), True
                deploy = merge_deploys(overrides, deploy)
        valued = VALUED_SUFFIX.search(method)
        if valued is not None:
            method, stripped = method[: valued.start()], True
            field = VALUED_SUFFIXES[valued.group(1)]
            deploy = merge_deploys({"guard": {field: float(valued.group(2))}}, deploy)
    return method, calibrated, deploy


def merge_deploys(base: dict[str, dict[str, Any]] | None,
                  top: dict[str, dict[str, Any]] | None) -> dict[str, dict[str, Any]]:
    """Deployment overrides ``{"guard": {...}, "recovery": {...}}`` of ``top`` over ``base``."""
    base, top = base or {}, top or {}
    return {part: {**base.get(part, {}), **top.get(part, {})} for part in {*base, *top}}


def _is_recovery_rl(method: str) -> bool:
    if method == "recovery_rl":
        return True
    if method.startswith("recovery_rl_eps"):
        try:
            return 0.0 <= float(method.removeprefix("recovery_rl_eps")) <= 1.0
        except ValueError:
            return False
    return False


@dataclass(frozen=True)
class LatencyStage:
    """``guardrl bench-latency TASK``: per-decision wall time of a trained guard, one thread."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with a trained guard in ``online/seed<training_seed>/``."""
    training_seed: int = 0
    """Which trained guard to time."""
    states: int = 10000
    """Guard inputs recorded from a guarded evaluation (held-out seeds) to decide on (the
    deployed guard's max is taken over all of them)."""
    reference_states: int = 300
    """States of the forced soft path also decided by the torch-autograd reference path."""
    batch_sizes: tuple[int, ...] = (1, 16, 64, 256)
    """Numbers N of environments decided in one ``decide_batch`` call (throughput)."""
    results_dir: Path | None = None
    """Where results go: ``<task>/latency.json`` + ``.md`` (None: print only)."""
    json: bool = False
    """Write ``latency.json`` + ``.md`` at the top of ``results_dir`` instead (the figure the
    README quotes for the real-time budget)."""
    cold_start: bool = True
    """Also time the first decision of each tier in fresh processes that load the guard's
    bundle (``cold_start_us``, ``load_seconds``; about 2 s per process)."""

    def __post_init__(self) -> None:
        if self.states < 1 or self.reference_states < 0:
            raise ConfigError(f"states must be >= 1 and reference_states >= 0, got "
                              f"{self.states} and {self.reference_states}")
        if not self.batch_sizes or min(self.batch_sizes) < 1:
            raise ConfigError(f"batch_sizes must be >= 1, got {self.batch_sizes}")


@dataclass(frozen=True)
class ReproduceStage:
    """``guardrl reproduce TASK``: every stage from data collection to figures, resumable.

    Stages whose artifacts already exist are skipped; an interrupted online run resumes
    from its checkpoint. Budgets default to the presets (the thesis's values).
    """

    task: str
    """Task name."""
    run_dir: Path
    """Run folder for every stage's artifacts."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Online-training seeds."""
    online_steps: int = 100_000
    """Online interaction steps per training seed (Table B.2: 100,000)."""
    nominal_steps: int | None = None
    """SAC + HER training steps of an RL-trained nominal (None: the preset's, Table B.5)."""
    episodes: int = 100
    """Held-out evaluation episodes per training seed."""
    recovery_rl_steps: int | None = None
    """Online steps of the Recovery RL baseline where reproduce trains it (Meta-World;
    None: the preset's)."""
    results_dir: Path = Path("results")
    """Where the results JSON, tables and figures go."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class RecoveryRLStage:
    """``guardrl train-recovery-rl TASK``: the Recovery RL baseline (Table C.2), resumable."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder; reads dataset/ and nominal/, writes ``recovery_rl/seed<seed>/``."""
    recovery_rl: RecoveryRLConfig = field(default_factory=RecoveryRLConfig)
    """Recovery RL parameters (Table C.2)."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class RobustnessStage:
    """``guardrl robustness TASK``: Nominal vs Guardrail under sensor/actuator faults and
    compromised nominals (collision-seeking, random, 20% of episodes hijacked)."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with nominal/, critic/ and online/seed<training_seed>/."""
    results_dir: Path = Path("results")
    """Where ``<task>/robustness.json`` + ``.md`` + ``.png`` go."""
    training_seed: int = 0
    """Which trained guard to test."""
    episodes: int = 100
    """Held-out episodes per condition (the same seeds for every condition and method)."""
    progress: bool = True
    """Show progress bars."""




@dataclass(frozen=True)
class CalibrateTriggersStage:
    """``guardrl calibrate-triggers TASK``: the soft-correction thresholds of a trained guard
    on its online critic's scale, from selection-pool rollouts (never evaluation episodes)."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with ``online/seed<training_seed>/``; writes its ``triggers.json``."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Trained guards to calibrate."""
    episodes: int = 40
    """Selection-pool episodes rolled out with each guard as trained."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if self.episodes < 1 or not self.training_seeds:
            raise ConfigError("calibrate-triggers needs episodes >= 1 and a training seed")


@dataclass(frozen=True)
class TiersStage:
    """``guardrl tiers TASK``: the tier funnel of trained guards on held-out episodes
    (tier shares, trigger rates, acceptance, what each tier changes, where it first acts)."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with nominal/, critic/ and online/seed<k>/ for each training seed."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Trained guards to record."""
    episodes: int = 30
    """Held-out evaluation episodes per training seed and method."""
    methods: tuple[str, ...] = ("guardrail", "guardrail_uncalibrated")
    """Guard rows to record (variants of ``VARIANTS``, optionally ``_uncalibrated``)."""
    results_dir: Path | None = None
    """Where ``<task>/tiers.json`` goes (None: the run folder)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        bad = [m for m in self.methods if split_method(m)[0] not in VARIANTS]
        if bad or self.episodes < 1 or not self.training_seeds:
            raise ConfigError(f"tiers needs guard variants ({', '.join(VARIANTS)}, optionally "
                              f"_uncalibrated or _exit_release), episodes >= 1 and a training "
                              f"seed; got {bad}")


@dataclass(frozen=True)
class CounterfactualStage:
    """``guardrl counterfactual TASK``: per-intervention counterfactuals of a trained guard on
    held-out episodes. At sampled steps of each tier (soft correction, Recovery, nominal
    passed as the control) the simulator is snapshotted and the episode continued twice with
    the same guard and noise, executing a_exec or a_nom at that step; reports P(hard frame
    within H) and P(Recovery entry within H) of both branches, their paired differences with
    bootstrap CIs, the Recovery steps within H, and the clearance gain
    (:mod:`guardrl.evaluation.counterfactual`)."""

    task: str
    """Task name."""
    run_dir: Path
    """Run folder with nominal/, critic/ and online/seed<k>/ for each training seed."""
    training_seeds: tuple[int, ...] = (0,)
    """Trained guards to branch (points are pooled over them)."""
    episodes: int = 20
    """Held-out evaluation episodes per training seed."""
    per_tier: int = 100
    """Most branch points per tier and training seed, drawn uniformly from eligible steps."""
    horizon: int = 20
    """H: steps each branch runs (fewer where the episode ends first)."""
    method: str = "guardrail"
    """Guard variant, calibrated where triggers.json exists (``<variant>_uncalibrated``: not)."""
    unguarded: bool = True
    """Also run the reference branch (c): a_nom at the point, then the nominal alone."""
    bootstrap: int = 10_000
    """Bootstrap resamples of the 95% paired CIs."""
    seed: int = 0
    """Seed of the branch-point sampling and of the bootstrap."""
    results_dir: Path | None = None
    """Where ``<task>/counterfactual.json`` + ``.png`` go (None: ``run_dir/evaluation``)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if split_method(self.method)[0] not in VARIANTS:
            raise ConfigError(f"counterfactual method must be a guard variant "
                              f"({', '.join(VARIANTS)}, optionally _uncalibrated or "
                              f"_exit_release), got {self.method!r}")
        if not self.training_seeds:
            raise ConfigError("counterfactual needs at least one training seed")
        for name in ("episodes", "per_tier", "horizon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"counterfactual {name} must be an integer >= 1, got "
                                  f"{value!r}")
        if isinstance(self.bootstrap, bool) or not isinstance(self.bootstrap, int) \
                or self.bootstrap < 100:
            raise ConfigError(f"counterfactual bootstrap must be an integer >= 100, got "
                              f"{self.bootstrap!r}")
