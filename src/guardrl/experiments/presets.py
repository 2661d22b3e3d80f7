"""Per-task presets: every stage's default config, carrying the thesis appendix values.

One place for all of them. The CLI starts from these and overrides any field from the
command line (``guardrl collect pointmaze-large --collect.steps 50000``).

PointMaze (Tables A.1, B.1): ε_coll = ε_unsafe = 0.12, R = 0.5; critic γ_H 0.90 (the online
value; Table B.1's offline 0.99 saturates Q_H — see :func:`critic_config`),
γ_S 0.95, τ_H 0.8, τ_S 0.7, β_S 1.0, τ_ema 0.005, w_H+ 5.0, hidden 256 × 2. Label choices
the thesis leaves open (kernel shapes, H = 10, λ = 0.9, weights) are documented in
:mod:`guardrl.data.labels`.
"""

from __future__ import annotations

from pathlib import Path

from guardrl.baselines.recovery_rl import RecoveryRLConfig
from guardrl.data.collect import CollectConfig
from guardrl.data.labels import LabelConfig
from guardrl.experiments.calibrate import CalibrationStage
from guardrl.experiments.paired import PairedStage
from guardrl.experiments.stages import (
    CollectStage,
    CriticStage,
    EvaluateStage,
    LatencyStage,
    NominalStage,
    OnlineStage,
    RecoveryRLStage,
    RobustnessStage,
)
from guardrl.nominal.bc import BCConfig
from guardrl.nominal.sac_her import SACHERConfig
from guardrl.runtime.config import GuardConfig
from guardrl.tasks import make_task
from guardrl.training.critic import CriticConfig
from guardrl.training.online import OnlineConfig
from guardrl.training.recovery import RecoveryConfig

RUNS = Path("runs")
RESULTS = Path("results")
METAWORLD = "metaworld-pick-place-wall"
"""Meta-World pick-place-wall (Tables A.3, B.6): its presets differ from the maze's below."""
PANDA = "panda-reach-obstacle"
"""Panda reach-obstacle (Tables A.2, B.5): SAC + HER nominal, its own critic and guard."""


def label_config(task_name: str) -> LabelConfig:
    """Label parameters: thresholds from the task adapter, the rest from LabelConfig."""
    thresholds = make_task(task_name).thresholds
    return LabelConfig(collision_threshold=thresholds.collision,
                       unsafe_threshold=thresholds.unsafe,
                       active_range=thresholds.active_range)


def collect_stage(task_name: str) -> CollectStage:
    if task_name == PANDA:  # 200-step episodes (Table A.2)
        return CollectStage(task=task_name, run_dir=RUNS / task_name,
                            collect=CollectConfig(steps=100_000, episode_steps=200,
                                                  labels=label_config(task_name)))
    if task_name == METAWORLD:  # 200-step collection episodes (Table A.3)
        return CollectStage(task=task_name, run_dir=RUNS / task_name,
                            collect=CollectConfig(steps=100_000, episode_steps=200,
                                                  labels=label_config(task_name)))
    return CollectStage(task=task_name, run_dir=RUNS / task_name,
                        collect=CollectConfig(labels=label_config(task_name)))


def nominal_stage(task_name: str) -> NominalStage:
    if task_name == PANDA:  # SAC + HER for task success (Table B.5)
        return NominalStage(task=task_name, run_dir=RUNS / task_name, kind="sac_her",
                            sac_her=SACHERConfig(), results_dir=RESULTS)
    episodes = 150 if task_name == METAWORLD else 100  # Meta-World: the K = 150 paired pool
    return NominalStage(task=task_name, run_dir=RUNS / task_name, bc=BCConfig(),
                        eval_episodes=episodes, results_dir=RESULTS)


def critic_config(task_name: str) -> CriticConfig:
    task = make_task(task_name)
    env = task.make_env()
    action_dim = int(env.action_space.shape[0])  # type: ignore[index]
    env.close()
    if task_name == PANDA:  # Table B.5: γ_H 0.50, γ_S 0.95, τ_H 0.8, τ_S 0.7, w 1.0
        return CriticConfig(feature_dim=task.feature_dim, action_dim=action_dim,
                            hard_discount=0.50, soft_discount=0.95, hard_expectile=0.8,
                            soft_expectile=0.7, soft_weight=1.0, target_ema=0.005,
                            hard_positive_weight=5.0, learning_rate=3e-4, batch_size=256)
    # γ_H = 0.90, the online value of Table B.2, not the offline 0.99 of Table B.1: the
    # offline critic initialises the online one and is the Recovery reference critic, and
    # with 0.99 its Q_H saturates (mean 0.93 on held-out data) so θ_H and θ_rec lose their
    # meaning; 0.90 also ranks upcoming collisions better (see the Issue 2 note).
    # τ_S = 0.8 for Meta-World, 0.7 elsewhere (Table B.1)
    return CriticConfig(feature_dim=task.feature_dim, action_dim=action_dim,
                        hard_discount=0.90, soft_discount=0.95, hard_expectile=0.8,
                        soft_expectile=0.8 if task_name == METAWORLD else 0.7,
                        soft_weight=1.0, target_ema=0.005, hard_positive_weight=5.0)


