"""``guardrl reproduce TASK``: every stage from data to figures, resumable through a stage
ledger."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from guardrl.errors import ConfigError
from guardrl.evaluation.rollout import Stopwatch
from guardrl.experiments import pipeline, presets
from guardrl.experiments.artifacts import stage_outputs_present
from guardrl.experiments.calibrate import run_calibrate
from guardrl.experiments.paired import OFFICIAL, run_paired, write_agreement
from guardrl.experiments.pipeline import run_train_recovery_rl
from guardrl.experiments.provenance import git_commit, result_header
from guardrl.experiments.stages import ReproduceStage
from guardrl.io import atomic_write_json

ONLINE_STEPS_PER_SECOND = 100.0
"""Online-learning throughput measured on the 2-core reference machine (PointMaze: 30,000
steps in 214–323 s per seed, results/pointmaze-*/reproduce.json)."""



SAC_HER_STEPS_PER_SECOND = 55.0
"""SAC + HER nominal training throughput on the reference machine (Panda: 40,000 steps of
SAC + HER in 583 s, results/panda-reach-obstacle/nominal.json, and in 911 s at commit
6f23124 with other jobs on both cores)."""



def expected_seconds(stage: ReproduceStage) -> float:
    """A rough wall-time estimate from throughputs measured on the reference machine."""
    online = len(stage.training_seeds) * stage.online_steps / ONLINE_STEPS_PER_SECOND
    evaluation = 4 * len(stage.training_seeds) * stage.episodes * 0.15
    nominal = presets.nominal_stage(stage.task)
    training = 0.0  # an RL-trained nominal dominates the offline stages
    if nominal.kind == "sac_her":
        training = (stage.nominal_steps or nominal.sac_her.total_steps) / SAC_HER_STEPS_PER_SECOND
    return 40 + 40 + 450 + training + online + evaluation



STAGE_LEDGER = "reproduce_stages.json"
"""Per run folder: the wall time (and commit) of the invocation that last ran each stage of
``guardrl reproduce``, so a resumed reproduction still reports what every stage cost."""



def read_stage_ledger(run_dir: Path) -> dict[str, dict[str, Any]]:
    """The run folder's :data:`STAGE_LEDGER` ({} if there is none yet)."""
    path = Path(run_dir) / STAGE_LEDGER
    if not path.is_file():
        return {}
    try:
        ledger = json.loads(path.read_text())
        if not isinstance(ledger, dict) or not all(
                isinstance(e, dict) and isinstance(e.get("seconds"), (int, float))
                for e in ledger.values()):
            raise ValueError("expected {stage: {\"seconds\": number, ...}}")
    except ValueError as exc:
        raise ConfigError(f"{path}: unreadable stage ledger ({exc}); it only records stage "
                          f"wall times, so delete it to start a new one") from exc
    return ledger



