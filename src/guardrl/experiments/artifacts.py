"""The run folder: where each stage's artifacts live, how a trained guard is rebuilt from them,
the method registry of results rows, and the committed demo artifacts.

Run folder layout (``run_dir``, default ``runs/<task>``)::

    dataset/                 Minari dataset + guardrl.json        (collect)
    nominal/actor.pt         frozen nominal (BC or SAC+HER)       (train-nominal)
    critic/critic.pt         offline safety critic = reference    (train-critic)
    critic/shuffled.pt       the same critic on shuffled labels   (sanity floor)
    online/seed<k>/          online critic, Recovery Actor, guard.json (train-guard)
    recovery_rl/seed<k>/     the Recovery RL baseline             (train-recovery-rl)
    reproduce_stages.json    wall time of each stage of reproduce
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from guardrl._version import __version__
from guardrl.errors import ArtifactError, ConfigError
from guardrl.experiments.provenance import git_commit
from guardrl.experiments.stages import (
    OnlineStage,
    _is_recovery_rl,
    merge_deploys,
    split_method,
)
from guardrl.io import atomic_torch_save, atomic_write_json, load_checkpoint
from guardrl.nominal.bc import box_bounds
from guardrl.runtime.bundle import SUFFIX, export_bundle
from guardrl.runtime.config import VARIANTS
from guardrl.training.critic import SafetyCritic, save_critic


def online_dir(run_dir: Path, seed: int) -> Path:
    """Where training seed ``seed``'s online guard lives in ``run_dir``."""
    return Path(run_dir) / "online" / f"seed{seed}"


def stage_outputs_present(run_dir: Path, kind: str, seed: int | None = None,
                          online_steps: int | None = None) -> bool:
    """Whether ``run_dir`` already holds the outputs of stage ``kind`` (``collect``,
    ``nominal``, ``critic``, ``online`` for ``seed`` with at least ``online_steps`` steps,
    ``calibrate`` for ``seed``): how ``guardrl reproduce`` and ``guardrl sweep`` skip work."""
    run_dir = Path(run_dir)
    if kind == "collect":
        return (run_dir / "dataset" / "guardrl.json").is_file()
    if kind == "nominal":
        return (run_dir / "nominal" / "actor.pt").is_file()
    if kind == "critic":
        return (run_dir / "critic" / "critic.pt").is_file()
    if kind in ("online", "calibrate") and seed is not None:
        folder = online_dir(run_dir, seed)
        if kind == "calibrate":
            return (folder / TRIGGERS_FILE).is_file()
        try:
            return json.loads((folder / "summary.json").read_text())["steps"] >= \
                (online_steps or 0)
        except (OSError, ValueError, KeyError, TypeError):
            return False
    return False



def save_guard_artifacts(out: Path, critic: SafetyCritic, recovery: Any,
                         stage: OnlineStage) -> None:
    """The trained guard: online critic, Recovery Actor, the configs that built them."""

    save_critic(out / "critic.pt", critic, extra={"task": stage.task, "labels": "online"})
    atomic_torch_save(out / "recovery.pt", {
        "format": "guardrl.recovery", "version": __version__,
        "config": dataclasses.asdict(stage.recovery), "feature_dim": recovery.feature_dim,
        "action_dim": recovery.action_dim, "state_dict": recovery.state_dict()})
    atomic_write_json(out / "guard.json", {"guard": stage.guard, "recovery": stage.recovery})



TRIGGERS_FILE = "triggers.json"
"""Calibrated trigger thresholds of a trained guard (``guardrl calibrate-triggers``), in its
``online/seed<k>/`` folder."""