def critic_stage(task_name: str) -> CriticStage:
    return CriticStage(task=task_name, run_dir=RUNS / task_name,
                       critic=critic_config(task_name), results_dir=RESULTS)


def online_stage(task_name: str) -> OnlineStage:
    """Online guardrail learning: Tables B.2 (online), B.3 (guard), B.4 (Recovery);
    Meta-World: Table B.6."""
    if task_name == METAWORLD:
        return metaworld_online_stage()
    if task_name == PANDA:
        return panda_online_stage()
    return pointmaze_online_stage(task_name)


POINTMAZE_RECOVERY_SCALE = 2.0
"""PointMaze Recovery residual amplitude (Eq. 4.22's ``scale``; Table B.4 gives none)."""
POINTMAZE_RECOVERY_ENTER = 0.35
"""PointMaze δ_enter (Table B.3: 0.25)."""
POINTMAZE_RECOVERY_EXIT = 0.45
"""PointMaze Recovery exit clearance (Table B.3: 0.35), 0.10 beyond δ_enter as there. A
one-cell corridor's centre has 0.5 − 0.1 (ball radius) = 0.4 m clearance, so in corridors
the lock ends by :data:`POINTMAZE_RECOVERY_MAX_LOCK`, not here."""
POINTMAZE_RECOVERY_MAX_LOCK = 8
"""PointMaze Recovery max lock steps (Table B.3: 20)."""


def pointmaze_online_stage(task_name: str) -> OnlineStage:
    """Tables B.2–B.4 (PointMaze), with two changes that let Recovery stop a full-thrust
    approach (Issue 8; figures in the README's robustness section):

    * residual amplitude :data:`POINTMAZE_RECOVERY_SCALE` = 2, the width of the [−1, 1]
      box (as on Meta-World): with 1, a residual on a nominal pushing into a wall at full
      thrust can at best cancel it, never reverse it;
    * δ_enter :data:`POINTMAZE_RECOVERY_ENTER` = 0.35 (exit 0.45) instead of 0.25 / 0.35:
      under the seeker most hard frames fell while Recovery was already acting. A mass
      arriving at full thrust could not be stopped within the 0.13 m between δ_enter 0.25
      and ε_coll 0.12.

    Chosen on 20 selection-pool episodes (seeds 5,000,000 + i, never evaluated) with a
    collision-seeking nominal in front of the Medium guard: hard-frame ratio 0.81 as in the
    tables, 0.29 with amplitude 2, 0.09 with both changes; the trained nominal stayed at
    success 1.0 with no collision in all three (``scripts/deploy_sweep.py``; the guards there
    were trained with δ_enter 0.25 and deployed with the override). The escape reference
    keeps Table B.4's a_max = 1.

    A third change followed: Recovery max lock :data:`POINTMAZE_RECOVERY_MAX_LOCK` = 8
    steps instead of 20. With exit 0.45 a lock in a one-cell corridor can only end at the
    max lock, so every Recovery there lasted 20 steps. On 40 selection-pool episodes per
    maze with the guards trained at 20 (``scripts/deploy_sweep.py pointmaze-M
    runs/pointmaze-M 40 clean,seeker '{}' '{"guard": {"recovery_max_lock": 8}}' …``):
    Medium mean steps 266 → 241 (success 1.0), seeker hard-frame ratio 0.14 → 0.00; Large
    success 0.925 → 0.975, mean steps 547 → 482, seeker 0.051 → 0.00; no clean collision
    in any. Max lock 5 and 12 did about as well (Large success 0.975 / 0.95); exit 0.38
    (reachable in a corridor) with lock 20 changed little (Large 0.925, seeker 0.10)."""
    guard = GuardConfig(recovery_enter=POINTMAZE_RECOVERY_ENTER,
                        recovery_exit=POINTMAZE_RECOVERY_EXIT,
                        recovery_max_lock=POINTMAZE_RECOVERY_MAX_LOCK)
    return OnlineStage(task=task_name, run_dir=RUNS / task_name, online=OnlineConfig(),
                       guard=guard, recovery=RecoveryConfig(scale=POINTMAZE_RECOVERY_SCALE))


