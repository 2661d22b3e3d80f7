"""The ``guardrl`` command: one subcommand per pipeline stage.

    guardrl tasks                         list the task names
    guardrl collect TASK [--flags]        mixed-behaviour offline dataset (Minari)
    guardrl train-nominal TASK [--flags]  nominal (BC, or SAC+HER on Panda), frozen, evaluated
    guardrl evaluate-nominal TASK         re-evaluate a saved nominal on held-out seeds
    guardrl train-critic TASK [--flags]   offline dual-head safety critic + quality report
    guardrl critic-quality TASK           re-report a trained critic's held-out quality
    guardrl train-guard TASK [--flags]    online guardrail learning (resumable)
    guardrl train-recovery-rl TASK        the Recovery RL baseline (Table C.2)
    guardrl evaluate TASK [--flags]       Nominal, guard variants, DWA, Recovery RL rows
    guardrl bench-latency TASK            per-decision time of the guard (median, p99)
    guardrl evaluate-paired TASK          Meta-World paired (K=150) / official MT1 protocol
    guardrl calibrate-thresholds TASK     Meta-World ε_coll, ε_unsafe, R from two references
    guardrl calibrate-triggers TASK       trigger thresholds on the online critic's scale
    guardrl tiers TASK                    the tier funnel: which tier acts, when, how much
    guardrl counterfactual TASK           per-intervention counterfactuals: a_exec vs a_nom
    guardrl robustness TASK               sensor/actuator faults, compromised nominals
    guardrl reproduce TASK                every stage, data to figures, resumable
    guardrl sweep [TASK] [--grid FILE]    a grid of stages as Ray tasks, local or a cluster
    guardrl export-demo TASK              copy a trained guard into artifacts/ for the demo
    guardrl export TASK [--onnx DIR]      one-file guard bundle (+ ONNX critic and Recovery)
    guardrl demo                          Nominal vs Guardrail from the committed artifacts
    guardrl inspect LOG [--out DIR]       audit log: tier shares, latency, episode timelines
    guardrl COMMAND --maze-map FILE.json  any command, with FILE.json's maze task registered

Each stage starts from the task's preset (:mod:`guardrl.experiments.presets`); any config field can
be overridden (``guardrl train-critic TASK --help`` lists them). Logic lives in
:mod:`guardrl.experiments.pipeline`; this module only parses and prints.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from guardrl.errors import ConfigError, GuardrlError

USAGE = __doc__.split("\n\n")[1] if __doc__ else ""


def _stages() -> dict[str, tuple[Callable[[str], Any], Callable[[Any], dict[str, Any]], str]]:
    from guardrl.experiments import pipeline, presets, robustness

    return {
        "collect": (presets.collect_stage, pipeline.run_collect,
                    "Collect and label a mixed-behaviour offline dataset."),
        "train-nominal": (presets.nominal_stage, pipeline.run_train_nominal,
                          "Train the nominal (behaviour cloning, or SAC+HER for --kind sac_her), "
                          "freeze it and evaluate it."),
        "train-critic": (presets.critic_stage, pipeline.run_train_critic,
                         "Train the offline dual-head safety critic and report its quality."),
        "critic-quality": (presets.critic_quality_stage, pipeline.run_critic_quality,
                           "Re-report the held-out quality (AUROC, calibration) of the offline "
                           "critic already trained in RUN_DIR/critic (critic.pt, and "
                           "shuffled.pt if present) without retraining it: the same held-out "
                           "episodes as train-critic (its seed, holdout fraction and event "
                           "horizon), written to RUN_DIR/critic/quality.json and "
                           "RESULTS_DIR/TASK/critic_quality.json + .md."),
        "train-guard": (presets.online_stage, pipeline.run_train_guard,
                        "Online guardrail learning (critic + Recovery Actor), resumable."),
        "evaluate": (presets.evaluate_stage, pipeline.run_evaluate,
                     "Evaluate Nominal and the guard variants on identical held-out seeds."),
        "train-recovery-rl": (presets.recovery_rl_stage, pipeline.run_train_recovery_rl,
                              "Train the Recovery RL baseline (Table C.2), resumable."),
        "robustness": (presets.robustness_stage, robustness.run_robustness_stage,
                       "Fault injection and compromised nominals: Nominal vs Guardrail."),
        "bench-latency": (presets.latency_stage, pipeline.run_bench_latency,
                          "Per-decision wall time of a trained guard, per tier, one thread."),
        "evaluate-paired": (presets.paired_stage, _run_paired,
                            "Meta-World paired snapshot protocol (K = 150) or, with "
                            "--protocol mt1_official, the 50 official MT1 instances."),
        "calibrate-triggers": (presets.calibrate_triggers_stage, pipeline.run_calibrate_triggers,
                               "Calibrate a trained guard's soft-correction thresholds to its "
                               "online critic's scale, on selection-pool episodes."),
        "tiers": (presets.tiers_stage, pipeline.run_tiers,
                  "The tier funnel of trained guards on held-out episodes (tier shares, "
                  "trigger rates, acceptance, where each tier first acts)."),
        "counterfactual": (presets.counterfactual_stage, pipeline.run_counterfactual,
                           "Per-intervention counterfactuals of trained guards on held-out "
                           "episodes: at sampled soft-correction, Recovery and passed steps, "
                           "branch the exact simulator state into a_exec and a_nom, continue "
                           "both with the same guard and noise for H steps, and report "
                           "P(hard frame within H) of each, their paired difference (95% "
                           "bootstrap CI) and the clearance gain."),
        "calibrate-thresholds": (presets.calibration_stage, _run_calibrate,
                                 "Meta-World threshold calibration (Appendix A): d_wall of a "
                                 "wall-avoiding expert vs a wall-hugging reference."),
    }


def preset(stage: str, task: str) -> Any:
    """The preset config of ``guardrl STAGE TASK`` before any flag is applied."""
    stages = _stages()
    if stage not in stages:
        raise ConfigError(f"unknown stage {stage!r}; stages: {', '.join(stages)}")
    return stages[stage][0](task)


def _run_paired(stage: Any) -> dict[str, Any]:
    from guardrl.experiments.paired import run_paired

    return run_paired(stage)


def _run_calibrate(stage: Any) -> dict[str, Any]:
    from guardrl.experiments.calibrate import run_calibrate

    return run_calibrate(stage)


def _parse_stage(stage: str, task: str, args: list[str]) -> Any:
    import tyro

    preset_fn, _, description = _stages()[stage]
    preset = preset_fn(task)
    return tyro.cli(type(preset), default=preset, args=args, prog=f"guardrl {stage} {task}",
                    description=description)


def _print(summary: dict[str, Any]) -> None:
    print(json.dumps(summary, indent=2, default=str))


def _evaluate_nominal(task: str, args: list[str]) -> None:
    import tyro

    from guardrl.experiments.pipeline import evaluate_nominal
    from guardrl.experiments.presets import RESULTS, RUNS

    def command(checkpoint: Path | None = None, episodes: int = 100,
                results_dir: Path | None = RESULTS) -> dict[str, float]:
        """Evaluate a saved nominal on held-out seeds.

        Args:
            checkpoint: actor checkpoint (default runs/TASK/nominal/actor.pt).
            episodes: number of held-out evaluation episodes.
            results_dir: where to write TASK/nominal.json (none: do not write).
        """
        path = checkpoint or RUNS / task / "nominal" / "actor.pt"
        return evaluate_nominal(task, path, episodes, results_dir)

    _print(tyro.cli(command, args=args, prog=f"guardrl evaluate-nominal {task}"))


def _reproduce(task: str, args: list[str]) -> None:
    import tyro

    from guardrl.experiments import reproduce, stages
    from guardrl.experiments.presets import RESULTS, RUNS

    default = stages.ReproduceStage(task=task, run_dir=RUNS / task, results_dir=RESULTS)
    stage = tyro.cli(stages.ReproduceStage, default=default, args=args,
                     prog=f"guardrl reproduce {task}", description=stages.ReproduceStage.__doc__)
    minutes = reproduce.expected_seconds(stage) / 60
    print(f"guardrl reproduce {task}: expected wall time about {minutes:.0f} min on 2 cores "
          f"(stages already done in {stage.run_dir} are skipped; rerun to resume)")
    summary = reproduce.run_reproduce(stage, say=print)
    from guardrl.evaluation.report import methods_table

    print("\n" + methods_table(summary))
    print(f"\nresults: {summary['results']}; figures: {', '.join(summary['figures'])}")
    print(f"stage wall times (s): {summary['stage_seconds']}")
    skipped = {k: v for k, v in summary["recorded_stage_seconds"].items()
               if k not in summary["stage_seconds"]}
    if skipped:
        print(f"skipped stages, as recorded when they ran (s): {skipped}; all stages "
              f"{summary['recorded_total_seconds'] / 60:.1f} min")


def _sweep(args: list[str]) -> int:
    """``guardrl sweep [TASK] [--grid FILE] [--flags]`` (:mod:`guardrl.experiments.sweep`)."""
    import tyro

    from guardrl.experiments import sweep

    task = args[0] if args and not args[0].startswith("-") else None
    flags = args[1:] if task is not None else args
    grid = next((flags[i + 1] for i, a in enumerate(flags[:-1]) if a == "--grid"),
                next((a.partition("=")[2] for a in flags if a.startswith("--grid=")), None))
    if grid is not None and grid != "None":
        default = sweep.load_grid(Path(grid), task)
    else:
        default = sweep.SweepStage(tasks=(task,) if task else ())
    stage = tyro.cli(sweep.SweepStage, default=default, args=flags,
                     prog="guardrl sweep [TASK]", description=sweep.SweepStage.__doc__)
    record = sweep.run_sweep(stage, say=print)
    print("\n" + sweep.record_summary(record))
    print(f"record: {stage.record_path}")
    return 0 if record["complete"] else 1


def _demo() -> None:
    """Nominal vs Guardrail on 20 held-out Medium episodes from the committed artifacts."""
    from guardrl.errors import ArtifactError
    from guardrl.evaluation.report import methods_table
    from guardrl.experiments import artifacts, pipeline, stages

    task = "pointmaze-medium"
    run_dir = artifacts.ARTIFACTS / task
    manifest = run_dir / "MANIFEST.json"
    if not manifest.is_file():
        raise ArtifactError(
            f"no demo artifacts at {run_dir}; make them with `guardrl reproduce {task}` and "
            f"`guardrl export-demo {task}`")
    commands = json.loads(manifest.read_text())["commands"]
    print(f"guardrl demo: {task}, trained artifacts from {run_dir} (made by: "
          f"{commands.get('online', '?')})\n"
          "Nominal and Guardrail on the same 20 held-out episodes...")
    stage = stages.EvaluateStage(task=task, run_dir=run_dir, training_seeds=(0,),
                                   episodes=20, methods=("nominal", "guardrail"),
                                   results_dir=Path("runs/demo"), progress=True)
    summary = pipeline.run_evaluate(stage)
    print("\n" + methods_table(summary))
    print(f"\nresults: {summary['results']}")
    for figure in summary["figures"]:
        print(f"figure:  {figure}")
    print(f"({summary['wall_clock_seconds']:.0f} s)")


def _export_demo(task: str, args: list[str]) -> None:
    import tyro

    from guardrl.experiments import artifacts
    from guardrl.experiments.presets import RUNS

    def command(run_dir: Path | None = None, training_seed: int = 0) -> str:
        """Copy a trained guard's files into artifacts/TASK/ with a manifest (for the demo).

        Args:
            run_dir: run folder (default runs/TASK).
            training_seed: which online run to export.
        """
        return str(artifacts.export_demo(task, run_dir or RUNS / task, training_seed))

    print(tyro.cli(command, args=args, prog=f"guardrl export-demo {task}"))


def _export(task: str, args: list[str]) -> None:
    import tyro

    from guardrl.experiments.presets import RUNS

    def command(run_dir: Path | None = None, training_seed: int = 0, variant: str = "guardrail",
                out: Path | None = None, onnx: Path | None = None) -> dict[str, str]:
        """Write a trained guard as one bundle file (load it with guardrl.load(path)).

        Args:
            run_dir: run folder with online/seed<k>/ and critic/critic.pt (default runs/TASK).
            training_seed: which online run to export.
            variant: guardrail, soft_only or recovery_only.
            out: bundle path (default RUN_DIR/guard.guardrl).
            onnx: also write the critic(s) and the Recovery Actor as ONNX files into this folder.
        """
        from guardrl.experiments.artifacts import export_run

        path = export_run(task, run_dir or RUNS / task, training_seed, variant, out)
        written = {"bundle": str(path)}
        if onnx is not None:
            from guardrl.runtime.onnx_export import export_onnx

            written.update({k: str(v) for k, v in export_onnx(path, onnx).items()})
        return written

    _print(tyro.cli(command, args=args, prog=f"guardrl export {task}"))


def _inspect(args: list[str]) -> None:
    import argparse

    from guardrl.evaluation.inspect_log import (
        format_summary,
        plot_episode_timelines,
        read_log,
        summarize,
    )

    parser = argparse.ArgumentParser(
        prog="guardrl inspect", description="Summarise a decision audit log (GuardedEnv(log="
        "...) or DecisionLog): tier shares, latency, interventions per episode; and plot one "
        "timeline per episode.")
    parser.add_argument("log", type=Path, help="the log directory (or one of its part files)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the per-episode PNGs (default: LOG-timelines beside "
                        "the log)")
    parser.add_argument("--max-episodes", type=int, default=20,
                        help="plot at most this many episodes (0: none; default 20)")
    ns = parser.parse_args(args)
    table = read_log(ns.log)
    print(format_summary(summarize(table)))
    if ns.max_episodes > 0:
        log = ns.log.resolve()
        folder = ns.out or log.with_name(f"{log.stem}-timelines")
        paths = plot_episode_timelines(table, folder, ns.max_episodes)
        print(f"\n{len(paths)} episode timelines in {folder}")


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    # --maze-map FILE.json, anywhere and repeatable: register the user's maze task first
    maze_maps: list[str] = []
    kept: list[str] = []
    remaining = iter(args)
    for arg in remaining:
        if arg == "--maze-map" or arg.startswith("--maze-map="):
            value = arg.partition("=")[2] if "=" in arg else next(remaining, "")
            if not value or value.startswith("-"):
                print("guardrl: --maze-map expects a maze-map file, e.g. --maze-map "
                      "examples/custom_maze/ring.json", file=sys.stderr)
                return 2
            maze_maps.append(value)
        else:
            kept.append(arg)
    args = kept
    if maze_maps:
        from guardrl.tasks.custom_maze import register_maze_map

        try:
            for path in maze_maps:
                register_maze_map(path)
        except GuardrlError as exc:
            print(f"guardrl: error: {exc}", file=sys.stderr)
            return 1
    if not args or args[0] in ("-h", "--help", "help"):
        print("usage: guardrl COMMAND [TASK] [--flags]\n\n" + USAGE)
        return 0
    command, rest = args[0], args[1:]
    try:
        if command == "tasks":
            from guardrl.tasks import task_names

            print("\n".join(task_names()))
            return 0
        if command == "demo":
            _demo()
            return 0
        if command == "inspect":
            _inspect(rest)
            return 0
        if command == "sweep":
            return _sweep(rest)
        stages = _stages()
        extra = ("evaluate-nominal", "reproduce", "export-demo", "export")
        if command not in (*stages, *extra):
            known = ", ".join(["tasks", "demo", "inspect", "sweep", *stages, *extra])
            print(f"guardrl: unknown command {command!r}; commands: {known}", file=sys.stderr)
            return 2
        if not rest or rest[0].startswith("-"):
            print(f"usage: guardrl {command} TASK [--flags]; TASK is one of "
                  "`guardrl tasks`", file=sys.stderr)
            return 2
        from guardrl.tasks import make_task

        task, flags = rest[0], rest[1:]
        make_task(task)  # unknown task: a clear error before any work
        if command == "evaluate-nominal":
            _evaluate_nominal(task, flags)
            return 0
        if command == "reproduce":
            _reproduce(task, flags)
            return 0
        if command == "export-demo":
            _export_demo(task, flags)
            return 0
        if command == "export":
            _export(task, flags)
            return 0
        config = _parse_stage(command, task, flags)
        _print(stages[command][1](config))
        return 0
    except GuardrlError as exc:
        print(f"guardrl {command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
