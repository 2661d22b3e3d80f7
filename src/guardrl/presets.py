"""Per-task presets: every stage's default config, carrying the thesis appendix values.

One place for all of them. The CLI starts from these and overrides any field from the
command line (``guardrl collect pointmaze-large --collect.steps 50000``).

PointMaze (Tables A.1, B.1): ε_coll = ε_unsafe = 0.12, R = 0.5; critic γ_H 0.90 (the online
value; Table B.1's offline 0.99 saturates Q_H — see :func:`critic_config`),
γ_S 0.95, τ_H 0.8, τ_S 0.7, β_S 1.0, τ_ema 0.005, w_H+ 5.0, hidden 256 × 2. Label choices
the thesis leaves open (kernel shapes, H = 10, λ = 0.9, weights) are documented in
:mod:`guardrl.labels`.
"""

from __future__ import annotations

from pathlib import Path

from guardrl.critic import CriticConfig
from guardrl.data.collect import CollectConfig
from guardrl.guard import GuardConfig
from guardrl.labels import LabelConfig
from guardrl.nominal.bc import BCConfig
from guardrl.online import OnlineConfig
from guardrl.pipeline import (
    CollectStage,
    CriticStage,
    EvaluateStage,
    LatencyStage,
    NominalStage,
    OnlineStage,
    RecoveryRLStage,
    RobustnessStage,
)
from guardrl.recovery import RecoveryConfig
from guardrl.tasks import make_task

RUNS = Path("runs")
RESULTS = Path("results")


def label_config(task_name: str) -> LabelConfig:
    """Label parameters: thresholds from the task adapter, the rest from LabelConfig."""
    thresholds = make_task(task_name).thresholds
    return LabelConfig(collision_threshold=thresholds.collision,
                       unsafe_threshold=thresholds.unsafe,
                       active_range=thresholds.active_range)


def collect_stage(task_name: str) -> CollectStage:
    return CollectStage(task=task_name, run_dir=RUNS / task_name,
                        collect=CollectConfig(labels=label_config(task_name)))


def nominal_stage(task_name: str) -> NominalStage:
    return NominalStage(task=task_name, run_dir=RUNS / task_name, bc=BCConfig(),
                        results_dir=RESULTS)


def critic_config(task_name: str) -> CriticConfig:
    task = make_task(task_name)
    env = task.make_env()
    action_dim = int(env.action_space.shape[0])  # type: ignore[index]
    env.close()
    # γ_H = 0.90, the online value of Table B.2, not the offline 0.99 of Table B.1: the
    # offline critic initialises the online one and is the Recovery reference critic, and
    # with 0.99 its Q_H saturates (mean 0.93 on held-out data) so θ_H and θ_rec lose their
    # meaning; 0.90 also ranks upcoming collisions better (see the Issue 2 note).
    return CriticConfig(feature_dim=task.feature_dim, action_dim=action_dim,
                        hard_discount=0.90, soft_discount=0.95, hard_expectile=0.8,
                        soft_expectile=0.7, soft_weight=1.0, target_ema=0.005,
                        hard_positive_weight=5.0)


def critic_stage(task_name: str) -> CriticStage:
    return CriticStage(task=task_name, run_dir=RUNS / task_name,
                       critic=critic_config(task_name), results_dir=RESULTS)


def online_stage(task_name: str) -> OnlineStage:
    """Online guardrail learning: Tables B.2 (online), B.3 (guard), B.4 (Recovery)."""
    return OnlineStage(task=task_name, run_dir=RUNS / task_name, online=OnlineConfig(),
                       guard=GuardConfig(), recovery=RecoveryConfig())


MODELS_FROM = {"pointmaze-large-narrow": "pointmaze-large"}
"""Evaluation-only tasks and the task whose trained models they use zero-shot."""


def evaluate_stage(task_name: str) -> EvaluateStage:
    trained_on = MODELS_FROM.get(task_name, task_name)
    protocol = "narrow_wall" if task_name in MODELS_FROM else "guardrail"
    return EvaluateStage(task=task_name, run_dir=RUNS / trained_on, results_dir=RESULTS,
                         protocol=protocol)


def latency_stage(task_name: str) -> LatencyStage:
    return LatencyStage(task=task_name, run_dir=RUNS / task_name, results_dir=RESULTS)


def recovery_rl_stage(task_name: str) -> RecoveryRLStage:
    """Recovery RL baseline with Table C.2's values."""
    return RecoveryRLStage(task=task_name, run_dir=RUNS / task_name)


def robustness_stage(task_name: str) -> RobustnessStage:
    return RobustnessStage(task=task_name, run_dir=RUNS / MODELS_FROM.get(task_name, task_name),
                           results_dir=RESULTS)