def load_guard(task_name: str, out: Path, reference_critic: Path, variant: str,
               low: np.ndarray, high: np.ndarray,
               deploy: dict[str, dict[str, Any]] | None = None,
               calibrated: bool = True) -> Any:
    """Rebuild a trained guard (one of :data:`VARIANTS`) from ``online/seed<k>/``.

    With ``calibrated`` (default) and a :data:`TRIGGERS_FILE` beside the guard, its
    thresholds replace the trained ones (:mod:`guardrl.training.calibration`). ``deploy``
    overrides fields of the resulting configs at deployment, as
    ``{"guard": {GuardConfig field: value}, "recovery": {RecoveryConfig field: value}}``
    (thresholds, the Recovery residual scale); None deploys the guard as trained."""
    import json

    from guardrl.runtime.config import GuardConfig
    from guardrl.runtime.guard import Guardrail
    from guardrl.training.critic import load_critic
    from guardrl.training.recovery import RecoveryActor, RecoveryConfig

    out = Path(out)
    if not (out / "guard.json").is_file():
        raise ArtifactError(f"no trained guard in {out}; run `guardrl train-guard "
                            f"{task_name}` first")
    configs = json.loads((out / "guard.json").read_text())
    deploy = deploy or {}
    unknown = set(deploy) - {"guard", "recovery"}
    if unknown:
        raise ConfigError(f"deploy overrides take 'guard' and 'recovery', got {sorted(unknown)}")
    clash = {k: v for k, v in deploy.get("guard", {}).items()
             if k in VARIANTS[variant] and v != VARIANTS[variant][k]}
    if clash:
        raise ConfigError(
            f"deploy override guard {clash} contradicts the variant {variant!r} "
            f"({VARIANTS[variant]}); choose the variant instead of overriding its switches"
        )
    triggers: dict[str, Any] = {}
    if calibrated and (out / TRIGGERS_FILE).is_file():
        triggers = json.loads((out / TRIGGERS_FILE).read_text())["guard"]
    guard_config = GuardConfig(**{**configs["guard"], **triggers, **deploy.get("guard", {}),
                                  **VARIANTS[variant]})
    recovery_config = RecoveryConfig(**{**configs["recovery"], **deploy.get("recovery", {})})
    critic, _ = load_critic(out / "critic.pt")
    reference, _ = load_critic(reference_critic)
    payload = load_checkpoint(out / "recovery.pt", "Recovery Actor checkpoint", "guardrl.recovery")
    recovery = RecoveryActor(payload["feature_dim"], payload["action_dim"], recovery_config,
                             low, high)
    recovery.load_state_dict(payload["state_dict"])
    return Guardrail(critic, guard_config, low, high, recovery=recovery, reference=reference)



def method_policy(task: Any, env: Any, method: str, run_dir: Path, training_seed: int,
                  make_nominal: Any, deploy: dict[str, dict[str, Any]] | None = None) -> Any:
    """The policy of one results row for ``env``: ``nominal``, ``dwa``, a guard variant of
    :data:`VARIANTS` or ``recovery_rl[_eps<x>]``, from the trained artifacts in ``run_dir``;
    ``make_nominal`` is the frozen nominal's factory ``env -> policy``
    (:func:`guardrl.nominal.load.nominal_factory`: the run's own nominal, or any policy of
    ``docs/nominal.md``); ``deploy`` overrides the trained guard's configs
    (:func:`load_guard`)."""
    from guardrl.evaluation.rollout import GuardedPolicy

    run_dir = Path(run_dir)
    low, high = box_bounds(env)
    nominal = make_nominal(env)
    if method == "nominal":
        return nominal
    if method == "dwa":
        from guardrl.baselines.dwa import DWAConfig, DWAPolicy
        from guardrl.tasks.pointmaze import PointMazeTask

        if not isinstance(task, PointMazeTask):
            raise ConfigError(f"the DWA baseline is for PointMaze, not {task.name}")
        return DWAPolicy(task, env, nominal, DWAConfig(), seed=training_seed)
    if _is_recovery_rl(method):
        from guardrl.baselines.recovery_rl import load_recovery_rl

        eps = None if method == "recovery_rl" else float(method.removeprefix("recovery_rl_eps"))
        switch = load_recovery_rl(run_dir / "recovery_rl" / f"seed{training_seed}",
                                  low, high, threshold=eps)
        return GuardedPolicy(task, env, nominal, switch)
    variant, calibrated, row_deploy = split_method(method)
    if variant not in VARIANTS:
        raise ConfigError(f"unknown method {method!r}")
    guard = load_guard(task.name, online_dir(run_dir, training_seed),
                       run_dir / "critic" / "critic.pt", variant, low, high,
                       merge_deploys(deploy, row_deploy), calibrated=calibrated)
    return GuardedPolicy(task, env, nominal, guard)



ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
"""Small committed artifacts for ``guardrl demo`` (the repository's ``artifacts/``)."""