def run_reproduce(stage: ReproduceStage, say: Any = None) -> dict[str, Any]:
    """Run (or resume) the whole pipeline for ``stage.task``; ``say`` prints progress."""
    say = say or (lambda _msg: None)
    run_dir, task = Path(stage.run_dir), stage.task
    clock = Stopwatch()
    timings: dict[str, float] = {}
    ledger = read_stage_ledger(run_dir)

    def timed(name: str, fn: Any, arg: Any) -> Any:
        start = Stopwatch()
        say(f"[{clock.seconds / 60:5.1f} min] {name} ...")
        out = fn(arg)
        timings[name] = round(start.seconds, 1)
        ledger[name] = {"seconds": timings[name], "git_commit": git_commit()}
        atomic_write_json(run_dir / STAGE_LEDGER, ledger)
        return out

    if not stage_outputs_present(run_dir, "collect"):
        timed("collect", pipeline.run_collect,
              dataclasses.replace(presets.collect_stage(task), run_dir=run_dir,
                                  progress=stage.progress))
    if not stage_outputs_present(run_dir, "nominal"):
        nominal = presets.nominal_stage(task)
        if stage.nominal_steps is not None:
            nominal = dataclasses.replace(nominal, sac_her=dataclasses.replace(
                nominal.sac_her, total_steps=stage.nominal_steps))
        timed("train-nominal", pipeline.run_train_nominal,
              dataclasses.replace(nominal, run_dir=run_dir, results_dir=stage.results_dir,
                                  progress=stage.progress))
    if not stage_outputs_present(run_dir, "critic"):
        timed("train-critic", pipeline.run_train_critic,
              dataclasses.replace(presets.critic_stage(task), run_dir=run_dir,
                                  results_dir=stage.results_dir, progress=stage.progress))
    base = presets.online_stage(task)
    for seed in stage.training_seeds:
        if stage_outputs_present(run_dir, "online", seed, stage.online_steps):
            continue
        timed(f"train-guard seed {seed}", pipeline.run_train_guard, dataclasses.replace(
            base, run_dir=run_dir, progress=stage.progress,
            online=dataclasses.replace(base.online, total_steps=stage.online_steps, seed=seed)))
    if presets.preset(task).calibrate_triggers and any(
            not stage_outputs_present(run_dir, "calibrate", s) for s in stage.training_seeds):
        timed("calibrate-triggers", pipeline.run_calibrate_triggers, dataclasses.replace(
            presets.calibrate_triggers_stage(task), run_dir=run_dir,
            training_seeds=stage.training_seeds, progress=stage.progress))
    if task == presets.METAWORLD:  # calibration, Recovery RL, paired + official protocols
        evaluation = reproduce_protocols(task, run_dir, stage.results_dir,
                                         stage.training_seeds, stage.recovery_rl_steps,
                                         stage.progress, timed)
    else:
        evaluation = timed("evaluate", pipeline.run_evaluate, dataclasses.replace(
            presets.evaluate_stage(task), run_dir=run_dir, training_seeds=stage.training_seeds,
            episodes=stage.episodes, results_dir=stage.results_dir, progress=stage.progress))
    timed("bench-latency", pipeline.run_bench_latency, dataclasses.replace(
        presets.latency_stage(task), run_dir=run_dir, training_seed=stage.training_seeds[0],
        results_dir=stage.results_dir))
    # the whole reproduction's wall time, not the evaluate stage's (which evaluation carries)
    recorded = {name: entry["seconds"] for name, entry in ledger.items()}
    summary = {"task": task, "stage_seconds": timings, **evaluation,
               "evaluate_wall_clock_seconds": evaluation.get("wall_clock_seconds"),
               "recorded_stage_seconds": recorded,
               "recorded_total_seconds": round(sum(recorded.values()), 1),
               "wall_clock_seconds": round(clock.seconds, 1)}
    atomic_write_json(Path(stage.results_dir) / task / "reproduce.json",
                      {**result_header(clock.seconds), **summary})
    return summary


def reproduce_protocols(task_name: str, run_dir: Path, results_dir: Path,
                        training_seeds: tuple[int, ...], recovery_rl_steps: int | None,
                        progress: bool, timed: Any) -> dict[str, Any]:
    """The Meta-World part of ``guardrl reproduce``: threshold calibration, Recovery RL for
    every training seed (each skipped when ``recovery_rl/seed<k>/summary.json`` exists), the
    paired and official protocols over all ``training_seeds``, the agreement table."""
    if not training_seeds:
        raise ConfigError("the Meta-World protocols need at least one training seed")
    out = Path(results_dir) / task_name
    if not (out / "threshold_calibration.json").is_file():
        timed("calibrate-thresholds", run_calibrate, dataclasses.replace(
            presets.calibration_stage(task_name), results_dir=results_dir, progress=progress))
    rrl = presets.recovery_rl_stage(task_name)
    for seed in training_seeds:
        summary = Path(run_dir) / "recovery_rl" / f"seed{seed}" / "summary.json"
        if summary.is_file():
            continue
        config = dataclasses.replace(rrl.recovery_rl, seed=seed, **(
            {} if recovery_rl_steps is None else {"total_steps": recovery_rl_steps}))
        timed(f"train-recovery-rl seed {seed}", run_train_recovery_rl, dataclasses.replace(
            rrl, run_dir=run_dir, recovery_rl=config, progress=progress))
    base = dataclasses.replace(presets.paired_stage(task_name), run_dir=run_dir,
                               results_dir=results_dir, training_seeds=tuple(training_seeds),
                               progress=progress)
    evaluation = timed("evaluate-paired", run_paired, base)
    timed("evaluate-mt1-official", run_paired,
          dataclasses.replace(base, protocol="mt1_official", instances=OFFICIAL, figures=False))
    write_agreement(results_dir, task_name)
    return evaluation
