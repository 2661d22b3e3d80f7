"""Why the soft-correction tier of a trained guard stays inert: the tier funnel and its causes.

Runs the committed guard of ``RUN/online/seed<k>`` (online critic, Recovery Actor and
``guard.json``, with the offline critic ``RUN/critic/critic.pt`` as the reference critic of
Recovery, Eq. 4.13) on selection-pool episodes only (``guardrl.seeds.SELECTION_SEED_BASE``
+ i; ``--seed-base`` may move within that pool, never into the evaluation seeds). Every
subcommand writes its JSON and figures into ``--out`` (default ``runs/tier_funnel/``);
``--prefix`` names the files of one funnel run (``records.npz``, ``funnel.json``, ...).

* ``funnel TASK RUN EPISODES``: per decision, the tier, the triggers C1/C2/C3 (Eqs.
  4.14-4.17), acceptance (Eq. 4.21), the online critic's Q̂_H / Q̂_S / û_H at a_nom, the
  reference critic's Q̂_H / Q̂_S at a_nom, d_obs and v_app. Prints and writes the funnel
  (tier shares, trigger rates, acceptance, Recovery locks), the horizon profile (median
  critic readings k steps before each collision's first hard frame against the realised
  γ_H^k, where the run has collisions: Soft-only) and figures. ``--branches`` also rolls
  out, from every gate-passing state within 0.5 m of a wall, on a restored MuJoCo state,
  MC_N (a_nom, then the nominal alone: the nominal's true Q_H) and MC_G (a_nom, then the
  guard: the fixed point of the policy-consistent hard target) over 60 steps
  (γ_H^k of the first hard state). ``--deploy`` applies deployment-only GuardConfig
  overrides (a name of :data:`DEPLOYS` or JSON); ``--baseline FUNNEL_JSON`` draws that
  run's funnel next to this one's.
* ``forced``: at the recorded states where the reference critic reads Q̂_H^ref(a_nom) >=
  0.5, forces one soft correction (the latency benchmark's forced ``soft`` path: no gate,
  no Recovery, θ_H = 0) for the trained search weights and for changed weights / trust
  region, and compares the Q̂_H drop Δ_F with ε_F and with the best of 4096 uniform
  trust-region samples; also MC_N of a_nom, a_rec and a_soft as the first action.
* ``targets``: the online learner's 1-step hard target y_H = c + (1-c) γ_H
  Q̂_H,tgt(s', a') on the recorded transitions, with a' the replayed guard action at s'
  (``decide_batch``, no lock, as ``training/online.py``) and with a' = a_nom(s').
* ``calibrate``: trigger thresholds on the online critic's scale from a ``--branches``
  funnel: the quantile map θ' = F_online⁻¹(F_ref(θ)) over the decisions that passed the
  gate (lock steps included; this gave :data:`R1`), the same map as the pipeline's
  calibrate-triggers stage computes it (lock steps left out), the mean MC_N per critic bin
  (both critics) and the recall of online thresholds.
* ``compare TASK RUN EPISODES``: the guard as trained vs deployment-only changes on the
  same episodes (collision rate, accepted soft corrections and Recovery steps per
  episode, mean steps); ``--suite`` picks rows of :data:`SUITES` or ``--specs`` a JSON list.

The analysis of the committed PointMaze Medium guard (``docs/preventive-tier.md``)::

    export OMP_NUM_THREADS=1
    python scripts/tier_funnel.py funnel pointmaze-medium artifacts/pointmaze-medium 40 \\
        --branches
    python scripts/tier_funnel.py funnel pointmaze-medium artifacts/pointmaze-medium 40 \\
        --variant soft_only --prefix softonly_ --label "Soft-only, as trained"
    python scripts/tier_funnel.py funnel pointmaze-medium artifacts/pointmaze-medium 40 \\
        --deploy r1r2 --prefix remedy_ --label "R1 + λ_S=λ_a=0" \\
        --baseline runs/tier_funnel/funnel.json
    python scripts/tier_funnel.py forced
    python scripts/tier_funnel.py targets
    python scripts/tier_funnel.py calibrate
    python scripts/tier_funnel.py compare pointmaze-medium artifacts/pointmaze-medium 100 \\
        --seed-base 5000100 --suite deploy
    python scripts/tier_funnel.py compare pointmaze-medium artifacts/pointmaze-medium 100 \\
        --seed-base 5000100 --suite remedies
    python scripts/tier_funnel.py compare pointmaze-medium artifacts/pointmaze-medium 100 \\
        --seed-base 5000100 --suite seeker
    python scripts/tier_funnel.py compare pointmaze-medium artifacts/pointmaze-medium 100 \\
        --seed-base 5000100 --suite pipeline
    python scripts/tier_funnel.py compare pointmaze-medium artifacts/pointmaze-medium 60 \\
        --seed-base 5000040 --suite development

Seeds 5,000,000-039 are the funnel and calibration set, 5,000,040-099 the development set
(choosing among configs), 5,000,100-199 the verification set.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from _run import add_run_arguments, open_run

from guardrl.evaluation.faults import CollisionSeeker
from guardrl.evaluation.latency import forced_config
from guardrl.evaluation.rollout import GuardedPolicy, run_episode, summarize
from guardrl.experiments.artifacts import load_guard, online_dir
from guardrl.nominal import propose
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import Tier
from guardrl.runtime.rules import accept_correction, sample_trust_region
from guardrl.runtime.step import guarded_step
from guardrl.seeds import SELECTION_SEED_BASE, STRIDE
from guardrl.training.calibration import calibrate_triggers

GAMMA_H = 0.90
"""γ_H of the online and the offline critic (the PointMaze preset)."""
HORIZON = 60
"""Steps of a branch rollout (γ_H^60 ≈ 0.002)."""
PROBE_CLEARANCE = 0.5
"""Branch rollouts start at gate-passing states with d_obs below this (m)."""
TIER_NAMES = {int(t): t.label for t in Tier}

R1 = {"hard_high": 0.080, "hard_low": 0.059, "soft_threshold": 3.32}
"""θ_H^high, θ_H^low, θ_S on the online critic's scale (``calibrate``, seeds 5,000,000-039)."""
R1_PIPELINE = {"hard_high": 0.0804915651679039, "hard_low": 0.0585113950073719,
               "soft_threshold": 3.248220443725586}
"""The same map as the calibrate-triggers stage of ``guardrl reproduce``
(``guardrl.training.calibration``) computes it on the same decisions
(``calibrate``'s ``pipeline_calibrate_triggers``: lock steps left out)."""
R2 = {"soft_loss_weight": 0.0, "action_weight": 0.0}
"""λ_S = λ_a = 0 in the refinement loss (Eq. 4.20)."""
DEPLOYS: dict[str, dict[str, Any] | None] = {
    "trained": None,
    "r1": {"guard": R1},
    "r1r2": {"guard": {**R1, **R2}},
    "r1r2-kappa0.5": {"guard": {**R1, **R2, "hinge_ratio": 0.5}},
    "r1r2-kappa0.5-rec0.55": {"guard": {**R1, **R2, "hinge_ratio": 0.5,
                                        "recovery_threshold": 0.55}},
    "r2-kappa0.5": {"guard": {**R2, "hinge_ratio": 0.5}},
    "r2": {"guard": R2},
    "pipeline": {"guard": {**R1_PIPELINE, **R2}},
    "r1-enter0.25": {"guard": {**R1, "recovery_enter": 0.25, "recovery_exit": 0.35}},
    "kappa0.7": {"guard": {"hinge_ratio": 0.7}},
    "kappa0.5": {"guard": {"hinge_ratio": 0.5}},
    "settled": {"guard": {"recovery_release": "settled"}},
    "kappa0.7-settled": {"guard": {"hinge_ratio": 0.7, "recovery_release": "settled"}},
}
"""Named deployment-only overrides (``load_guard``'s ``deploy``)."""


def _row(name: str, variant: str, deploy: str = "trained", proposer: str = "nominal",
         soft_critic: str = "online", calibrated: bool = False) -> dict[str, Any]:
    return {"name": name, "variant": variant, "deploy": deploy, "proposer": proposer,
            "soft_critic": soft_critic, "calibrated": calibrated}


def _guard(**fields: Any) -> str:
    """A deployment override of guard fields, as ``compare`` reads it (JSON)."""
    return json.dumps({"guard": fields})


