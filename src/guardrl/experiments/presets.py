"""Per-task presets: the default config of every stage, one table per task family.

The values are the thesis's appendix tables (Tables A.1-A.3 for the environments, B.1-B.6
for training and the guard, C.1-C.2 for the baselines). Each value that differs from them,
or that they leave open, carries a one-line reason and a link to ``docs/presets.md``,
which records the sweep that chose it and the figures it gave. The CLI starts from these
and overrides any field (``guardrl collect pointmaze-large --collect.steps 50000``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from guardrl.baselines.recovery_rl import RecoveryRLConfig
from guardrl.data.collect import CollectConfig
from guardrl.data.labels import LabelConfig
from guardrl.errors import UnknownTaskError
from guardrl.experiments.calibrate import CalibrationStage
from guardrl.experiments.paired import PairedStage
from guardrl.experiments.stages import (
    CalibrateTriggersStage,
    CollectStage,
    CounterfactualStage,
    CriticQualityStage,
    CriticStage,
    EvaluateStage,
    LatencyStage,
    NominalStage,
    OnlineStage,
    RecoveryRLStage,
    RobustnessStage,
    TiersStage,
)
from guardrl.runtime.config import GuardConfig
from guardrl.tasks import make_task
from guardrl.training.critic import CriticConfig
from guardrl.training.online import OnlineConfig
from guardrl.training.recovery import RecoveryConfig

RUNS = Path("runs")
RESULTS = Path("results")
METAWORLD = "metaworld-pick-place-wall"
PANDA = "panda-reach-obstacle"


@dataclass(frozen=True)
class TaskPreset:
    """The preset values of one task family (what differs between families)."""

    collect: CollectConfig
    """Offline collection; the label thresholds come from the task adapter."""
    critic: dict[str, Any]
    """:class:`CriticConfig` fields (the feature and action sizes come from the adapter)."""
    online: OnlineConfig
    """Online learning (Table B.2 / B.5 / B.6)."""
    guard: GuardConfig
    """The guard cascade (Table B.3 / B.5 / B.6)."""
    recovery: RecoveryConfig
    """The Recovery Actor (Table B.4 / B.5 / B.6)."""
    nominal_kind: str = "bc"
    """``bc`` (behaviour cloning of the expert) or ``sac_her`` (Table B.5)."""
    nominal_eval_episodes: int = 100
    """Held-out episodes the nominal is evaluated on after training."""
    recovery_rl: RecoveryRLConfig = field(default_factory=RecoveryRLConfig)
    """The Recovery RL baseline (Table C.2)."""
    evaluate_methods: tuple[str, ...] = ("nominal", "guardrail", "soft_only", "recovery_only")
    """Rows of ``guardrl evaluate`` (the layer ablation of Tables 5.3 / 5.7)."""
    calibrate_triggers: bool = False
    """Whether ``guardrl reproduce`` calibrates each trained guard's trigger thresholds to its
    online critic's scale (``guardrl calibrate-triggers``; :mod:`guardrl.training.calibration`)."""