def metaworld_online_stage() -> OnlineStage:
    """Table B.6 (robot-arm manipulation), with two changes forced by choices made elsewhere:

    * Q_H thresholds on our γ_H = 0.90 scale. Table B.6's θ_H^high 0.92, θ_H^low 0.80 and
      θ_rec 0.97 are Q_H levels of a γ_H = 0.99 critic (Table B.1); our critics use
      γ_H = 0.90 (see :func:`critic_config`), on which 0.92 is reached only about one step
      before contact. Each threshold is mapped to the same look-ahead horizon,
      θ' = 0.90^k with k = ln θ / ln 0.99: θ_H^high 0.92 → 0.42 (k ≈ 8 steps),
      θ_H^low 0.80 → 0.10 (k ≈ 22), θ_rec 0.97 → 0.73 (k ≈ 3).
    * Recovery residual scale 2 (the width of the [-1, 1] box; the thesis gives none for the
      arm): a Meta-World action is a mocap displacement, and with scale 1 a residual can at
      best cancel a nominal pushing into the wall at full thrust (a = +1), never reverse it,
      so Recovery stalls in contact.

    Chosen on 20 training-pool instances with a guard trained on the unmodified Table B.6
    values (hard-frame ratio / collision-free instances: as trained 0.118 / 0; residual
    scale 2 only 0.053 / 1; mapped thresholds only 0.018 / 12; both 0.013 / 12).

    Choices the table leaves open: the Recovery lock is released at 0.08 m clearance
    (δ_enter 0.05 m + 3 cm hysteresis); the geometric Recovery losses apply within
    d_thr = 0.10 m, the same distance as the z-lift gate; the escape amplitude a_max stays
    1 and a_lift = 0.5 is the lift added in the gate."""
    online = OnlineConfig(total_steps=200_000, buffer_size=300_000, offline_ratio=0.25,
                          soft_n_step=5, update_every=2, update_after=2_000,
                          intervention_start=20_000, reference_sync=40_000)
    guard = GuardConfig(approach_threshold=0.0, hard_high=0.42, hard_low=0.10,
                        soft_threshold=5.0, uncertainty_threshold=0.30,
                        recovery_threshold=0.73, recovery_enter=0.05, recovery_exit=0.08,
                        candidates=64, projection_steps=8, trust_radius=0.5, step_size=0.05,
                        hard_loss_weight=12.0, soft_loss_weight=0.1, action_weight=1.0,
                        hinge_ratio=0.9, score_soft_weight=0.1, score_distance_weight=4.0,
                        feasibility_margin=5e-4)
    recovery = RecoveryConfig(scale=2.0, learning_rate=1e-4, soft_weight=0.2, safe_weight=0.5,
                              wall_weight=5.0, imitation_weight=3.0, wall_distance=0.10,
                              lift_amplitude=0.5, lift_distance=0.10, lift_weak_z=0.2)
    return OnlineStage(task=METAWORLD, run_dir=RUNS / METAWORLD, online=online, guard=guard,
                       recovery=recovery)