DEMO_FILES = ("nominal/actor.pt", "critic/critic.pt", "online/seed{seed}/critic.pt",
              "online/seed{seed}/recovery.pt", "online/seed{seed}/guard.json")
OPTIONAL_DEMO_FILES = ("online/seed{seed}/" + TRIGGERS_FILE,)
"""Copied when the run has them (a guard's calibrated trigger thresholds)."""



def export_demo(task: str, run_dir: Path, training_seed: int, out: Path = ARTIFACTS) -> Path:
    """Copy the files a trained guard needs into ``out/<task>/`` with a manifest."""
    import hashlib
    import shutil

    src, dst = Path(run_dir), Path(out) / task
    files = {}
    optional = [p.format(seed=training_seed) for p in OPTIONAL_DEMO_FILES]
    for pattern in (*DEMO_FILES, *OPTIONAL_DEMO_FILES):
        rel = pattern.format(seed=training_seed)
        source = src / rel
        if rel in optional and not source.is_file():
            continue
        if not source.is_file():
            raise ArtifactError(f"missing {source}; run `guardrl reproduce {task}` first")
        target = dst / rel.replace(f"seed{training_seed}", "seed0")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
        files[str(target.relative_to(dst))] = hashlib.sha256(target.read_bytes()).hexdigest()
    records = {name: (src / name / "command.txt").read_text().strip()
               for name in ("dataset", "nominal", "critic")
               if (src / name / "command.txt").exists()}
    seed_dir = online_dir(src, training_seed)
    if (seed_dir / "command.txt").exists():
        records["online"] = (seed_dir / "command.txt").read_text().strip()
    atomic_write_json(dst / "MANIFEST.json", {
        "task": task, "source_run": str(src), "training_seed": training_seed,
        "git_commit": git_commit(), "guardrl_version": __version__,
        "commands": records, "sha256": files,
        "note": "made by `guardrl export-demo`; every file is an output of the commands above",
    })
    return dst


def export_run(task_name: str, run_dir: Path, training_seed: int = 0,
               variant: str = "guardrail", out: Path | None = None) -> Path:
    """Bundle the guard trained in ``run_dir`` (``online/seed<k>/`` + ``critic/critic.pt``).

    The guard is assembled exactly as the evaluation does
    (:func:`guardrl.experiments.artifacts.load_guard`)
    with the task env's action box; ``out`` defaults to ``run_dir/guard.guardrl``.
    """
    from guardrl.tasks import make_task

    if variant not in VARIANTS:
        raise ConfigError(f"export: variant must be one of {', '.join(VARIANTS)}, "
                          f"got {variant!r}")
    task = make_task(task_name)
    run_dir = Path(run_dir)
    seed_dir = online_dir(run_dir, training_seed)
    reference = run_dir / "critic" / "critic.pt"
    env = task.make_env()
    try:
        low, high = box_bounds(env)
    finally:
        env.close()
    guard = load_guard(task_name, seed_dir, reference, variant, low, high)
    sources = [seed_dir / "critic.pt", seed_dir / "recovery.pt", seed_dir / "guard.json",
               seed_dir / TRIGGERS_FILE,
               reference]
    # the commands that trained the parts: the run's command.txt files, or the manifest of
    # an exported demo folder (artifacts/TASK/MANIFEST.json)
    manifest = run_dir / "MANIFEST.json"
    commands: dict[str, str] = {}
    if manifest.is_file():
        commands.update(json.loads(manifest.read_text()).get("commands", {}))
    for name, folder in (("critic", run_dir / "critic"), ("online", seed_dir)):
        if (folder / "command.txt").is_file():
            commands[name] = (folder / "command.txt").read_text().strip()
    provenance = {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "run_dir": str(run_dir), "training_seed": training_seed, "variant": variant,
        "git_commit": git_commit(),
        "sha256": {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
                   for p in sources if p.is_file()},
        "commands": commands,
    }
    target = Path(out) if out is not None else run_dir / f"guard{SUFFIX}"
    return export_bundle(target, guard, task, provenance=provenance)