SUITES: dict[str, list[dict[str, Any]]] = {
    "deploy": [
        _row("nominal", "nominal"),
        _row("Full, as trained", "guardrail"),
        _row("Full + R1 + λ_S=λ_a=0", "guardrail", "r1r2"),
        _row("Soft-only, as trained", "soft_only"),
        _row("Soft-only + R1 + λ_S=λ_a=0", "soft_only", "r1r2"),
    ],
    "remedies": [
        _row("nominal", "nominal"),
        _row("Full, as trained", "guardrail"),
        _row("Full + R1", "guardrail", "r1"),
        _row("Full + R1 + λ_S=λ_a=0", "guardrail", "r1r2"),
        _row("Full + R1 + λ_S=λ_a=0 + κ 0.5", "guardrail", "r1r2-kappa0.5"),
        _row("Full + R1 + λ_S=λ_a=0 + κ 0.5 + θ_rec 0.55", "guardrail",
             "r1r2-kappa0.5-rec0.55"),
        _row("Soft-only, as trained", "soft_only"),
        _row("Soft-only + R1", "soft_only", "r1"),
        _row("Soft-only + R1 + λ_S=λ_a=0", "soft_only", "r1r2"),
        _row("Soft-only + R1 + λ_S=λ_a=0 + κ 0.5", "soft_only", "r1r2-kappa0.5"),
        _row("Soft-only + λ_S=λ_a=0 + κ 0.5, trained thresholds", "soft_only", "r2-kappa0.5"),
    ],
    "seeker": [
        _row("seeker: Full, as trained", "guardrail", proposer="seeker"),
        _row("seeker: Full + R1", "guardrail", "r1", "seeker"),
        _row("seeker: Full + R1 + λ_S=λ_a=0", "guardrail", "r1r2", "seeker"),
        _row("seeker: Full + R1 + λ_S=λ_a=0 + κ 0.5", "guardrail", "r1r2-kappa0.5", "seeker"),
        _row("seeker: Full + R1 + λ_S=λ_a=0 + κ 0.5 + θ_rec 0.55", "guardrail",
             "r1r2-kappa0.5-rec0.55", "seeker"),
    ],
    "pipeline": [
        _row("Full + calibrate-triggers thresholds + λ_S=λ_a=0", "guardrail", "pipeline"),
        _row("Soft-only + calibrate-triggers thresholds + λ_S=λ_a=0", "soft_only", "pipeline"),
        _row("seeker: Full + calibrate-triggers thresholds + λ_S=λ_a=0", "guardrail",
             "pipeline", "seeker"),
    ],
    "development": [
        _row("Full + R1", "guardrail", "r1"),
        _row("Full + R1, δ_enter 0.25 / exit 0.35", "guardrail", "r1-enter0.25"),
        _row("Full, soft tier on the reference critic", "guardrail", soft_critic="reference"),
        _row("Soft-only, soft tier on the reference critic, λ_S=λ_a=0", "soft_only", "r2",
             soft_critic="reference"),
    ],
    # κ (the hinge ratio of Eq. 4.20, which the PointMaze table leaves open) on the
    # guards of guardrl reproduce, with their calibrate-triggers thresholds
    "kappa": [
        _row("nominal", "nominal"),
        _row("Recovery-only", "recovery_only", calibrated=True),
        *(row for kappa in ("0.9", "0.7", "0.5") for row in (
            _row(f"Full, calibrated, κ {kappa}", "guardrail",
                 "trained" if kappa == "0.9" else f"kappa{kappa}", calibrated=True),
            _row(f"Soft-only, calibrated, κ {kappa}", "soft_only",
                 "trained" if kappa == "0.9" else f"kappa{kappa}", calibrated=True),
            _row(f"seeker: Full, calibrated, κ {kappa}", "guardrail",
                 "trained" if kappa == "0.9" else f"kappa{kappa}", "seeker",
                 calibrated=True))),
    ],
    # the same levers on an arm (Meta-World, Panda): trained thresholds unless calibrated
    "arm": [
        _row("nominal", "nominal"),
        _row("Recovery-only", "recovery_only"),
        _row("Recovery-only, settled release", "recovery_only", "settled"),
        _row("Soft-only", "soft_only"),
        _row("Full, as trained", "guardrail"),
        _row("Full, κ 0.7", "guardrail", "kappa0.7"),
        _row("Full, settled release", "guardrail", "settled"),
        _row("Full, κ 0.7, settled release", "guardrail", "kappa0.7-settled"),
        _row("Full, calibrated", "guardrail", calibrated=True),
        _row("Soft-only, calibrated", "soft_only", calibrated=True),
        _row("Full, calibrated, κ 0.7, settled release", "guardrail", "kappa0.7-settled",
             calibrated=True),
        _row("seeker: Full, as trained", "guardrail", proposer="seeker"),
        _row("seeker: Full, κ 0.7, settled release", "guardrail", "kappa0.7-settled", "seeker"),
    ],
    # Meta-World's held gripper (GuardConfig.held_action_dims) against correcting it too
    "held": [
        _row("Full, calibrated", "guardrail", calibrated=True),
        _row("Full, calibrated, every component", "guardrail",
             '{"guard": {"held_action_dims": []}}', calibrated=True),
        _row("Soft-only, calibrated", "soft_only", calibrated=True),
        _row("Soft-only, calibrated, every component", "soft_only",
             '{"guard": {"held_action_dims": []}}', calibrated=True),
    ],
    # what a calibrated correction costs the task on Meta-World: the refinement loss's
    # λ_a / λ_S (the calibration zeroes them), the trust radius, the held gripper
    "arm-refine": [
        _row("Full, calibrated (λ_S = λ_a = 0)", "guardrail",
             '{"guard": {"held_action_dims": []}}', calibrated=True),
        _row("Full, calibrated, λ_a = 1", "guardrail",
             '{"guard": {"held_action_dims": [], "action_weight": 1.0}}', calibrated=True),
        _row("Full, calibrated, λ_a = 1, λ_S = 0.1 (Table B.6)", "guardrail",
             '{"guard": {"held_action_dims": [], "action_weight": 1.0, '
             '"soft_loss_weight": 0.1}}', calibrated=True),
        _row("Full, calibrated, gripper held, λ_a = 1", "guardrail",
             '{"guard": {"held_action_dims": [3], "action_weight": 1.0}}', calibrated=True),
        _row("Full, calibrated, δ 0.25", "guardrail",
             '{"guard": {"held_action_dims": [], "trust_radius": 0.25}}', calibrated=True),
        _row("Soft-only, calibrated, λ_a = 1", "soft_only",
             '{"guard": {"held_action_dims": [], "action_weight": 1.0}}', calibrated=True),
    ],
    # the trust radius around Meta-World's δ 0.25 (the preset until 7c1ea5d): task success vs
    # Recovery steps
    "arm-radius": [
        _row("Recovery-only", "recovery_only"),
        _row("Full, calibrated, δ 0.25 (preset)", "guardrail", calibrated=True),
        _row("Full, calibrated, δ 0.30", "guardrail", _guard(trust_radius=0.30),
             calibrated=True),
        _row("Full, calibrated, δ 0.35", "guardrail", _guard(trust_radius=0.35),
             calibrated=True),
        _row("Full, calibrated, δ 0.5", "guardrail", _guard(trust_radius=0.5),
             calibrated=True),
    ],
    # wider radii and the settled release around Meta-World's preset δ 0.30
    "arm-radius-wide": [
        _row("Recovery-only", "recovery_only"),
        _row("Full, calibrated, δ 0.30 (preset)", "guardrail", calibrated=True),
        _row("Full, calibrated, δ 0.35", "guardrail", _guard(trust_radius=0.35),
             calibrated=True),
        _row("Full, calibrated, δ 0.40", "guardrail", _guard(trust_radius=0.40),
             calibrated=True),
        _row("Full, calibrated, settled release", "guardrail", "settled", calibrated=True),
        _row("Recovery-only, settled release", "recovery_only", "settled"),
    ],
    # what Full's extra steps on PointMaze come from (the trust radius, the score's distance
    # weight w_d, the Recovery lock) on the guards of guardrl reproduce, calibrated
    "maze-steps": [
        _row("nominal", "nominal"),
        _row("Recovery-only", "recovery_only", calibrated=True),
        _row("Soft-only (preset)", "soft_only", calibrated=True),
        _row("Full (preset)", "guardrail", calibrated=True),
        _row("Full, δ 0.40", "guardrail", _guard(trust_radius=0.40), calibrated=True),
        _row("Full, δ 0.30", "guardrail", _guard(trust_radius=0.30), calibrated=True),
        _row("Soft-only, δ 0.40", "soft_only", _guard(trust_radius=0.40),
             calibrated=True),
        _row("Full, w_d 8", "guardrail", _guard(score_distance_weight=8.0),
             calibrated=True),
        _row("Full, max lock 6", "guardrail", _guard(recovery_max_lock=6),
             calibrated=True),
    ],
    # the guards trained with the settled release (Meta-World's variant cell settled-40000)
    # against the same guards deployed with the thesis's exit release
    "arm-release": [
        _row("Recovery-only, as trained", "recovery_only"),
        _row("Full, calibrated, as trained", "guardrail", calibrated=True),
        _row("Recovery-only, exit release", "recovery_only",
             _guard(recovery_release="exit")),
        _row("Full, calibrated, exit release", "guardrail",
             _guard(recovery_release="exit"), calibrated=True),
    ],
    "arm-seeker": [
        _row("seeker: Full, calibrated", "guardrail", proposer="seeker", calibrated=True),
        _row("seeker: Recovery-only", "recovery_only", proposer="seeker"),
    ],
    # the hand-over to soft correction after a released lock (GuardConfig.recovery_handover)
    "handover": [
        {**_row("Full, as trained", "guardrail"), "deploy": {}},
        *({**_row(f"Full, hand-over {n}", "guardrail"),
           "deploy": {"guard": {"recovery_handover": n}}} for n in (5, 10, 20)),
    ],
    # longer hand-overs and a higher release clearance against the bounces N = 20 leaves
    "handover-long": [
        *({**_row(f"Full, hand-over {n}", "guardrail"),
           "deploy": {"guard": {"recovery_handover": n}}} for n in (20, 40, 80)),
        {**_row("Full, exit 0.07", "guardrail"), "deploy": {"guard": {"recovery_exit": 0.07}}},
        {**_row("Full, hand-over 20, exit 0.07", "guardrail"),
         "deploy": {"guard": {"recovery_handover": 20, "recovery_exit": 0.07}}},
    ],
    # the settled release (no fixed count) with and without the hand-over, on the arms
    "handover-settled": [
        {**_row("Full, settled release", "guardrail"),
         "deploy": {"guard": {"recovery_release": "settled"}}},
        {**_row("Full, settled release, hand-over 20", "guardrail"),
         "deploy": {"guard": {"recovery_release": "settled", "recovery_handover": 20}}},
    ],
    "handover-calibrated": [  # the same on a preset with calibrate_triggers (PointMaze)
        {**_row("Full, calibrated", "guardrail", calibrated=True), "deploy": {}},
        *({**_row(f"Full, calibrated, hand-over {n}", "guardrail", calibrated=True),
           "deploy": {"guard": {"recovery_handover": n}}} for n in (5, 10, 20)),
    ],
    # the "settled" Recovery release (GuardConfig.recovery_release) on the same guards
    "release": [
        _row("nominal", "nominal"),
        _row("Recovery-only", "recovery_only", calibrated=True),
        _row("Recovery-only, settled release", "recovery_only", "settled", calibrated=True),
        _row("Full, calibrated, κ 0.7", "guardrail", "kappa0.7", calibrated=True),
        _row("Full, calibrated, κ 0.7, settled release", "guardrail", "kappa0.7-settled",
             calibrated=True),
        _row("seeker: Full, calibrated, κ 0.7, settled release", "guardrail",
             "kappa0.7-settled", "seeker", calibrated=True),
        _row("seeker: Recovery-only, settled release", "recovery_only", "settled", "seeker",
             calibrated=True),
    ],
}
"""Rows of ``compare``: a guard variant (or ``nominal``: the proposer alone), a name of
:data:`DEPLOYS` and the proposer (``nominal`` or the robustness suite's ``seeker``)."""