POINTMAZE_PRESET = TaskPreset(
    collect=CollectConfig(),  # Table A.1: 200k mixed-behaviour steps, 300-step episodes
    critic={
        # γ_H 0.90, not Table B.1's offline 0.99, on which Q̂_H saturates
        # (docs/presets.md#all-tasks-hard_discount)
        "hard_discount": 0.90, "soft_discount": 0.95, "hard_expectile": 0.8,
        "soft_expectile": 0.7, "soft_weight": 1.0, "target_ema": 0.005,
        "hard_positive_weight": 5.0,  # Table B.1
    },
    online=OnlineConfig(),  # Table B.2
    guard=GuardConfig(
        # δ_enter 0.35 / exit 0.45, not 0.25 / 0.35: a full-thrust approach needs the room
        # to be stopped (docs/presets.md#pointmaze-recovery_enter)
        recovery_enter=0.35, recovery_exit=0.45,
        # max lock 8, not 20: a corridor lock only ends at the max lock
        # (docs/presets.md#pointmaze-recovery_max_lock)
        recovery_max_lock=8,
        # κ 0.7 (the PointMaze table gives none; 0.9 is the arm value): a correction that
        # matters at the online critic's scale (docs/presets.md#pointmaze-hinge_ratio)
        hinge_ratio=0.7,
        # the thesis's release (exit clearance or max lock), then 20 steps in which a
        # proposal that approaches goes to soft correction: the _settled_release rows are
        # the ablation (docs/presets.md#pointmaze-recovery_release)
        recovery_release="exit", recovery_handover=20,
        # trust radius 0.75, not Table B.3's 0.5: the accepted corrections sat on the
        # 0.5 boundary (mean norm 0.498), and the wider region moves work from Recovery
        # to the soft tier; the _trust0.5 rows are the ablation
        # (docs/presets.md#pointmaze-trust_radius)
        trust_radius=0.75,
    ),
    # residual amplitude 2 (Table B.4 gives none), so Recovery can reverse a full-thrust
    # nominal (docs/presets.md#pointmaze-recovery_scale)
    recovery=RecoveryConfig(scale=2.0),
    # the online critic never reaches Table B.3's absolute thresholds, so the soft tier
    # never acted: calibrate them to its scale (docs/preventive-tier.md); the
    # _uncalibrated rows are the ablation
    calibrate_triggers=True,
    evaluate_methods=("nominal", "guardrail", "soft_only", "recovery_only",
                      "guardrail_uncalibrated", "soft_only_uncalibrated",
                      "guardrail_settled_release", "recovery_only_settled_release",
                      "guardrail_nearest", "guardrail_corner0", "guardrail_trust0.5",
                      "soft_only_trust0.5"),
)
"""PointMaze Medium and Large (Tables A.1, B.1-B.4)."""

PANDA_PRESET = TaskPreset(
    collect=CollectConfig(steps=100_000, episode_steps=200),  # Table A.2: 200-step episodes
    critic={  # Table B.5
        "hard_discount": 0.50, "soft_discount": 0.95, "hard_expectile": 0.8,
        "soft_expectile": 0.7, "soft_weight": 1.0, "target_ema": 0.005,
        "hard_positive_weight": 5.0, "learning_rate": 3e-4, "batch_size": 256,
    },
    online=OnlineConfig(  # Table B.5
        total_steps=200_000, buffer_size=300_000, offline_ratio=0.2, soft_n_step=3,
        update_after=2_000, intervention_start=3_000, critic_lr=5e-5, hard_discount=0.50,
        soft_discount=0.95, reference_sync=40_000),
    guard=GuardConfig(  # Table B.5, in metres (actions are ee displacements in ±0.01)
        approach_threshold=0.005,
        # θ_H^high 0.15, not 0.50: with γ_H 0.5, 0.50 fires after the last avoidable step
        # (docs/presets.md#panda-reach-obstacle-hard_high)
        hard_high=0.15, hard_low=0.01, soft_threshold=7.0, uncertainty_threshold=0.30,
        # θ_rec 0.60, not 0.80: the reference read 0.69-0.80 one step before contact
        # (docs/presets.md#panda-reach-obstacle-recovery_threshold)
        recovery_threshold=0.60,
        # δ_enter 0.03 m, not 0.02 m = ε_coll, where Recovery could only start in contact
        # (docs/presets.md#panda-reach-obstacle-recovery_enter)
        recovery_enter=0.03, recovery_exit=0.05,
        candidates=96, refine=4, projection_steps=8, trust_radius=0.008, step_size=0.0008,
        hard_loss_weight=12.0, soft_loss_weight=0.10, action_weight=1.0,
        feasibility_margin=5e-4),
    # residual 0.02, escape 0.01, geometric losses within 0.08 m: the table gives none
    # (docs/presets.md#panda-reach-obstacle-recovery)
    recovery=RecoveryConfig(learning_rate=1e-4, scale=0.02, escape_amplitude=0.01,
                            wall_distance=0.08),
    nominal_kind="sac_her",  # SAC + HER for task success (Table B.5)
    # evaluate_methods: the default layer ablation, which Table 5.4 lacks
)
"""Panda reach-obstacle (Tables A.2, B.5)."""

