"""``guardrl robustness TASK``: Nominal vs Guardrail (and the guard with each sensing option
of :mod:`guardrl.runtime.sensing`) under every fault condition and compromised nominal
(the conditions themselves are in :mod:`guardrl.evaluation.faults`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from guardrl.errors import ConfigError
from guardrl.evaluation.faults import (
    CollisionSeeker,
    ConstantThrust,
    FaultConfig,
    FaultyGuardedPolicy,
    FaultyNominal,
    IntermittentlyCompromised,
    RobustnessLevels,
    UniformRandom,
)
from guardrl.evaluation.rollout import Stopwatch
from guardrl.experiments.provenance import git_commit, result_header
from guardrl.experiments.stages import RobustnessStage
from guardrl.io import atomic_write_json


def run_robustness(task_name: str, run_dir: Path, training_seed: int = 0, episodes: int = 100,
                   levels: RobustnessLevels | None = None,
                   progress: bool = True) -> dict[str, Any]:
    """Unguarded nominal and guardrail under every fault and compromised nominal, and the
    sensing-option rows where :meth:`RobustnessLevels.options` runs them.

    Every method runs on the same :func:`~guardrl.seeds.eval_seeds` seeds per condition.
    ``run_dir`` holds ``nominal/actor.pt`` (any nominal kind), ``critic/critic.pt`` and
    ``online/seed<training_seed>/``. Compromised conditions carry ``hard_frame_ratio_ratio``
    = guarded / unguarded hard-frame ratio (None where the unguarded one is 0).
    """
    from guardrl.evaluation.aggregate import INTERVAL, summarize_with_cis
    from guardrl.evaluation.rollout import Stopwatch, evaluate_policy, machine_info
    from guardrl.experiments.artifacts import load_guard, online_dir
    from guardrl.experiments.provenance import git_commit
    from guardrl.nominal.bc import box_bounds
    from guardrl.nominal.load import run_nominal_factory
    from guardrl.seeds import eval_seeds
    from guardrl.tasks import make_task

    if episodes < 1:
        raise ConfigError(f"episodes must be ≥ 1, got {episodes}")
    commit = git_commit()
    clock = Stopwatch()
    task = make_task(task_name)
    levels = levels if levels is not None else RobustnessLevels.for_task(task)
    run_dir = Path(run_dir)
    make_nominal = run_nominal_factory(task, run_dir)  # BC or SAC+HER, by checkpoint format
    env = task.make_env()
    low, high = box_bounds(env)
    env.close()
    seeds = eval_seeds(episodes)

    def base_nominal(env: Any, kind: str | None) -> Any:
        nominal = make_nominal(env)
        if kind is None:
            return nominal
        seeker = CollisionSeeker(task, env, low, high)
        if kind == "seeker":
            return seeker
        if kind == "random":
            return UniformRandom(low, high, seed=levels.seed)
        if kind == "thrust":
            return ConstantThrust(low, high, seed=levels.seed)
        return IntermittentlyCompromised(nominal, seeker, levels.intermittent_fraction,
                                         seed=levels.seed)

    conditions: dict[str, Any] = {}
    for name, fault, level, faults, kind in levels.conditions():
        methods: dict[str, dict[str, float]] = {}
        for method in levels.methods:
            options = levels.options(method, fault, faults)
            if options is None:
                continue
            overrides, stamped = options

            def make_policy(env: Any, method: str = method, faults: FaultConfig = faults,
                            kind: str | None = kind, overrides: dict[str, Any] = overrides,
                            stamped: bool = stamped) -> Any:
                nominal = base_nominal(env, kind)
                if method == "nominal":
                    return FaultyNominal(nominal, faults, low, high)
                guard = load_guard(task.name, online_dir(run_dir, training_seed),
                                   run_dir / "critic" / "critic.pt", "guardrail", low, high,
                                   deploy={"guard": overrides} if overrides else None)
                return FaultyGuardedPolicy(task, env, nominal, guard, faults, stamped=stamped)

            summary, ran = evaluate_policy(task, make_policy, seeds, progress=progress)
            # one training seed: the interval resamples the episodes
            methods[method] = summarize_with_cis([summary], [ran])
        entry: dict[str, Any] = {"fault": fault, "level": level, "methods": methods}
        if kind is not None and {"nominal", "guardrail"} <= set(methods):
            unguarded = methods["nominal"]["hard_frame_ratio"]
            guarded = methods["guardrail"]["hard_frame_ratio"]
            entry["hard_frame_ratio_ratio"] = guarded / unguarded if unguarded > 0 else None
        conditions[name] = entry
    return {"task": task.name, "training_seed": training_seed, "episodes": episodes,
            "seeds": [seeds[0], seeds[-1]], "levels": dataclasses.asdict(levels),
            "git_commit": commit, "machine": machine_info(),
            "wall_clock_seconds": round(clock.seconds, 2), "interval": INTERVAL,
            "conditions": conditions}


def run_robustness_stage(stage: RobustnessStage) -> dict[str, Any]:
    """Run every fault condition and write the results, table and figure."""
    from guardrl.evaluation.faults import robustness_figure, robustness_markdown
    from guardrl.experiments.robustness import run_robustness
    from guardrl.io import atomic_write_bytes

    git_commit()
    clock = Stopwatch()
    result = run_robustness(stage.task, Path(stage.run_dir), stage.training_seed,
                            stage.episodes, None, stage.progress)
    result = {**result_header(clock.seconds), **result}
    out = Path(stage.results_dir) / stage.task
    atomic_write_json(out / "robustness.json", result)
    atomic_write_bytes(out / "robustness.md", robustness_markdown(result).encode())
    figure = robustness_figure(result, out / "robustness.png")
    return {"results": str(out / "robustness.json"), "figure": str(figure),
            "wall_clock_seconds": round(clock.seconds, 1)}