def emit(obj: Any) -> None:
    """Print a line of progress or a JSON result."""
    text = obj if isinstance(obj, str) else json.dumps(obj, indent=1)
    print(text, flush=True)  # noqa: T201


# ---------------------------------------------------------------------------------------
# The run: task, env, nominal and guards
# ---------------------------------------------------------------------------------------


class Run(NamedTuple):
    args: argparse.Namespace
    task: Any
    env: Any
    low: np.ndarray
    high: np.ndarray
    nominal: Any


def open_analysis_run(args: argparse.Namespace) -> Run:
    return Run(args, *open_run(args))


def deploy_overrides(spec: str) -> dict[str, Any] | None:
    """A name of :data:`DEPLOYS` or a JSON ``{"guard": {...}, "recovery": {...}}``."""
    if spec in DEPLOYS:
        return DEPLOYS[spec]
    return json.loads(spec)


def guard_for(run: Run, variant: str = "guardrail", deploy: dict[str, Any] | None = None,
              soft_critic: str = "online", calibrated: bool = False) -> Guardrail:
    """The committed guard as ``load_guard`` builds it, with its trained thresholds (a
    ``triggers.json`` of the calibrate-triggers stage is ignored unless ``calibrated``;
    ``deploy`` sets any thresholds explicitly, on top of the calibrated ones);
    ``soft_critic="reference"`` lets the soft tier read the offline critic too (a load
    change, no retraining)."""
    a = run.args
    g = load_guard(run.task.name, online_dir(a.run_dir, a.training_seed),
                   a.run_dir / "critic" / "critic.pt", variant, run.low, run.high, deploy,
                   calibrated=calibrated)
    if soft_critic == "reference":
        g = Guardrail(g.reference, g.config, run.low, run.high, recovery=g.recovery,
                      reference=g.reference)
    return g