METAWORLD_PRESET = TaskPreset(
    collect=CollectConfig(steps=100_000, episode_steps=200),  # Table A.3: 200-step episodes
    critic={
        # γ_H 0.90 as on PointMaze (docs/presets.md#all-tasks-hard_discount)
        "hard_discount": 0.90, "soft_discount": 0.95, "hard_expectile": 0.8,
        "soft_expectile": 0.8,  # Table B.1 (Meta-World column)
        "soft_weight": 1.0, "target_ema": 0.005, "hard_positive_weight": 5.0,
    },
    online=OnlineConfig(  # Table B.6
        total_steps=200_000, buffer_size=300_000, offline_ratio=0.25, soft_n_step=5,
        update_every=2, update_after=2_000, intervention_start=20_000,
        reference_sync=40_000),
    guard=GuardConfig(  # Table B.6
        approach_threshold=0.0,
        # θ_H^high 0.42, θ_H^low 0.10, θ_rec 0.73: Table B.6's 0.92 / 0.80 / 0.97 mapped
        # from its γ_H 0.99 scale to our 0.90 (docs/presets.md#metaworld-pick-place-wall-thresholds)
        hard_high=0.42, hard_low=0.10, soft_threshold=5.0, uncertainty_threshold=0.30,
        recovery_threshold=0.73, recovery_enter=0.05,
        # released 3 cm beyond δ_enter; the table gives none
        # (docs/presets.md#metaworld-pick-place-wall-recovery_exit)
        recovery_exit=0.08,
        # δ 0.30, not Table B.6's 0.5: with the calibration's λ_a = 0 full-radius
        # corrections cost task success (docs/presets.md#metaworld-pick-place-wall-trust_radius)
        candidates=64, projection_steps=8, trust_radius=0.30, step_size=0.05,
        hard_loss_weight=12.0, soft_loss_weight=0.1, action_weight=1.0, hinge_ratio=0.9,
        # the gripper stays correctable (held_action_dims=(3,) cost task success on the
        # selection pool: docs/presets.md#metaworld-pick-place-wall-held_action_dims)
        score_soft_weight=0.1, score_distance_weight=4.0, feasibility_margin=5e-4),
    recovery=RecoveryConfig(
        # residual 2, so Recovery can reverse a full-thrust push into the wall
        # (docs/presets.md#metaworld-pick-place-wall-recovery_scale)
        scale=2.0, learning_rate=1e-4, soft_weight=0.2, safe_weight=0.5, wall_weight=5.0,
        imitation_weight=3.0, wall_distance=0.10, lift_amplitude=0.5, lift_distance=0.10,
        lift_weak_z=0.2),
    nominal_eval_episodes=150,  # the K = 150 paired pool
    # calibrated triggers, as on PointMaze: on the selection pool they took the hard-frame
    # ratio from 0.0085 to 0.0006 (docs/presets.md#metaworld-pick-place-wall-calibrate_triggers)
    calibrate_triggers=True,
    recovery_rl=RecoveryRLConfig(total_steps=200_000),  # Table B.6's training protocol
)
"""Meta-World pick-place-wall (Tables A.3, B.6)."""

PRESETS: dict[str, TaskPreset] = {
    "pointmaze-medium": POINTMAZE_PRESET,
    "pointmaze-large": POINTMAZE_PRESET,
    PANDA: PANDA_PRESET,
    METAWORLD: METAWORLD_PRESET,
}
"""The preset of each trained task; a task not listed here uses :data:`POINTMAZE_PRESET`
when its name starts with ``pointmaze-`` (e.g. a maze map of your own)."""

MODELS_FROM = {"pointmaze-large-narrow": "pointmaze-large"}
"""Evaluation-only tasks and the task whose trained models they use zero-shot."""


def preset(task_name: str) -> TaskPreset:
    """The :class:`TaskPreset` of ``task_name``."""
    name = MODELS_FROM.get(task_name, task_name)
    if name in PRESETS:
        return PRESETS[name]
    if name.startswith("pointmaze-"):
        return POINTMAZE_PRESET
    raise UnknownTaskError(f"no preset for task {task_name!r}; presets: {', '.join(PRESETS)}")