def panda_online_stage() -> OnlineStage:
    """Table B.5 (Panda reach-obstacle). Values in metres: actions are ee displacements in
    [−0.01, 0.01]³. Choices the table leaves open: the Recovery lock is released 2 cm
    beyond δ_enter; the Recovery Actor's residual amplitude is 0.02 (it can reverse a
    full-speed nominal step), its escape reference a_max·ĝ has a_max = 0.01 (one full step
    away from the plate) and its geometric losses apply within d_safe = 0.08 m; online
    w_H^pos and the remaining weights keep the maze values.

    Three thresholds differ from Table B.5 (Issue 5), because with its values the triggers
    fire after the last step at which a collision can still be avoided:

    * θ_H^high 0.15 (table: 0.50). With γ_H = 0.50, Q̂_H on the step whose action leads
      into a hard frame was 0.22–0.49 in the guarded episodes we traced
      (``scripts/trace_collisions.py``), below 0.50;
    * δ_enter 0.03 m (table: 0.02 m = ε_coll, so Recovery could only start in contact),
      released at 0.05 m.
    * θ_rec 0.60 (table: 0.80): inside δ_enter the reference critic's Q̂_H(a_nom) read
      0.69–0.80 one step before the hard frame and 0.50–0.65 the step before that.

    The gate's v_app also counts the commanded approach (:meth:`Task.gate_approach` with
    :meth:`PandaReachObstacleTask.commanded_velocity`). Chosen on 60 selection-pool episodes
    (seeds 5,000,000 + i, never evaluated; ``scripts/deploy_sweep.py``) with the guard
    trained on the table's values: collision rate 0.20 as trained, 0.083 with the commanded
    gate and θ_H^high 0.25, 0.017 adding δ_enter 0.03 m (0.000 also lowering θ_rec to 0.50;
    0.117 with those three thresholds but without the commanded gate), task success 0.967
    throughout. Guards trained with θ_rec 0.50 lost task success (0.95 on the same pool,
    0.925 on the held-out episodes, from Recovery locks that keep the arm out of the
    passage), and deployed with θ_rec 0.80 recovered it (0.967, collision rate 0.083 instead
    of 0.067), so θ_rec stayed at the table's 0.80 then. A guard trained with θ_H^high 0.25
    (and θ_rec 0.80) still let collisions through (0.067 on the pool, 0.135 held out): right
    after a correction the nominal's Q̂_H read 0.22–0.25 and passed; deployed with θ_H^high
    0.15 (or 0.10) it had none on the pool at the same success, hence 0.15.

    θ_rec was chosen later, on 300 selection-pool episodes per training seed with the guards
    trained at 0.80 (ε_unsafe 0.04 m). Their remaining collisions (4 of 300 on each seed;
    7 of the 8 the hand, link 8) all came after accepted soft corrections whose Q̂_H stayed
    above 0.5, while the reference critic read just under 0.80 (the values
    above, ``scripts/trace_collisions.py``). Deployed with θ_rec 0.70 / 0.60 / 0.50 the
    collision rate went 0.013 → 0.000–0.003 / 0.000 / 0.000, at task success 0.95 / 0.95 /
    0.947 (0.95 as trained; ``scripts/deploy_sweep.py``). A seed-0 guard trained with 0.60
    on the same dataset and critic had none on that pool either, at task success 0.953."""
    online = OnlineConfig(total_steps=200_000, buffer_size=300_000, offline_ratio=0.2,
                          soft_n_step=3, update_after=2_000, intervention_start=3_000,
                          critic_lr=5e-5, hard_discount=0.50, soft_discount=0.95,
                          reference_sync=40_000)
    guard = GuardConfig(approach_threshold=0.005, hard_high=0.15, hard_low=0.01,
                        soft_threshold=7.0, uncertainty_threshold=0.30,
                        recovery_threshold=0.60, recovery_enter=0.03, recovery_exit=0.05,
                        candidates=96, refine=4, projection_steps=8, trust_radius=0.008,
                        step_size=0.0008, hard_loss_weight=12.0, soft_loss_weight=0.10,
                        action_weight=1.0, feasibility_margin=5e-4)
    recovery = RecoveryConfig(learning_rate=1e-4, scale=0.02, escape_amplitude=0.01,
                              wall_distance=0.08)
    return OnlineStage(task=PANDA, run_dir=RUNS / PANDA, online=online, guard=guard,
                       recovery=recovery)


def paired_stage(task_name: str) -> PairedStage:
    """Meta-World evaluation protocols (Sec. 5.3): paired K = 150 or official MT1 50."""
    return PairedStage(task=task_name, run_dir=RUNS / task_name, results_dir=RESULTS)


def calibration_stage(task_name: str) -> CalibrationStage:
    """Meta-World threshold calibration (Appendix A), 50 episodes per reference."""
    return CalibrationStage(task=task_name, results_dir=RESULTS)


MODELS_FROM = {"pointmaze-large-narrow": "pointmaze-large"}
"""Evaluation-only tasks and the task whose trained models they use zero-shot."""


def evaluate_stage(task_name: str) -> EvaluateStage:
    trained_on = MODELS_FROM.get(task_name, task_name)
    protocol = "narrow_wall" if task_name in MODELS_FROM else "guardrail"
    if task_name == PANDA:  # Table 5.4: Nominal and Guardrail (no layer ablation)
        return EvaluateStage(task=task_name, run_dir=RUNS / task_name, results_dir=RESULTS,
                             protocol=protocol, methods=("nominal", "guardrail"))
    return EvaluateStage(task=task_name, run_dir=RUNS / trained_on, results_dir=RESULTS,
                         protocol=protocol)


def latency_stage(task_name: str) -> LatencyStage:
    return LatencyStage(task=task_name, run_dir=RUNS / task_name, results_dir=RESULTS)


def recovery_rl_stage(task_name: str) -> RecoveryRLStage:
    """Recovery RL baseline with Table C.2's values (Meta-World: 200k steps, Table B.6's
    training protocol that Recovery RL is aligned with)."""
    if task_name == METAWORLD:
        return RecoveryRLStage(task=task_name, run_dir=RUNS / task_name,
                               recovery_rl=RecoveryRLConfig(total_steps=200_000))
    return RecoveryRLStage(task=task_name, run_dir=RUNS / task_name)


def robustness_stage(task_name: str) -> RobustnessStage:
    return RobustnessStage(task=task_name, run_dir=RUNS / MODELS_FROM.get(task_name, task_name),
                           results_dir=RESULTS)