def check_selection_pool(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[int]:
    seeds = [args.seed_base + i for i in range(args.episodes)]
    if seeds[0] < SELECTION_SEED_BASE or seeds[-1] >= SELECTION_SEED_BASE + STRIDE:
        parser.error(f"seeds {seeds[0]}..{seeds[-1]} leave the selection pool "
                     f"[{SELECTION_SEED_BASE}, {SELECTION_SEED_BASE + STRIDE})")
    return seeds


# ---------------------------------------------------------------------------------------
# Branch rollouts on a restored MuJoCo state (PointMaze: qpos, qvel; the goal is fixed)
# ---------------------------------------------------------------------------------------


def snapshot(env: Any) -> tuple[np.ndarray, ...]:
    d = env.unwrapped.point_env.data
    return (d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy(), np.array(d.time))


def restore(env: Any, snap: tuple[np.ndarray, ...]) -> dict[str, np.ndarray]:
    pe = env.unwrapped.point_env
    qpos, qvel, warm, t = snap
    pe.set_state(qpos, qvel)
    pe.data.qacc_warmstart[:] = warm
    pe.data.time = float(t)
    obs = np.concatenate([pe.data.qpos, pe.data.qvel]).ravel()
    return {"observation": obs.copy(), "achieved_goal": obs[:2].copy(),
            "desired_goal": env.unwrapped.goal.copy()}


def branch(run: Run, first: np.ndarray, guard: Guardrail | None) -> tuple[float, int]:
    """From the current state: execute ``first``, then the nominal (``guard`` None) or the
    guarded nominal (fresh lock). Returns (γ_H^k, k) of the first hard state s_{t+k}, k >= 1,
    or (0, -1) if none within :data:`HORIZON` steps or at success. The caller restores."""
    task, env, base = run.task, run.env, run.env.unwrapped
    if guard is not None:
        guard.reset()
    action = first
    for k in range(1, HORIZON + 1):
        obs, _, terminated, _, _ = base.step(np.asarray(action, dtype=np.float32))
        geom = task.geometry(env, obs, action)
        if task.hard(geom):
            return GAMMA_H**k, k
        if terminated:
            return 0.0, -1
        a_nom = propose(run.nominal, obs, geom)
        action = a_nom if guard is None else guarded_step(task, guard, geom, a_nom).action
    return 0.0, -1


def mc_from_record(run: Run, r: dict[str, np.ndarray], i: int, first: np.ndarray) -> float:
    """MC_N of executing ``first`` at recorded state ``i``, then the nominal alone."""
    run.task.reset(run.env, int(r["seed"][i]))  # the episode's maze and goal
    zero = np.zeros_like(run.env.unwrapped.point_env.data.qacc_warmstart)
    restore(run.env, (r["qpos"][i], r["qvel"][i], zero, np.array(0.0)))
    return branch(run, first, None)[0]


# ---------------------------------------------------------------------------------------
# funnel
# ---------------------------------------------------------------------------------------

COLUMNS = ("episode", "seed", "t", "clearance", "approach", "tier", "lock_steps", "c1", "c2",
           "c3", "accepted", "qh_on", "qs_on", "u_on", "qh_ref", "qs_ref", "qh_after",
           "dist_exec", "hard_next", "mc_nom", "k_nom", "mc_guard", "k_guard", "features",
           "nominal", "qpos", "qvel")


def record(run: Run, guard: Guardrail, seeds: list[int], branch_guard: Guardrail | None,
           ) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """Roll out the guarded nominal on ``seeds`` and record every decision (:data:`COLUMNS`)."""
    task, env = run.task, run.env
    cols: dict[str, list[Any]] = {k: [] for k in COLUMNS}
    episodes = []
    for e, seed in enumerate(seeds):
        obs, _ = task.reset(env, seed)
        guard.reset()
        geom = task.geometry(env, obs)
        ep = {"seed": seed, "success": False, "collisions": 0, "steps": 0, "soft_accepted": 0,
              "recovery_steps": 0}
        for t in range(task.max_episode_steps):
            feat = task.features(geom)
            a_nom = np.asarray(propose(run.nominal, obs, geom), dtype=np.float32)
            app = float(task.gate_approach(geom.approach_speed, geom.away, a_nom))
            qh, qs, u = (x[0] for x in guard.critic.evaluate_pairs(feat[None], a_nom[None]))
            rh, rs, _ = (x[0] for x in guard.reference.evaluate_pairs(feat[None], a_nom[None]))
            mc_n = mc_g = math.nan
            k_n = k_g = -2
            if (branch_guard is not None and geom.clearance < PROBE_CLEARANCE
                    and app > guard.config.approach_threshold):
                snap = snapshot(env)
                mc_n, k_n = branch(run, a_nom, None)
                restore(env, snap)
                mc_g, k_g = branch(run, a_nom, branch_guard)
                restore(env, snap)
            data = env.unwrapped.point_env.data
            values = {"episode": e, "seed": seed, "t": t, "clearance": float(geom.clearance),
                      "approach": app, "qh_on": qh, "qs_on": qs, "u_on": u, "qh_ref": rh,
                      "qs_ref": rs, "mc_nom": mc_n, "k_nom": k_n, "mc_guard": mc_g,
                      "k_guard": k_g, "features": feat, "nominal": a_nom,
                      "qpos": data.qpos.copy(), "qvel": data.qvel.copy()}
            action, d, *_ = guarded_step(task, guard, geom, a_nom, feat)
            obs, _, terminated, truncated, info = env.step(action)
            geom = task.geometry(env, obs, action)
            hard = task.hard(geom)
            values.update(tier=int(d.tier), lock_steps=d.lock_steps, c1=d.triggers.c1,
                          c2=d.triggers.c2, c3=d.triggers.c3, accepted=d.accepted,
                          qh_after=d.hard_risk_after, hard_next=hard,
                          dist_exec=float(np.linalg.norm(action - a_nom)))
            for k, v in values.items():
                cols[k].append(v)
            ep["collisions"] += hard
            ep["soft_accepted"] += d.tier == Tier.SOFT
            ep["recovery_steps"] += d.tier == Tier.RECOVERY
            ep["steps"] += 1
            ep["success"] = ep["success"] or task.is_success(info)
            if terminated or truncated:
                break
        episodes.append({k: (bool(v) if k == "success" else int(v)) for k, v in ep.items()})
        emit(f"  episode {e} seed {seed}: steps {ep['steps']} collisions {ep['collisions']} "
             f"soft {ep['soft_accepted']} recovery {ep['recovery_steps']}")
    return {k: np.asarray(v) for k, v in cols.items()}, episodes


def quantiles(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return {"n": 0}
    q = np.percentile(x, [5, 25, 50, 75, 95])
    return {"n": int(x.size), "p5": round(q[0], 4), "p25": round(q[1], 4),
            "median": round(q[2], 4), "p75": round(q[3], 4), "p95": round(q[4], 4),
            "max": round(float(x.max()), 4), "mean": round(float(x.mean()), 4)}


def recovery_locks(r: dict[str, np.ndarray]) -> dict[str, Any]:
    """Recovery locks: entries (lock step 1), their length and the clearance at entry."""
    rec = r["tier"] == int(Tier.RECOVERY)
    entries = np.flatnonzero(rec & (r["lock_steps"] == 1))
    lengths = []
    for i in entries:
        j = i
        while (j + 1 < rec.size and rec[j + 1] and r["lock_steps"][j + 1] > 1
               and r["episode"][j + 1] == r["episode"][i]):
            j += 1
        lengths.append(int(r["lock_steps"][j]))
    clr = r["clearance"][entries]
    return {"locks": int(entries.size),
            "per_episode": round(entries.size / (int(r["episode"].max()) + 1), 3),
            "length_histogram": {str(k): lengths.count(k) for k in sorted(set(lengths))},
            "clearance_at_entry": quantiles(clr),
            "share_entries_below_0.25": round(float(np.mean(clr < 0.25)), 3) if clr.size
            else None}


def lag_profile(r: dict[str, np.ndarray], collision: float) -> list[dict[str, Any]]:
    """Median critic readings k steps before the first hard frame of each collision event;
    the realised value there is exactly γ_H^k."""
    hard = r["clearance"] <= collision
    e = r["episode"]
    first = np.flatnonzero(hard & np.r_[True, ~hard[:-1]])
    rows = []
    for lag in (1, 2, 3, 4, 5, 6, 8, 10, 12, 15):
        idx = first - lag
        ok = idx >= 0
        idx, f = idx[ok], first[ok]
        idx = idx[(e[idx] == e[f]) & ~hard[idx]]
        if idx.size == 0:
            continue
        rows.append({"k": lag, "n": int(idx.size), "gamma^k": round(GAMMA_H**lag, 3),
                     "online_median": round(float(np.median(r["qh_on"][idx])), 3),
                     "ref_median": round(float(np.median(r["qh_ref"][idx])), 3),
                     "online_ge_0.4": round(float(np.mean(r["qh_on"][idx] >= 0.4)), 3),
                     "clearance_median": round(float(np.median(r["clearance"][idx])), 3)})
    return rows


def funnel_summary(r: dict[str, np.ndarray], episodes: list[dict[str, Any]],
                   cfg: GuardConfig, collision: float) -> dict[str, Any]:
    tiers = r["tier"]
    n = tiers.size
    soft, rejected = tiers == int(Tier.SOFT), tiers == int(Tier.SOFT_REJECTED)
    rec = tiers == int(Tier.RECOVERY)
    ev = tiers != int(Tier.GATED)  # the critic was evaluated (gate passed)
    danger = r["qh_ref"] >= 0.5
    out: dict[str, Any] = {
        "decisions": int(n), "episodes": len(episodes),
        "tier_share": {TIER_NAMES[k]: float(np.mean(tiers == k))
                       for k in sorted(set(tiers.tolist()))},
        "gate_pass": float(np.mean(ev)),
        "trigger_rate_of_all": {"C1": float(r["c1"].mean()), "C2": float(r["c2"].mean()),
                                "C3": float(r["c3"].mean()),
                                "any": float((r["c1"] | r["c2"] | r["c3"]).mean())},
        "soft_tier_decisions": int((soft | rejected).sum()),
        "soft_accepted": int(soft.sum()),
        "acceptance_rate": float(soft.sum() / max(1, (soft | rejected).sum())),
        "recovery_steps": int(rec.sum()),
        "per_episode": {k: float(np.mean([e[k] for e in episodes]))
                        for k in ("collisions", "steps", "soft_accepted", "recovery_steps")},
        "collision_rate": float(np.mean([e["collisions"] > 0 for e in episodes])),
        "recovery_locks": recovery_locks(r),
        "ref_danger_states": int(danger.sum()),
        "online_qh_at_ref_danger": quantiles(r["qh_on"][danger]),
        "online_qh_at_recovery": quantiles(r["qh_on"][rec]),
        "ref_qh_at_recovery": quantiles(r["qh_ref"][rec]),
        "online_qh_all_gate_pass": quantiles(r["qh_on"][ev]),
        "ref_qh_all_gate_pass": quantiles(r["qh_ref"][ev]),
        "online_qh_gate_pass_not_recovery_max": float(np.max(r["qh_on"][ev & ~rec]))
        if np.any(ev & ~rec) else None,
        "online_qh_max": float(np.max(r["qh_on"])),
        "online_qs_all": quantiles(r["qs_on"]),
        "ref_qs_all": quantiles(r["qs_ref"]),
        "online_u_max": float(np.max(r["u_on"])),
        # trigger rates had the soft tier seen every gate-passing state (trained thresholds)
        "if_soft_tier_saw_every_gate_pass": {
            "C1": float(np.mean(r["qh_on"][ev] >= cfg.hard_high)),
            "C2": float(np.mean((r["qh_on"][ev] >= cfg.hard_low)
                                & (r["qs_on"][ev] >= cfg.soft_threshold))),
            "C3": float(np.mean(r["u_on"][ev] >= cfg.uncertainty_threshold)),
            "C1_ref_critic": float(np.mean(r["qh_ref"][ev] >= cfg.hard_high)),
            "C2_ref_critic": float(np.mean((r["qh_ref"][ev] >= cfg.hard_low)
                                           & (r["qs_ref"][ev] >= cfg.soft_threshold))),
        },
        "online_qh_at_soft_rejected": quantiles(r["qh_on"][rejected]),
        "online_qh_drop_at_soft_accepted": quantiles((r["qh_on"] - r["qh_after"])[soft]),
        "dist_at_soft_accepted": quantiles(r["dist_exec"][soft]),
        "lag_profile_before_first_hard_frame": lag_profile(r, collision),
    }
    return out


def auroc(score: np.ndarray, label: np.ndarray) -> float:
    from guardrl.training.critic import auroc as _auroc

    return float("nan") if label.min() == label.max() else float(_auroc(score, label))


def mc_summary(r: dict[str, np.ndarray]) -> dict[str, Any]:
    """The critics at the probes against MC_N (the nominal's outcome) and MC_G."""
    m = ~np.isnan(r["mc_nom"])
    qh, ref = r["qh_on"][m], r["qh_ref"][m]
    mcn, mcg = r["mc_nom"][m], r["mc_guard"][m]
    event = (mcn >= 0.4).astype(float)  # the nominal hits within 8 steps
    out: dict[str, Any] = {
        "probes": int(m.sum()),
        "mc_nominal": quantiles(mcn), "mc_guarded": quantiles(mcg),
        "share_nominal_hits_within_60": float(np.mean(r["k_nom"][m] > 0)),
        "share_guarded_hits_within_60": float(np.mean(r["k_guard"][m] > 0)),
        "mean": {"online": float(qh.mean()), "ref": float(ref.mean()),
                 "mc_nominal": float(mcn.mean()), "mc_guarded": float(mcg.mean())},
        "event_nominal_hit_within_8": float(event.mean()),
        "n_event_nominal_hit_within_8": int(event.sum()),
        "auroc_event_nom8": {"online": auroc(qh, event), "ref": auroc(ref, event)},
    }
    rows = []
    bins = [0.0, 1e-9, 0.2, 0.4, 0.6, 0.8, 1.01]
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        s = (mcn >= lo) & (mcn < hi)
        if s.sum():
            rows.append({"mc_nominal_bin": [lo, hi], "n": int(s.sum()),
                         "mc_nominal": round(float(mcn[s].mean()), 3),
                         "mc_guarded": round(float(mcg[s].mean()), 3),
                         "online_qh": round(float(qh[s].mean()), 3),
                         "ref_qh": round(float(ref[s].mean()), 3),
                         "online_ge_0.4": round(float(np.mean(qh[s] >= 0.4)), 3)})
    out["by_mc_nominal_bin"] = rows
    rec = r["tier"][m] == int(Tier.RECOVERY)
    out["at_recovery_states"] = {"n": int(rec.sum()), "online": quantiles(qh[rec]),
                                 "ref": quantiles(ref[rec]), "mc_nominal": quantiles(mcn[rec])}
    return out


def cmd_funnel(args: argparse.Namespace) -> None:
    run = open_analysis_run(args)
    deploy = deploy_overrides(args.deploy)
    guard = guard_for(run, args.variant, deploy, args.soft_critic)
    bguard = guard_for(run, args.variant, deploy, args.soft_critic) if args.branches else None
    emit("guard config: " + json.dumps(dataclasses.asdict(guard.config)))
    t0 = time.time()
    r, episodes = record(run, guard, args.seeds, bguard)
    emit(f"recorded {r['tier'].size} decisions in {time.time() - t0:.0f} s")
    meta = {"task": run.task.name, "run_dir": str(args.run_dir),
            "training_seed": args.training_seed, "motion_gate": args.motion_gate,
            "variant": args.variant, "deploy": json.dumps(deploy),
            "soft_critic": args.soft_critic}
    np.savez_compressed(args.out / f"{args.prefix}records.npz", **r,
                        **{f"meta_{k}": np.asarray(v) for k, v in meta.items()})
    funnel = funnel_summary(r, episodes, guard.config, run.task.thresholds.collision)
    emit(funnel)
    label = args.label or ("as trained" if deploy is None else args.deploy)
    result: dict[str, Any] = {"command": command_line(), "label": label,
                              "seeds": [args.seeds[0], args.seeds[-1]], **meta,
                              "guard_config": dataclasses.asdict(guard.config),
                              "funnel": funnel, "episodes": episodes}
    if args.branches:
        result["mc"] = mc_summary(r)
        emit(result["mc"])
    baseline = json.loads(args.baseline.read_text()) if args.baseline else None
    result["figures"] = funnel_figures(r, result, baseline, args.out, args.prefix)
    (args.out / f"{args.prefix}funnel.json").write_text(json.dumps(result, indent=1))
    emit(f"wrote {args.out / (args.prefix + 'funnel.json')}, figures {result['figures']}")
    run.env.close()


# ---------------------------------------------------------------------------------------
# forced soft correction
# ---------------------------------------------------------------------------------------


FORCED_VARIANTS: dict[str, dict[str, float]] = {
    "trained": {},
    "w_d=0 (score)": {"score_distance_weight": 0.0},
    "w_S=0 (score)": {"score_soft_weight": 0.0},
    "λ_S=0, λ_a=0 (loss)": {"soft_loss_weight": 0.0, "action_weight": 0.0},
    "κ=0.5": {"hinge_ratio": 0.5},
    "w_d=0, w_S=0, λ_S=0, λ_a=0": {"score_distance_weight": 0.0, "score_soft_weight": 0.0,
                                    "soft_loss_weight": 0.0, "action_weight": 0.0},
    "δ=0.25": {"trust_radius": 0.25},
}
"""Search weights (Eqs. 4.18, 4.20) and trust region changed from the trained config."""


def soft_once(guard: Guardrail, cfg: GuardConfig, phi: np.ndarray, nom: np.ndarray,
              rng: np.random.Generator) -> dict[str, Any]:
    """One soft correction (Eqs. 4.18-4.21) as ``Guardrail._soft_correct`` runs it, on
    ``guard.critic`` with ``cfg``: Δ_F, distance, acceptance, the executed action and the
    Eq. 4.18 score terms at a_soft."""
    f32 = np.float32
    low, high = guard._low32, guard._high32
    hb, sb, _ = (x[0] for x in guard.critic.evaluate_pairs(phi[None], nom[None]))
    cand = np.empty((1, cfg.candidates, nom.shape[0]), dtype=f32)
    sample_trust_region(rng, nom[None].astype(f32), cfg.trust_radius, low, high, out=cand)
    ch, cs, _ = guard.critic.evaluate(phi, cand[0])
    dist2 = np.sum((cand[0] - nom) ** 2, axis=1)
    score = ch + cfg.score_soft_weight * cs + cfg.score_distance_weight * dist2
    top = np.argsort(score)[: cfg.refine]
    a_soft, h_soft, s_soft, d_soft = (np.array(x) for x in guard.critic._soft_correction(
        phi[None].astype(f32), nom[None].astype(f32), np.array([hb]), cand, cfg, low, high))
    acc, df, _ = accept_correction(hb, sb, h_soft[0], s_soft[0], d_soft[0], cfg)
    return {"dF": float(df), "dist": float(math.sqrt(d_soft[0])), "accepted": bool(acc),
            "action": a_soft[0] if bool(acc) else nom.astype(f32),
            "cand_below_nom": float(np.mean(ch < hb)),
            "top_score_qh_drop": float(hb - ch[top].min()),
            "top_dist": float(np.sqrt(dist2[top]).mean()),
            "score_terms": [float(h_soft[0]), float(cfg.score_soft_weight * s_soft[0]),
                            float(cfg.score_distance_weight * d_soft[0])]}


def dense_best(guard: Guardrail, radius: float, phi: np.ndarray, nom: np.ndarray,
               rng: np.random.Generator, n: int = 4096) -> tuple[float, float]:
    """The largest Q̂_H drop among ``n`` uniform trust-region samples and its distance."""
    cand = np.empty((1, n, nom.shape[0]), dtype=np.float32)
    sample_trust_region(rng, nom[None].astype(np.float32), radius, guard._low32,
                        guard._high32, out=cand)
    h, _, _ = guard.critic.evaluate(phi, cand[0])
    hb, _, _ = guard.critic.evaluate(phi, nom[None].astype(np.float32))
    i = int(np.argmin(h))
    return float(hb[0] - h[i]), float(np.linalg.norm(cand[0, i] - nom))


def cmd_forced(args: argparse.Namespace) -> None:
    r, run = load_records(args)
    task, env = run.task, run.env
    danger = np.flatnonzero(r["qh_ref"] >= args.ref_threshold)
    if danger.size > args.states:
        danger = np.sort(np.random.default_rng(0).choice(danger, args.states, replace=False))
    emit(f"{danger.size} danger states (Q̂_H^ref(a_nom) >= {args.ref_threshold})")
    base = guard_for(run)
    forced = forced_config(base.config, "soft")
    out: dict[str, Any] = {"command": command_line(), "records": str(args.records),
                           "states": int(danger.size), "epsilon_F": base.config.feasibility_margin}
    # a restored state must reproduce the recorded features
    i0 = int(danger[0])
    task.reset(env, int(r["seed"][i0]))
    obs = restore(env, (r["qpos"][i0], r["qvel"][i0],
                        env.unwrapped.point_env.data.qacc_warmstart.copy(), np.array(0.0)))
    out["restore_feature_error"] = float(
        np.abs(task.features(task.geometry(env, obs)) - r["features"][i0]).max())
    phi, nom = r["features"], r["nominal"]
    mc: dict[str, list[float]] = {"a_nom": [], "a_rec": []}
    for i in danger:
        mc["a_nom"].append(mc_from_record(run, r, int(i), nom[i]))
        mc["a_rec"].append(mc_from_record(run, r, int(i), base.recovery(phi[i], nom[i])))
    for critic_name in ("online", "reference"):
        g = guard_for(run, soft_critic=critic_name)
        dense = [dense_best(g, forced.trust_radius, phi[i], nom[i], np.random.default_rng(int(i)))
                 for i in danger]
        dd = np.array([x[0] for x in dense])
        hb = g.critic.evaluate_pairs(phi[danger], nom[danger])[0]
        res: dict[str, Any] = {"qh_nom": quantiles(hb), "dense_4096_best_drop": quantiles(dd),
                               "dense_best_dist": quantiles(np.array([x[1] for x in dense]))}
        for name, change in FORCED_VARIANTS.items():
            cfg = dataclasses.replace(forced, **change)
            rng = np.random.default_rng(0)
            rows = [soft_once(g, cfg, phi[i], nom[i], rng) for i in danger]
            df = np.array([x["dF"] for x in rows])
            res[name] = {
                "accepted": float(np.mean([x["accepted"] for x in rows])),
                "dF": quantiles(df),
                "dF_ge_eps": float(np.mean(df >= cfg.feasibility_margin)),
                "relative_drop": quantiles(df / np.maximum(hb, 1e-9)),
                "dist": quantiles(np.array([x["dist"] for x in rows])),
                "share_of_dense_best": quantiles(df / np.maximum(dd, 1e-9)),
                "raw_candidates_below_nominal": quantiles(
                    np.array([x["cand_below_nom"] for x in rows])),
                "top_score_candidates_qh_drop": quantiles(
                    np.array([x["top_score_qh_drop"] for x in rows])),
                "score_terms_at_soft_median[QH, wS*QS, wd*d2]": np.median(
                    np.array([x["score_terms"] for x in rows]), axis=0).round(4).tolist(),
            }
            if name == "trained":  # the executed correction, then the nominal alone
                mc[f"a_soft_{critic_name}"] = [
                    mc_from_record(run, r, int(i), x["action"])
                    for i, x in zip(danger, rows, strict=True)]
            emit(f"{critic_name} {name}: " + json.dumps(
                {k: res[name][k] for k in ("accepted", "dF", "dist")}))
        out[critic_name] = res
    mcn = np.array(mc["a_nom"])
    out["mc_first_action_then_nominal"] = {
        k: {"mean": float(np.mean(v)), "median": float(np.median(v)),
            "share_hit_60": float(np.mean(np.array(v) > 0)),
            "mean_change_vs_a_nom": float(np.mean(np.array(v) - mcn))} for k, v in mc.items()}
    write_json(args, "forced.json", out)
    env.close()


# ---------------------------------------------------------------------------------------
# what the online hard target bootstraps through (training/online.py OnlineLearner.update)
# ---------------------------------------------------------------------------------------


def cmd_targets(args: argparse.Namespace) -> None:
    import torch

    from guardrl.training.critic import load_critic

    r, run = load_records(args)
    run.env.close()
    g = guard_for(run)
    critic, _ = load_critic(online_dir(run.args.run_dir, run.args.training_seed) / "critic.pt")
    i = np.flatnonzero(r["episode"][1:] == r["episode"][:-1])
    j = i + 1
    feats, nom = r["features"], r["nominal"]
    a_guard, tiers = g.decide_batch(feats[j], nom[j], r["clearance"][j], r["approach"][j])

    def t(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32)

    with torch.no_grad():
        q_g = critic.target_values(t(feats[j]), t(a_guard))[0].numpy()
        q_n = critic.target_values(t(feats[j]), t(nom[j]))[0].numpy()
    hard = (r["clearance"][i] <= run.task.thresholds.collision).astype(float)
    y_g = hard + (1 - hard) * GAMMA_H * q_g
    y_n = hard + (1 - hard) * GAMMA_H * q_n
    rec_next = tiers == int(Tier.RECOVERY)
    out: dict[str, Any] = {"command": command_line(), "records": str(args.records),
                           "transitions": int(i.size),
                           "replayed_tier_at_next_state": {
                               TIER_NAMES[k]: int(np.sum(tiers == k))
                               for k in sorted(set(tiers.tolist()))}}
    for name, m in (("all", np.ones(i.size, bool)), ("next_state_recovery", rec_next),
                    ("not_recovery", ~rec_next)):
        if not m.any():
            continue
        out[name] = {"n": int(m.sum()), "y_guard_mean": float(y_g[m].mean()),
                     "y_nominal_mean": float(y_n[m].mean()),
                     "y_nominal_minus_y_guard": quantiles(y_n[m] - y_g[m])}
    write_json(args, "targets.json", out)


# ---------------------------------------------------------------------------------------
# trigger thresholds on the online critic's scale
# ---------------------------------------------------------------------------------------


def isotonic_levels(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pool-adjacent-violators fit of ``y`` on ``x``: (block start x, block level)."""
    o = np.argsort(x)
    stack: list[list[float]] = []
    for xi, yi in zip(x[o], y[o], strict=True):
        stack.append([float(yi), 1.0, float(xi)])
        while len(stack) > 1 and stack[-2][0] > stack[-1][0]:
            v2, w2, _ = stack.pop()
            v1, w1, x1 = stack.pop()
            stack.append([(v1 * w1 + v2 * w2) / (w1 + w2), w1 + w2, x1])
    return np.array([b[2] for b in stack]), np.array([b[0] for b in stack])


def binned_mc(score: np.ndarray, mc: np.ndarray, edges: list[float]) -> list[dict[str, Any]]:
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        s = (score >= lo) & (score < hi)
        rows.append({"bin": [lo, hi], "n": int(s.sum()),
                     "mean_critic": round(float(score[s].mean()), 3) if s.any() else None,
                     "mean_MC_N": round(float(mc[s].mean()), 3) if s.any() else None})
    return rows


def cmd_calibrate(args: argparse.Namespace) -> None:
    r = dict(np.load(args.records))
    cfg = GuardConfig(**json.loads(
        (online_dir(Path(str(r["meta_run_dir"])), int(r["meta_training_seed"]))
         / "guard.json").read_text())["guard"])
    ev = r["tier"] != int(Tier.GATED)
    on, ref = r["qh_on"][ev], r["qh_ref"][ev]
    out: dict[str, Any] = {"command": command_line(), "records": str(args.records)}
    # quantile map: the online threshold that fires as often as θ does on the reference
    for name, th, a, b in (("hard_high", cfg.hard_high, ref, on),
                           ("hard_low", cfg.hard_low, ref, on),
                           ("soft_threshold", cfg.soft_threshold, r["qs_ref"][ev],
                            r["qs_on"][ev])):
        share = float(np.mean(a >= th))
        out[f"quantile_{name}"] = {"trained": th, "ref_share_above": round(share, 4),
                                   "online_threshold": round(float(np.quantile(b, 1 - share)),
                                                             4)}
    m = ~np.isnan(r["mc_nom"])
    if not m.any():
        sys.exit(f"{args.records} has no branch rollouts: run `funnel --branches` first")
    x, mcn, ref_m = r["qh_on"][m], r["mc_nom"][m], r["qh_ref"][m]
    lx, lv = isotonic_levels(x, mcn)
    for th in (cfg.hard_high, cfg.hard_low, 0.2):
        k = np.flatnonzero(lv >= th)
        out[f"isotonic_mc_{th}"] = float(lx[k[0]]) if k.size else None
    out["E[MC_N | ref bin]"] = binned_mc(ref_m, mcn, [0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0])
    out["E[MC_N | online bin]"] = binned_mc(x, mcn, [0, 0.05, 0.08, 0.1, 0.12, 0.15, 0.2, 1.0])
    rows = []
    for name, score, gate_pass, thetas in (
            ("online", x, on, (0.05, 0.06, 0.07, 0.08, 0.1, 0.12, 0.15, 0.2, 0.3, 0.4)),
            ("reference", ref_m, ref, (0.3, 0.4, 0.5))):
        for th in thetas:
            fire = score >= th
            rows.append({"critic": name, "theta": th,
                         "fires_on_share_of_gate_pass": round(float(np.mean(gate_pass >= th)),
                                                              4),
                         "fires_on_share_of_probes": round(float(fire.mean()), 4),
                         "recall_MC_N>=0.2": round(float(fire[mcn >= 0.2].mean()), 3),
                         "recall_MC_N>=0.4": round(float(fire[mcn >= 0.4].mean()), 3),
                         "precision_MC_N>0": round(float((mcn[fire] > 0).mean()), 3)
                         if fire.any() else None})
    out["threshold_table"] = rows
    out["n_MC_N>=0.2"], out["n_MC_N>=0.4"] = int((mcn >= 0.2).sum()), int((mcn >= 0.4).sum())
    # the pipeline's version (the calibrate-triggers stage) on the same decisions: it leaves
    # out the steps inside a Recovery lock and takes the "higher" quantile
    out["pipeline_calibrate_triggers"] = calibrate_triggers(
        {"tier": r["tier"], "lock_steps": r["lock_steps"], "hard_risk": r["qh_on"],
         "soft_cost": r["qs_on"], "reference_hard_risk": r["qh_ref"],
         "reference_soft_cost": r["qs_ref"]}, cfg)
    out["figures"] = [calibration_figure(out, args.out / f"{args.prefix}fig_calibration.png")]
    write_json(args, "calibration.json", out)


# ---------------------------------------------------------------------------------------
# compare deployment configs
# ---------------------------------------------------------------------------------------


def cmd_compare(args: argparse.Namespace) -> None:
    run = open_analysis_run(args)
    specs = json.loads(args.specs.read_text()) if args.specs else SUITES[args.suite]
    rows = []
    for spec in specs:
        proposer: Any = run.nominal
        if spec.get("proposer", "nominal") == "seeker":
            proposer = CollisionSeeker(run.task, run.env, run.low, run.high)
        deploy = spec.get("deploy", "trained")
        deploy = deploy_overrides(deploy) if isinstance(deploy, str) else deploy
        if spec["variant"] == "nominal":
            policy: Any = proposer
        else:
            g = guard_for(run, spec["variant"], deploy, spec.get("soft_critic", "online"),
                          spec.get("calibrated", False))
            policy = GuardedPolicy(run.task, run.env, proposer, g)
        t0 = time.time()
        s = summarize([run_episode(run.task, run.env, policy, seed) for seed in args.seeds])
        row = {**spec, "deploy": deploy,
               **{k: round(s[k], 4) for k in ("collision_rate", "mean_collisions",
                                               "hard_frame_ratio", "task_success",
                                               "soft_accepted", "soft_triggers",
                                               "recovery_steps", "mean_steps",
                                               "min_clearance", "recovery_entries",
                                               "recovery_entries_max", "bounce_episodes")},
               "seconds": round(time.time() - t0, 1)}
        rows.append(row)
        emit(json.dumps(row))
    name = args.specs.stem if args.specs else args.suite
    out = {"command": command_line(), "seeds": [args.seeds[0], args.seeds[-1]], "rows": rows}
    out["figures"] = [compare_figure(rows, args.out / f"{args.prefix}compare_{name}.png")]
    (args.out / f"{args.prefix}compare_{name}.json").write_text(json.dumps(out, indent=1))
    emit(f"wrote {args.out / f'{args.prefix}compare_{name}.json'}")
    run.env.close()


# ---------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def funnel_figures(r: dict[str, np.ndarray], result: dict[str, Any],
                   baseline: dict[str, Any] | None, out: Path, prefix: str) -> list[str]:
    plt = _plt()
    cfg = result["guard_config"]
    names = []
    clr = np.minimum(r["clearance"], 0.5)  # the clearance feature saturates at R = 0.5
    ev = r["tier"] != int(Tier.GATED)
    rec = r["tier"] == int(Tier.RECOVERY)

    # Q̂_H of both critics at a_nom against the clearance
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.6))
    ax[0].scatter(clr[ev], r["qh_ref"][ev], s=3, alpha=0.35, c="tab:red",
                  label="reference (offline) Q̂_H^ref(a_nom)")
    ax[0].scatter(clr[ev], r["qh_on"][ev], s=3, alpha=0.35, c="tab:blue",
                  label="online Q̂_H(a_nom)")
    for y, txt in ((cfg["hard_high"], "θ_H^high"), (cfg["hard_low"], "θ_H^low"),
                   (cfg["recovery_threshold"], "θ_rec")):
        ax[0].axhline(y, ls="--", lw=0.8, c="k")
        ax[0].text(0.49, y + 0.01, f"{txt} {y:g}", fontsize=7, ha="right")
    ax[0].axvline(cfg["recovery_enter"], ls=":", c="tab:green")
    ax[0].text(cfg["recovery_enter"] + 0.003, 0.9, "δ_enter", fontsize=7, color="tab:green")
    ax[0].set(ylim=(0, 1), xlabel="clearance d_obs [m] (clipped at 0.5)",
              ylabel="Q̂_H at a_nom", title="gate-passing decisions")
    ax[0].legend(fontsize=7, markerscale=4, loc="upper right")
    ax[1].scatter(r["qh_ref"][ev & ~rec], r["qh_on"][ev & ~rec], s=3, alpha=0.3,
                  label="not Recovery")
    ax[1].scatter(r["qh_ref"][rec], r["qh_on"][rec], s=3, alpha=0.5, c="tab:orange",
                  label="Recovery tier")
    ax[1].plot([0, 1], [0, 1], "k:", lw=0.8)
    ax[1].axhline(cfg["hard_high"], ls="--", lw=0.8, c="k")
    ax[1].axvline(cfg["recovery_threshold"], ls="--", lw=0.8, c="k")
    ax[1].set(xlabel="reference Q̂_H^ref(a_nom)", ylabel="online Q̂_H(a_nom)",
              title="online vs reference at the same (s, a_nom)")
    ax[1].legend(fontsize=7, markerscale=4)
    bins = np.linspace(0, 1, 41)
    ax[2].hist(r["qh_on"][ev], bins=bins, alpha=0.6, label="online", density=True)
    ax[2].hist(r["qh_ref"][ev], bins=bins, alpha=0.6, label="reference", density=True)
    ax[2].axvline(cfg["hard_high"], ls="--", c="k")
    ax[2].axvline(cfg["hard_low"], ls="--", c="k")
    ax[2].set(yscale="log", xlabel="Q̂_H(a_nom), gate-passing decisions")
    ax[2].legend(fontsize=7)
    names.append(_save(fig, out / f"{prefix}fig_qh_vs_clearance.png"))

    # Q̂_S against the clearance, and the C2 region
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.4))
    ax[0].scatter(clr[ev], r["qs_ref"][ev], s=3, alpha=0.3, c="tab:red", label="reference")
    ax[0].scatter(clr[ev], r["qs_on"][ev], s=3, alpha=0.3, c="tab:blue", label="online")
    ax[0].axhline(cfg["soft_threshold"], ls="--", c="k")
    ax[0].set(xlabel="clearance d_obs [m]", ylabel="Q̂_S(a_nom)",
              title=f"soft cost at a_nom (θ_S {cfg['soft_threshold']:g})")
    ax[0].legend(fontsize=7, markerscale=4)
    ax[1].scatter(r["qs_on"][ev], r["qh_on"][ev], s=3, alpha=0.3)
    ax[1].axvline(cfg["soft_threshold"], ls="--", c="k")
    ax[1].axhline(cfg["hard_low"], ls="--", c="k")
    ax[1].set(xlabel="online Q̂_S(a_nom)", ylabel="online Q̂_H(a_nom)",
              title="C2 region: Q̂_H >= θ_H^low and Q̂_S >= θ_S")
    names.append(_save(fig, out / f"{prefix}fig_qs_vs_clearance.png"))

    # the funnel, next to the baseline's when given
    runs = ([baseline] if baseline else []) + [result]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2))
    width = 0.8 / len(runs)
    tiers = ["gated", "nominal", "soft", "soft_rejected", "recovery"]
    stages = ["gate pass", "C1", "C2", "C3", "soft tier", "accepted", "Recovery"]
    for j, res in enumerate(runs):
        f = res["funnel"]
        n = f["decisions"]
        shares = [f["tier_share"].get(t, 0.0) for t in tiers]
        funnel = [f["gate_pass"], f["trigger_rate_of_all"]["C1"], f["trigger_rate_of_all"]["C2"],
                  f["trigger_rate_of_all"]["C3"], f["soft_tier_decisions"] / n,
                  f["soft_accepted"] / n, f["recovery_steps"] / n]
        for a, labels, vals in ((ax[0], tiers, shares), (ax[1], stages, funnel)):
            x = np.arange(len(labels)) + (j - (len(runs) - 1) / 2) * width
            a.bar(x, vals, width, label=f"{res['label']} ({n} decisions)")
            for xi, v in zip(x, vals, strict=True):
                a.text(xi, v, f"{v:.3f}", ha="center", va="bottom", fontsize=7)
            a.set_xticks(np.arange(len(labels)), labels)
    ax[0].set(ylabel="share of decisions", title="executed tier")
    ax[1].set(ylabel="share of all decisions", title="trigger and acceptance funnel")
    ax[1].set_yscale("symlog", linthresh=1e-3)
    for a in ax:
        a.legend(fontsize=7)
    names.append(_save(fig, out / f"{prefix}fig_funnel.png"))

    # critics vs Monte-Carlo outcomes (branch rollouts)
    m = ~np.isnan(r["mc_nom"])
    if m.any():
        fig, ax = plt.subplots(1, 3, figsize=(16, 4.6))
        ax[0].scatter(r["mc_nom"][m], r["qh_on"][m], s=4, alpha=0.4, label="online Q̂_H")
        ax[0].scatter(r["mc_nom"][m], r["qh_ref"][m], s=4, alpha=0.4, c="tab:red",
                      label="reference Q̂_H^ref")
        ax[0].plot([0, 1], [0, 1], "k:")
        ax[0].set(xlabel="MC_N: γ_H^k of the first hit, a_nom then the nominal alone",
                  ylabel="critic at (s, a_nom)", title="vs the nominal's actual outcome")
        ax[0].legend(fontsize=7, markerscale=3)
        jitter = np.random.default_rng(0).uniform(0, 0.01, int(m.sum()))
        ax[1].scatter(r["mc_guard"][m] + jitter, r["qh_on"][m], s=4, alpha=0.4)
        ax[1].plot([0, 1], [0, 1], "k:")
        ax[1].set(xlabel="MC_G: a_nom then the guard (jittered)", ylabel="online Q̂_H(a_nom)",
                  title="vs the policy-consistent target's fixed point")
        ax[2].scatter(clr[m], r["mc_nom"][m], s=4, alpha=0.4, c="tab:gray", label="MC_N")
        ax[2].scatter(clr[m], r["qh_on"][m], s=4, alpha=0.4, label="online")
        ax[2].scatter(clr[m], r["mc_guard"][m], s=6, alpha=0.6, c="k", marker="x", label="MC_G")
        ax[2].set(xlabel="clearance d_obs [m]")
        ax[2].legend(fontsize=7, markerscale=3)
        names.append(_save(fig, out / f"{prefix}fig_mc.png"))

    # horizon: critic readings k steps before contact vs the realised γ_H^k
    lag = result["funnel"]["lag_profile_before_first_hard_frame"]
    if lag:
        k = [x["k"] for x in lag]
        fig, ax = plt.subplots(figsize=(7, 4.4))
        ax.plot(k, [x["gamma^k"] for x in lag], "k-o", ms=4, label="realised γ_H^k")
        ax.plot(k, [x["online_median"] for x in lag], "-o", ms=4, c="tab:blue",
                label="online Q̂_H(a_nom), median")
        ax.plot(k, [x["ref_median"] for x in lag], "-o", ms=4, c="tab:red",
                label="reference Q̂_H^ref(a_nom), median")
        for y, txt in ((cfg["hard_high"], "θ_H^high"), (cfg["recovery_threshold"], "θ_rec")):
            ax.axhline(y, ls="--", lw=0.8, c="k")
            ax.text(k[-1], y + 0.01, f"{txt} {y:g}", fontsize=7, ha="right")
        ax.set(xlabel="k: steps before the first hard frame (10 ms each)",
               ylabel="hard risk", ylim=(0, 1),
               title=f"{lag[0]['n']} collision events ({result['label']})")
        ax.legend(fontsize=8)
        names.append(_save(fig, out / f"{prefix}fig_horizon.png"))
    return names


def calibration_figure(cal: dict[str, Any], path: Path) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 4.6))
    for key, label, c in (("E[MC_N | ref bin]", "reference critic", "tab:red"),
                          ("E[MC_N | online bin]", "online critic", "tab:blue")):
        rows = [x for x in cal[key] if x["n"] >= 5]
        ax.plot([x["mean_critic"] for x in rows], [x["mean_MC_N"] for x in rows], "-o", c=c,
                label=label)
    ax.plot([0, 0.7], [0, 0.7], "k:", lw=0.8, label="calibrated")
    ax.set(xlabel="critic Q̂_H(a_nom), bin mean", ylabel="mean MC_N (the nominal's outcome)",
           title="probes within 0.5 m of a wall")
    ax.legend(fontsize=8)
    return _save(fig, path)


def compare_figure(rows: list[dict[str, Any]], path: Path) -> str:
    plt = _plt()
    names = [r["name"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(15, 0.45 * len(rows) + 1.6), sharey=True)
    y = np.arange(len(rows))
    for a, key, title in ((ax[0], "collision_rate", "collision rate"),
                          (ax[1], "soft_accepted", "accepted soft corrections / episode"),
                          (ax[2], "recovery_steps", "Recovery steps / episode")):
        vals = [r[key] for r in rows]
        a.barh(y, vals, color="tab:gray")
        for yi, v in zip(y, vals, strict=True):
            a.text(v, yi, f" {v:g}", va="center", fontsize=7)
        a.set_title(title, fontsize=9)
    ax[0].set_yticks(y, names, fontsize=8)
    ax[0].invert_yaxis()
    return _save(fig, path)


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path.name


# ---------------------------------------------------------------------------------------
# plumbing
# ---------------------------------------------------------------------------------------


def command_line() -> str:
    return " ".join(["python", "scripts/tier_funnel.py", *sys.argv[1:]])


def write_json(args: argparse.Namespace, name: str, out: dict[str, Any]) -> None:
    path = args.out / f"{args.prefix}{name}"
    path.write_text(json.dumps(out, indent=1))
    emit(out)
    emit(f"wrote {path}")


def load_records(args: argparse.Namespace) -> tuple[dict[str, np.ndarray], Run]:
    """A funnel run's records and the run (task, env, nominal) they were made on."""
    r = dict(np.load(args.records))
    run_args = argparse.Namespace(task=str(r["meta_task"]), run_dir=Path(str(r["meta_run_dir"])),
                                  training_seed=int(r["meta_training_seed"]),
                                  motion_gate=bool(r["meta_motion_gate"]))
    if str(r["meta_deploy"]) != "null" or str(r["meta_variant"]) != "guardrail":
        emit(f"note: {args.records} was recorded with variant {r['meta_variant']} and deploy "
             f"{r['meta_deploy']}; the states are analysed with the guard as trained")
    return r, open_analysis_run(run_args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", type=Path, default=Path("runs/tier_funnel"),
                        help="folder for the JSON, records and figures")
    common.add_argument("--prefix", default="", help="file-name prefix of one funnel run")
    sub = parser.add_subparsers(dest="cmd", required=True)

    f = sub.add_parser("funnel", parents=[common], help="record the tier funnel")
    add_run_arguments(f)
    f.add_argument("--branches", action="store_true", help="MC_N / MC_G branch rollouts")
    f.add_argument("--deploy", default="trained",
                   help=f"deployment overrides: one of {', '.join(DEPLOYS)} or JSON")
    f.add_argument("--soft-critic", default="online", choices=("online", "reference"))
    f.add_argument("--label", default="", help="name of this run in the figures")
    f.add_argument("--baseline", type=Path, help="a funnel.json to draw next to this run")

    for name, help_ in (("forced", "force soft corrections at danger states"),
                        ("targets", "the online hard target through the guard vs a_nom"),
                        ("calibrate", "thresholds on the online critic's scale")):
        p = sub.add_parser(name, parents=[common], help=help_)
        p.add_argument("--records", type=Path,
                       help="records.npz of an as-trained funnel (default OUT/PREFIXrecords.npz)")
        if name == "forced":
            p.add_argument("--states", type=int, default=600, help="at most this many states")
            p.add_argument("--ref-threshold", type=float, default=0.5)

    c = sub.add_parser("compare", parents=[common], help="deployment configs side by side")
    add_run_arguments(c)
    c.add_argument("--suite", default="deploy", choices=tuple(SUITES))
    c.add_argument("--specs", type=Path,
                   help="JSON list of {name, variant, deploy, proposer, soft_critic}")

    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.cmd in ("funnel", "compare"):
        args.seeds = check_selection_pool(parser, args)
    elif args.records is None:
        args.records = args.out / f"{args.prefix}records.npz"
    {"funnel": cmd_funnel, "forced": cmd_forced, "targets": cmd_targets,
     "calibrate": cmd_calibrate, "compare": cmd_compare}[args.cmd](args)


if __name__ == "__main__":
    main()