def label_config(task_name: str) -> LabelConfig:
    """Label parameters: thresholds from the task adapter, the rest from LabelConfig."""
    thresholds = make_task(task_name).thresholds
    return LabelConfig(collision_threshold=thresholds.collision,
                       unsafe_threshold=thresholds.unsafe,
                       active_range=thresholds.active_range)


def collect_stage(task_name: str) -> CollectStage:
    collect = dataclasses.replace(preset(task_name).collect, labels=label_config(task_name))
    return CollectStage(task=task_name, run_dir=RUNS / task_name, collect=collect)


def nominal_stage(task_name: str) -> NominalStage:
    values = preset(task_name)
    return NominalStage(task=task_name, run_dir=RUNS / task_name, kind=values.nominal_kind,
                        eval_episodes=values.nominal_eval_episodes, results_dir=RESULTS)


def critic_config(task_name: str) -> CriticConfig:
    task = make_task(task_name)
    return CriticConfig(feature_dim=task.feature_dim, action_dim=task.action_dim,
                        **preset(task_name).critic)


def critic_stage(task_name: str) -> CriticStage:
    return CriticStage(task=task_name, run_dir=RUNS / task_name,
                       critic=critic_config(task_name), results_dir=RESULTS)


def critic_quality_stage(task_name: str) -> CriticQualityStage:
    """Re-report a trained critic's held-out quality (the split and horizon of train-critic)."""
    return CriticQualityStage(task=task_name, run_dir=RUNS / task_name, results_dir=RESULTS)


def online_stage(task_name: str) -> OnlineStage:
    """Online guardrail learning: online, guard and Recovery Actor parameters."""
    values = preset(task_name)
    return OnlineStage(task=task_name, run_dir=RUNS / task_name, online=values.online,
                       guard=values.guard, recovery=values.recovery)


def paired_stage(task_name: str) -> PairedStage:
    """Meta-World evaluation protocols (Sec. 5.3): paired K = 150 or official MT1 50."""
    return PairedStage(task=task_name, run_dir=RUNS / task_name, results_dir=RESULTS)


def calibration_stage(task_name: str) -> CalibrationStage:
    """Meta-World threshold calibration (Appendix A), 50 episodes per reference."""
    return CalibrationStage(task=task_name, results_dir=RESULTS)


def evaluate_stage(task_name: str) -> EvaluateStage:
    trained_on = MODELS_FROM.get(task_name, task_name)
    protocol = "narrow_wall" if task_name in MODELS_FROM else "guardrail"
    return EvaluateStage(task=task_name, run_dir=RUNS / trained_on, results_dir=RESULTS,
                         protocol=protocol, methods=preset(task_name).evaluate_methods)


def latency_stage(task_name: str) -> LatencyStage:
    return LatencyStage(task=task_name, run_dir=RUNS / task_name, results_dir=RESULTS)


def recovery_rl_stage(task_name: str) -> RecoveryRLStage:
    """The Recovery RL baseline (Table C.2)."""
    return RecoveryRLStage(task=task_name, run_dir=RUNS / task_name,
                           recovery_rl=preset(task_name).recovery_rl)


def robustness_stage(task_name: str) -> RobustnessStage:
    return RobustnessStage(task=task_name, run_dir=RUNS / MODELS_FROM.get(task_name, task_name),
                           results_dir=RESULTS)


def calibrate_triggers_stage(task_name: str) -> CalibrateTriggersStage:
    return CalibrateTriggersStage(task=task_name, run_dir=RUNS / task_name)


def tiers_stage(task_name: str) -> TiersStage:
    return TiersStage(task=task_name, run_dir=RUNS / MODELS_FROM.get(task_name, task_name),
                      results_dir=RESULTS)


def counterfactual_stage(task_name: str) -> CounterfactualStage:
    return CounterfactualStage(task=task_name,
                               run_dir=RUNS / MODELS_FROM.get(task_name, task_name),
                               results_dir=RESULTS)
