"""``guardrl sweep``: a grid of pipeline stages run as Ray tasks, resumable.

A sweep is the grid tasks × config variants × online budgets × training seeds. Its stages
are the pipeline's (:mod:`guardrl.experiments.pipeline`), one Ray task each, with declared
CPUs: per task the shared stages once (``collect``, ``nominal``, ``critic``), then per
cell (variant × budget) ``online`` and ``calibrate`` per seed and one ``evaluate`` over the
seeds; the driver aggregates. Dependent tasks receive their inputs' ObjectRefs, so Ray
orders them; nothing else schedules.

Layout under ``runs_root`` (shared storage on a cluster)::

    <task>/dataset, nominal, critic              the shared stages (as guardrl reproduce)
    <task>/<variant>-<steps>/online/seed<k>/     one cell: links to the shared parts, the
    <task>/<variant>-<steps>/evaluation/         guards and their evaluation
    <task>/logs/<stage>.log                      each stage's stdout and stderr
    <task>/sweep_stages/<stage>.json             done marker, written after the stage ends

A stage whose done marker exists (or whose artifacts do, as ``guardrl reproduce`` checks)
is skipped, so a killed sweep resumes where it stopped. Ray is optional
(``pip install 'guardrl[cluster]'``) and imported only here, inside functions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
import shutil
import socket
import sys
import time
import tomllib
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from guardrl.errors import ConfigError, GuardrlError
from guardrl.io import atomic_write_json, to_jsonable

KINDS = ("collect", "nominal", "critic", "online", "calibrate", "evaluate")
"""The sweep's stage kinds in pipeline order: ``guardrl collect``, ``train-nominal``,
``train-critic``, ``train-guard``, ``calibrate-triggers`` and ``evaluate``."""

ALIASES = {"train-nominal": "nominal", "train-critic": "critic", "train-guard": "online",
           "calibrate-triggers": "calibrate"}
"""CLI command names accepted in ``--stages``."""

SHARED = {"collect": "dataset", "nominal": "nominal", "critic": "critic"}
"""The shared stages (once per task) and the folder each writes in ``<runs_root>/<task>``."""

LEDGER_DIR = "sweep_stages"
"""Per task folder: one done marker ``<stage>.json`` per finished stage (and a
``<stage>.running`` marker while it runs)."""

LOGS_DIR = "logs"
"""Per task folder: ``<stage>.log``, the stage's stdout and stderr (appended on a rerun)."""

SERIAL_DIR = "serial-baseline"
"""Under ``runs_root``: the run folders of ``--serial-baseline`` (rebuilt on each run)."""

THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
"""Set in every stage's worker: one thread per declared CPU."""

RAY_MISSING = ("guardrl sweep runs its stages as Ray tasks, and Ray is not installed; "
               "get it with: pip install 'guardrl[cluster]'")

FORBIDDEN = {"task", "run_dir", "progress", "online.seed", "online.total_steps",
             "training_seeds"}
"""Fields the sweep sets itself (``--seeds``, ``--online-steps``, the run folders)."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+=-]*$")


class RayMissingError(GuardrlError, ImportError):
    """``guardrl sweep`` without the optional Ray dependency."""


@dataclass(frozen=True)
class SweepStage:
    """``guardrl sweep [TASK]``: a grid of pipeline stages (tasks × variants × online budgets
    × training seeds) run as Ray tasks, locally or on a cluster, resumable.

    Per task the shared stages run once (collect, nominal, critic), then per cell (variant ×
    budget) online learning and trigger calibration per seed and one evaluation over the
    seeds. Finished stages are skipped; rerun the same command to resume. With ``--grid
    FILE`` (TOML or JSON, docs/sweeps.md) the file gives the defaults these flags override.
    """

    tasks: tuple[str, ...] = ()
    """Task names (``guardrl sweep TASK`` gives one)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Online-training seeds (one online stage each per cell)."""
    online_steps: tuple[int, ...] = (100_000,)
    """Online budgets: interaction steps per training seed, one cell each (Table B.2:
    100,000)."""
    variants: tuple[str, ...] = ("default",)
    """Config variants of the online stage, one cell each: ``NAME`` (the preset) or
    ``NAME:FIELD=VALUE,FIELD=VALUE`` with fields of ``guardrl train-guard`` such as
    ``guard.recovery_enter=0.25,recovery.scale=2.0`` (values in JSON, else strings)."""
    stages: tuple[str, ...] = KINDS
    """Stages to run: collect, nominal, critic, online, calibrate (tasks whose preset
    calibrates triggers), evaluate. Others must be done already."""
    episodes: int = 100
    """Held-out evaluation episodes per training seed."""
    methods: tuple[str, ...] = ()
    """Rows of the evaluation (empty: the preset's)."""
    overrides: tuple[str, ...] = ()
    """Config overrides for every cell, ``STAGE.FIELD=VALUE`` with STAGE one of the stages,
    e.g. ``online.online.batch_size=32`` or ``critic.critic.steps=50``."""
    name: str = "sweep"
    """Name of the sweep (of its record)."""
    runs_root: Path | None = None
    """Root of the run folders, ``<runs_root>/<task>/`` (None: ``runs/sweeps/<name>``); on a
    cluster, storage every node mounts at the same path."""
    results_dir: Path | None = None
    """The sweep record goes to ``<results_dir>/sweeps/<name>.json`` (None:
    ``<runs_root>/<name>.json``)."""
    grid: Path | None = None
    """TOML or JSON grid file whose values are the defaults of these flags."""
    address: str | None = None
    """``HOST:PORT`` of a running Ray cluster to join (None: start a local Ray instance)."""
    num_cpus: int | None = None
    """CPUs of the local Ray instance (None: ``os.cpu_count()``); not used with address."""
    cpus_per_stage: float = 1.0
    """CPUs each stage's Ray task declares (and its thread count)."""
    serial_baseline: bool = False
    """Afterwards, run the stages this sweep ran again, serially in this process, in
    ``<runs_root>/serial-baseline/``, and record that wall time for the speed-up."""
    ray_temp_dir: Path | None = None
    """Session folder of a local Ray instance (None: Ray's default)."""
    status_every: float = 10.0
    """Seconds between status lines with ``--no-progress``."""
    progress: bool = True
    """Show a progress bar (else a periodic status line)."""

    def __post_init__(self) -> None:
        if not self.seeds or not self.online_steps or not self.variants or not self.stages:
            raise ConfigError("sweep needs at least one seed, online budget, variant and stage")
        if min(self.online_steps) < 1 or self.episodes < 1 or self.cpus_per_stage <= 0:
            raise ConfigError(f"sweep needs online_steps >= 1, episodes >= 1 and "
                              f"cpus_per_stage > 0; got {self.online_steps}, {self.episodes}, "
                              f"{self.cpus_per_stage}")
        if len(set(self.seeds)) != len(self.seeds) or \
                len(set(self.online_steps)) != len(self.online_steps):
            raise ConfigError("sweep seeds and online_steps must not repeat")
        unknown = [s for s in self.stages if ALIASES.get(s, s) not in KINDS]
        if unknown:
            raise ConfigError(f"unknown sweep stages {unknown}; choose from {', '.join(KINDS)}")
        names = [parse_variant(v)[0] for v in self.variants]
        if len(set(names)) != len(names):
            raise ConfigError(f"sweep variant names must be unique, got {names}")
        if not _NAME.match(self.name):
            raise ConfigError(f"sweep name {self.name!r}: use letters, digits and _.+=-")
        for text in self.overrides:
            parse_override(text)

    @property
    def kinds(self) -> tuple[str, ...]:
        """The selected stage kinds, in pipeline order."""
        chosen = {ALIASES.get(s, s) for s in self.stages}
        return tuple(k for k in KINDS if k in chosen)

    @property
    def root(self) -> Path:
        return Path(self.runs_root) if self.runs_root is not None else \
            Path("runs") / "sweeps" / self.name

    @property
    def record_path(self) -> Path:
        if self.results_dir is not None:
            return Path(self.results_dir) / "sweeps" / f"{self.name}.json"
        return self.root / f"{self.name}.json"


# -- the grid: values, variants, overrides, grid files ------------------------------------


def parse_value(text: str) -> Any:
    """A command-line value: JSON (numbers, true/false, lists, null), else the string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def _split_top(text: str) -> list[str]:
    """Split at commas outside brackets and quotes."""
    parts, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts if p.strip()]


def parse_assignments(text: str, what: str) -> dict[str, Any]:
    """``FIELD=VALUE,FIELD=VALUE`` as a dict (values through :func:`parse_value`)."""
    out: dict[str, Any] = {}
    for part in _split_top(text):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"{what}: expected FIELD=VALUE, got {part!r}")
        out[key.strip().replace("-", "_")] = parse_value(value.strip())
    return out


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """``NAME`` or ``NAME:FIELD=VALUE,...`` as ``(name, {field path: value})``."""
    name, _, rest = text.partition(":")
    name = name.strip()
    if not _NAME.match(name):
        raise ConfigError(f"sweep variant {text!r}: its name must be letters, digits and _.+=-")
    overrides = parse_assignments(rest, f"variant {name}") if rest.strip() else {}
    for key in overrides:
        _check_allowed(key, f"variant {name}")
    return name, overrides


def parse_override(text: str) -> tuple[str, str, Any]:
    """``STAGE.FIELD=VALUE`` as ``(stage kind, field path, value)``."""
    key, eq, value = text.partition("=")
    stage, dot, path = key.strip().partition(".")
    stage = ALIASES.get(stage, stage)
    if not eq or not dot or stage not in KINDS or not path:
        raise ConfigError(f"sweep override {text!r}: expected STAGE.FIELD=VALUE with STAGE "
                          f"one of {', '.join(KINDS)}")
    path = path.replace("-", "_")
    _check_allowed(path, f"override {text!r}")
    return stage, path, parse_value(value.strip())


def _check_allowed(path: str, what: str) -> None:
    parts = path.split(".")
    if path in FORBIDDEN or parts[0] in FORBIDDEN:
        raise ConfigError(f"{what}: the sweep sets {path} itself (--seeds, --online-steps, "
                          f"--runs-root)")


def format_variant(name: str, overrides: dict[str, Any]) -> str:
    """The ``NAME:FIELD=VALUE,...`` form of a variant (values as JSON)."""
    if not overrides:
        return name
    return name + ":" + ",".join(f"{k}={json.dumps(v)}" for k, v in overrides.items())


def apply_overrides(config: Any, overrides: dict[str, Any]) -> Any:
    """``config`` (a frozen stage dataclass) with dotted fields replaced:
    ``{"guard.recovery_enter": 0.25}``."""
    for path, value in overrides.items():
        config = _replace_path(config, path.split("."), value, path)
    return config


def _replace_path(obj: Any, path: list[str], value: Any, full: str) -> Any:
    name = path[0].replace("-", "_")
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        raise ConfigError(f"override {full!r}: {type(obj).__name__} has no field {name!r}; "
                          f"fields: {', '.join(names)}")
    current = getattr(obj, name)
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"override {full!r}: {name} is not a config section")
        return dataclasses.replace(obj, **{name: _replace_path(current, path[1:], value, full)})
    return dataclasses.replace(obj, **{name: _coerce(current, value, full)})


def _coerce(current: Any, value: Any, full: str) -> Any:
    if isinstance(current, bool) or isinstance(value, bool):
        if isinstance(current, bool) != isinstance(value, bool):
            raise ConfigError(f"override {full!r}: expected {type(current).__name__}, got "
                              f"{value!r}")
        return value
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(current, Path) and isinstance(value, str):
        return Path(value)
    if isinstance(current, float) and isinstance(value, int):
        return float(value)
    if isinstance(current, int) and isinstance(value, float) and value.is_integer():
        return int(value)
    if current is not None and isinstance(current, int | float | str) and \
            not isinstance(value, type(current)):
        raise ConfigError(f"override {full!r}: expected {type(current).__name__}, got "
                          f"{value!r}")
    return value


_GRID_FIELDS = {f.name for f in dataclasses.fields(SweepStage)} - {"grid"}


def load_grid(path: Path, task: str | None = None) -> SweepStage:
    """The :class:`SweepStage` of a TOML (or ``.json``) grid file; ``task`` replaces its
    ``tasks``. Keys are the field names (``online_steps`` or ``online-steps``); ``variants``
    is a table ``{name = {field = value}}`` and ``overrides`` a table
    ``{stage = {field = value}}`` (docs/sweeps.md)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep grid file {path} does not exist")
    try:
        data = json.loads(path.read_text()) if path.suffix == ".json" else \
            tomllib.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"{path}: unreadable grid file ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a grid file is a table of sweep fields")
    kwargs: dict[str, Any] = {}
    for raw, value in data.items():
        key = raw.replace("-", "_")
        if key == "task":
            key, value = "tasks", [value]
        if key not in _GRID_FIELDS:
            raise ConfigError(f"{path}: unknown grid key {raw!r}; keys: "
                              f"{', '.join(sorted(_GRID_FIELDS))}")
        if key == "variants" and isinstance(value, dict):
            value = [format_variant(n, dict(v or {})) for n, v in value.items()]
        elif key == "overrides" and isinstance(value, dict):
            value = [f"{stage}.{k}={json.dumps(v)}" for stage, table in value.items()
                     for k, v in _flatten(table).items()]
        if key in ("tasks", "seeds", "online_steps", "variants", "stages", "methods",
                   "overrides"):
            value = tuple(value) if isinstance(value, list) else (value,)
        elif key in ("runs_root", "results_dir", "ray_temp_dir") and value is not None:
            value = Path(value)
        kwargs[key] = value
    if task is not None:
        kwargs["tasks"] = (task,)
    return SweepStage(grid=path, **kwargs)


def _flatten(table: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(f"grid overrides: expected a table of fields, got {table!r}")
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


# -- the plan: one StageSpec per Ray task --------------------------------------------------


@dataclass(frozen=True)
class StageSpec:
    """One stage of the sweep: what a Ray task runs, and where its marker and log go."""

    id: str
    """Unique within its task: ``collect``, ``online-<variant>-<steps>-seed<k>``, ..."""
    kind: str
    """One of :data:`KINDS`."""
    task: str
    task_dir: Path
    """``<runs_root>/<task>``: the shared stages' run folder; logs and markers."""
    config: Any
    """The stage's config (:mod:`guardrl.experiments.stages`), run folder resolved."""
    deps: tuple[str, ...] = ()
    """Keys (``task/id``) of the stages whose outputs this one reads."""
    optional_deps: tuple[str, ...] = ()
    """Keys of stages that, when they run, must finish first (calibrated triggers)."""
    variant: str | None = None
    online_steps: int | None = None
    seed: int | None = None
    sweep: str = "sweep"
    argv: tuple[str, ...] = ()
    """The driver's command line (stored as each artifact's command.txt)."""
    cwd: Path | None = None
    """The driver's working folder (the workers run there where it exists)."""

    @property
    def key(self) -> str:
        return f"{self.task}/{self.id}"

    @property
    def marker(self) -> Path:
        return self.task_dir / LEDGER_DIR / f"{self.id}.json"

    @property
    def running_marker(self) -> Path:
        return self.task_dir / LEDGER_DIR / f"{self.id}.running"

    @property
    def log(self) -> Path:
        return self.task_dir / LOGS_DIR / f"{self.id}.log"

    @property
    def run_dir(self) -> Path:
        return Path(self.config.run_dir)


def cell_name(variant: str, steps: int) -> str:
    return f"{variant}-{steps}"


def plan(stage: SweepStage, argv: tuple[str, ...] = ()) -> list[StageSpec]:
    """Every stage of the grid (selected or not), dependencies first."""
    from guardrl.experiments import presets
    from guardrl.experiments.stages import CalibrateTriggersStage
    from guardrl.tasks import make_task

    if not stage.tasks:
        raise ConfigError("sweep needs a task: guardrl sweep TASK, --tasks or a grid file")
    root = stage.root.resolve()
    per_stage: dict[str, dict[str, Any]] = {k: {} for k in KINDS}
    for text in stage.overrides:
        kind, path, value = parse_override(text)
        per_stage[kind][path] = value
    variants = [parse_variant(v) for v in stage.variants]
    cwd = Path.cwd()
    common: dict[str, Any] = {"sweep": stage.name, "argv": argv, "cwd": cwd}
    specs: list[StageSpec] = []
    for task in stage.tasks:
        make_task(task)
        task_dir = root / task
        shared: dict[str, Any] = {
            "collect": presets.collect_stage(task),
            "nominal": dataclasses.replace(presets.nominal_stage(task), results_dir=None),
            "critic": dataclasses.replace(presets.critic_stage(task), results_dir=None),
        }
        deps = {"collect": (), "nominal": (), "critic": (f"{task}/collect",)}
        for kind, config in shared.items():
            config = apply_overrides(dataclasses.replace(config, run_dir=task_dir, progress=False),
                                     per_stage[kind])
            specs.append(StageSpec(kind, kind, task, task_dir, config, deps[kind], **common))
        calibrate = presets.preset(task).calibrate_triggers
        for variant, variant_overrides in variants:
            for steps in stage.online_steps:
                cell = cell_name(variant, steps)
                cell_dir = task_dir / cell
                online_keys, calibrate_keys = [], []
                for seed in stage.seeds:
                    base = apply_overrides(dataclasses.replace(
                        presets.online_stage(task), run_dir=cell_dir, progress=False),
                        {**per_stage["online"], **variant_overrides})
                    config = dataclasses.replace(base, online=dataclasses.replace(
                        base.online, total_steps=steps, seed=seed))
                    cell_args: dict[str, Any] = {"variant": variant, "online_steps": steps,
                                                 **common}
                    spec = StageSpec(f"online-{cell}-seed{seed}", "online", task, task_dir,
                                     config, (f"{task}/nominal", f"{task}/critic"), seed=seed,
                                     **cell_args)
                    specs.append(spec)
                    online_keys.append(spec.key)
                    if calibrate:
                        cal = apply_overrides(dataclasses.replace(
                            presets.calibrate_triggers_stage(task), run_dir=cell_dir,
                            training_seeds=(seed,), progress=False), per_stage["calibrate"])
                        assert isinstance(cal, CalibrateTriggersStage)
                        spec = StageSpec(f"calibrate-{cell}-seed{seed}", "calibrate", task,
                                         task_dir, cal, (online_keys[-1],), seed=seed,
                                         **cell_args)
                        specs.append(spec)
                        calibrate_keys.append(spec.key)
                evaluate = presets.evaluate_stage(task)
                evaluate = dataclasses.replace(
                    evaluate, run_dir=cell_dir, results_dir=None,
                    training_seeds=tuple(stage.seeds), episodes=stage.episodes, progress=False,
                    methods=tuple(stage.methods) if stage.methods else evaluate.methods)
                evaluate = apply_overrides(evaluate, per_stage["evaluate"])
                specs.append(StageSpec(f"evaluate-{cell}", "evaluate", task, task_dir, evaluate,
                                       tuple(online_keys), tuple(calibrate_keys),
                                       variant=variant, online_steps=steps, **common))
    return specs


def read_marker(spec: StageSpec) -> dict[str, Any] | None:
    """The stage's done marker, or None if it has not finished."""
    if not spec.marker.is_file():
        return None
    try:
        entry = json.loads(spec.marker.read_text())
    except ValueError:
        return None  # not ours, or damaged: run the stage again
    return entry if isinstance(entry, dict) and entry.get("status") == "done" else None


def outputs_present(spec: StageSpec) -> bool:
    """Whether the stage's artifacts exist without a marker (made by ``guardrl reproduce``
    or by hand), checked as ``guardrl reproduce`` checks them."""
    from guardrl.experiments.artifacts import stage_outputs_present

    shared = spec.kind in ("collect", "nominal", "critic")
    return stage_outputs_present(spec.task_dir if shared else spec.run_dir, spec.kind,
                                 spec.seed, spec.online_steps)


def config_digest(config: Any) -> str:
    return hashlib.sha256(json.dumps(to_jsonable(config), sort_keys=True, default=str)
                          .encode()).hexdigest()[:16]


def decide(specs: list[StageSpec], kinds: tuple[str, ...]) -> dict[str, str]:
    """``{key: "run" | "done" | "present" | "unselected"}``: a selected stage runs unless it
    finished (marker) or its outputs exist, and always when a stage it reads runs."""
    state: dict[str, str] = {}
    for spec in specs:  # dependencies come first
        upstream = [state[d] for d in (*spec.deps, *spec.optional_deps) if d in state]
        if spec.kind not in kinds:
            state[spec.key] = "unselected"
        elif "run" in upstream:
            state[spec.key] = "run"
        elif read_marker(spec) is not None:
            state[spec.key] = "done"
        elif outputs_present(spec):
            state[spec.key] = "present"
        else:
            state[spec.key] = "run"
    by_key = {s.key: s for s in specs}
    missing = sorted({f"{d} (for {s.key})" for s in specs if state[s.key] == "run"
                      for d in s.deps if state[d] == "unselected"
                      and read_marker(by_key[d]) is None and not outputs_present(by_key[d])})
    if missing:
        raise ConfigError("sweep: stages not selected with --stages and not done: "
                          + ", ".join(missing) + "; add them to --stages")
    return state


def prepare_cells(specs: list[StageSpec]) -> None:
    """Create each cell folder with relative links to its task's shared parts."""
    for spec in specs:
        if spec.kind not in ("online", "calibrate", "evaluate"):
            continue
        spec.run_dir.mkdir(parents=True, exist_ok=True)
        for part in SHARED.values():
            link = spec.run_dir / part
            if not link.exists() and not link.is_symlink():
                link.symlink_to(Path("..") / part, target_is_directory=True)


# -- one stage, in a Ray worker (or in this process for the serial baseline) -----------


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def node_info() -> dict[str, Any]:
    """Where this process runs: Ray node id and IP (when in Ray), host name, pid."""
    info: dict[str, Any] = {"node_id": None, "node_ip": None,
                            "hostname": socket.gethostname(), "pid": os.getpid()}
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        info["node_id"] = ray.get_runtime_context().get_node_id()
        info["node_ip"] = ray.util.get_node_ip_address()
    return info


@contextlib.contextmanager
def _redirected(log: Path) -> Iterator[None]:
    """stdout and stderr (the file descriptors too, for native code) appended to ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(log, "a", buffering=1) as handle:
        os.dup2(handle.fileno(), 1)
        os.dup2(handle.fileno(), 2)
        try:
            with contextlib.redirect_stdout(handle), contextlib.redirect_stderr(handle):
                yield
        finally:
            with contextlib.suppress(Exception):
                sys.stdout.flush()
                sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


@contextlib.contextmanager
def _stage_process(spec: StageSpec, threads: int) -> Iterator[None]:
    """The worker as a CLI stage would run: threads, working folder, command line."""
    old_env = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: str(threads) for k in THREAD_ENV})
    import torch
    from threadpoolctl import threadpool_limits

    old_threads, old_argv, old_cwd = torch.get_num_threads(), sys.argv, Path.cwd()
    torch.set_num_threads(threads)
    try:
        if spec.cwd is not None and Path(spec.cwd).is_dir():
            os.chdir(spec.cwd)
        if spec.argv:
            sys.argv = list(spec.argv)
        with threadpool_limits(threads):
            yield
    finally:
        torch.set_num_threads(old_threads)
        sys.argv = old_argv
        os.chdir(old_cwd)
        for key, value in old_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _runner(kind: str) -> Callable[[Any], dict[str, Any]]:
    from guardrl.experiments import pipeline

    runners: dict[str, Callable[[Any], dict[str, Any]]] = {
        "collect": pipeline.run_collect, "nominal": pipeline.run_train_nominal,
        "critic": pipeline.run_train_critic, "online": pipeline.run_train_guard,
        "calibrate": pipeline.run_calibrate_triggers, "evaluate": pipeline.run_evaluate}
    return runners[kind]


def _say(line: str) -> None:
    """A line of the stage's log (its stdout while it runs)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def execute_stage(spec: StageSpec, *upstream: Any, threads: int = 1) -> dict[str, Any]:
    """Run one stage; write its done marker (atomically, once it has finished) and return
    it. ``upstream`` are the results of the stages it depends on (Ray passes them once they
    are done; only the ordering matters)."""
    from guardrl.experiments.provenance import git_commit

    node = node_info()
    started, started_at = time.time(), _now()
    with _stage_process(spec, max(1, int(threads))), _redirected(spec.log):
        commit = git_commit()  # in the driver's working folder, as the CLI stage would
        atomic_write_json(spec.running_marker, {"stage": spec.id, "started_at": started_at,
                                                **node})
        _say(f"== guardrl sweep {spec.sweep}: {spec.key} on {node['hostname']} "
             f"({node['node_ip']}, node {node['node_id']}), pid {node['pid']}, {started_at}")
        _say(json.dumps(to_jsonable(spec.config), default=str))
        runner = _runner(spec.kind)
        clock = time.perf_counter()
        try:
            summary = runner(spec.config)
        except BaseException:
            traceback.print_exc()
            _say(f"== {spec.key} failed after {time.perf_counter() - clock:.1f} s")
            spec.running_marker.unlink(missing_ok=True)
            raise
        seconds = time.perf_counter() - clock
        _say(f"== {spec.key} done in {seconds:.1f} s")
        _say(json.dumps(to_jsonable(summary), default=str))
    entry = {"stage": spec.id, "key": spec.key, "kind": spec.kind, "task": spec.task,
             "variant": spec.variant, "online_steps": spec.online_steps, "seed": spec.seed,
             "status": "done", **node, "started_at": started_at, "finished_at": _now(),
             "started_unix": round(started, 3), "seconds": round(seconds, 3),
             "git_commit": commit, "config_digest": config_digest(spec.config),
             "log": str(spec.log), "summary": to_jsonable(summary)}
    atomic_write_json(spec.marker, entry)
    spec.running_marker.unlink(missing_ok=True)
    return entry


# -- the driver ---------------------------------------------------------------------------


def import_ray(address: str | None = None) -> Any:
    """``ray``, or :class:`RayMissingError`. Joining a cluster (``address``) where a token
    exists, sets ``RAY_AUTH_MODE=token`` first (Ray reads it on import): Ray 2.60 clusters
    authenticate with a token by default, but a joining driver only sends one when told to
    (set ``RAY_AUTH_MODE=disabled`` to opt out)."""
    token = os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH") or \
        (Path.home() / ".ray" / "auth_token").is_file()
    if address and token and "RAY_AUTH_MODE" not in os.environ and "ray" not in sys.modules:
        os.environ["RAY_AUTH_MODE"] = "token"
    try:
        import ray
    except ImportError as exc:
        raise RayMissingError(RAY_MISSING) from exc
    return ray


def _init_ray(ray: Any, stage: SweepStage) -> bool:
    """Connect to the cluster or start a local instance; True if this call did."""
    if ray.is_initialized():
        return False
    import logging

    # Ray sets OMP_NUM_THREADS to each task's num_cpus in its workers, and every stage sets
    # its thread pools itself (_stage_process): no runtime_env, which costs a second a worker
    common = {"include_dashboard": False, "log_to_driver": False,
              "logging_level": logging.WARNING}
    if stage.address:
        ray.init(address=stage.address, **common)
    else:  # "local": never join a `ray start` cluster of this machine by accident
        extra = {} if stage.ray_temp_dir is None else {"_temp_dir": str(stage.ray_temp_dir)}
        ray.init(address="local", num_cpus=stage.num_cpus or os.cpu_count(), **common,
                 **extra)
    return True


class _View:
    """The driver's live view: a tqdm bar or a periodic status line."""

    def __init__(self, total: int, slots: int, stage: SweepStage,
                 say: Callable[[str], None]) -> None:
        self.total, self.slots, self.say, self.stage = total, max(1, slots), say, stage
        self.start = time.monotonic()
        self.last_line = 0.0
        self.bar: Any = None
        if stage.progress and total:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="stage", desc=f"sweep {stage.name}",
                            dynamic_ncols=True)

    def eta(self, seconds: list[float], left: int) -> float | None:
        if not seconds:
            return None
        return sum(seconds) / len(seconds) * left / max(1, min(self.slots, left))

    def update(self, finished: int, seconds: list[float], running: int, last: str = "",
               force: bool = False) -> None:
        left = self.total - finished
        eta = self.eta(seconds, left)
        eta_text = "?" if eta is None else f"{eta / 60:.1f} min"
        if self.bar is not None:
            self.bar.n = finished
            self.bar.set_postfix_str(f"running {running}, left {left}, ETA {eta_text}",
                                     refresh=False)
            self.bar.refresh()
            if last:
                self.bar.write(last)
            return
        now = time.monotonic()
        if last:
            self.say(last)
        if force or now - self.last_line >= self.stage.status_every:
            self.last_line = now
            self.say(f"[{(now - self.start) / 60:5.1f} min] sweep {self.stage.name}: "
                     f"{finished}/{self.total} stages done, {running} running, {left - running} "
                     f"waiting; ETA {eta_text}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _error_text(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    exc = cause if isinstance(cause, BaseException) else exc
    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
    return f"{type(exc).__name__}: {lines[-1] if lines else ''}"


def _execute(ray: Any, specs: list[StageSpec], state: dict[str, str], stage: SweepStage,
             entries: dict[str, dict[str, Any]], say: Callable[[str], None],
             checkpoint: Callable[[], None]) -> None:
    """Submit every stage to run as a Ray task (inputs' ObjectRefs as arguments), then
    gather results as they finish, updating ``entries`` and the view."""
    remote = ray.remote(execute_stage)
    refs: dict[str, Any] = {}
    to_run = [s for s in specs if state[s.key] == "run"]
    for spec in to_run:
        upstream = [refs[d] for d in (*spec.deps, *spec.optional_deps) if d in refs]
        refs[spec.key] = remote.options(num_cpus=stage.cpus_per_stage, name=spec.key).remote(
            spec, *upstream, threads=stage.cpus_per_stage)
    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    view = _View(len(to_run), int(cpus // stage.cpus_per_stage), stage, say)
    pending = {ref: key for key, ref in refs.items()}
    by_key = {s.key: s for s in to_run}
    seconds: list[float] = []
    finished = 0
    try:
        if not to_run:
            say(f"sweep {stage.name}: every stage is done already")
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                key = pending.pop(ref)
                spec = by_key[key]
                finished += 1
                try:
                    entry = ray.get(ref)
                    entries[key] = {**entry, "status": "done"}
                    seconds.append(float(entry["seconds"]))
                    where = entry.get("node_ip") or entry.get("hostname")
                    last = f"done   {key} ({entry['seconds']:.1f} s on {where})"
                except Exception as exc:  # noqa: BLE001 - a stage's failure is recorded
                    failed_up = [d for d in (*spec.deps, *spec.optional_deps)
                                 if entries.get(d, {}).get("status") in ("failed", "cancelled")]
                    status = "cancelled" if failed_up else "failed"
                    entries[key] = {**_entry_base(spec), "status": status,
                                    "error": (f"upstream {', '.join(failed_up)} did not finish"
                                              if failed_up else _error_text(exc))}
                    last = f"{status.upper()} {key}: {entries[key]['error']} (log {spec.log})"
                checkpoint()
                view.update(finished, seconds, _running(pending, by_key), last)
            if not ready:
                view.update(finished, seconds, _running(pending, by_key))
        if to_run:
            view.update(finished, seconds, 0, force=True)
    finally:
        view.close()
    for spec in to_run:  # a stage whose input failed did not run: cancelled, not failed
        entry = entries.get(spec.key, {})
        upstream = [d for d in (*spec.deps, *spec.optional_deps)
                    if entries.get(d, {}).get("status") in ("failed", "cancelled")]
        if entry.get("status") == "failed" and upstream:
            entry.update(status="cancelled",
                         error=f"upstream {', '.join(upstream)} did not finish")


def _running(pending: dict[Any, str], by_key: dict[str, StageSpec]) -> int:
    return sum(by_key[k].running_marker.is_file() for k in pending.values())


def _entry_base(spec: StageSpec) -> dict[str, Any]:
    return {"stage": spec.id, "key": spec.key, "kind": spec.kind, "task": spec.task,
            "variant": spec.variant, "online_steps": spec.online_steps, "seed": spec.seed,
            "log": str(spec.log)}


def _record_entry(entry: dict[str, Any]) -> dict[str, Any]:
    """A stage's row of the record: the marker without the bulky evaluation tables."""
    out = dict(entry)
    summary = out.pop("summary", None)
    if isinstance(summary, dict):
        out["summary"] = {k: v for k, v in summary.items() if k != "methods"}
    return out


def run_sweep(stage: SweepStage, say: Callable[[str], None] | None = None,
              argv: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Run (or resume) the sweep on Ray; write and return its record."""
    ray = import_ray(stage.address)
    say = say or (lambda _msg: None)
    argv = tuple(sys.argv) if argv is None else argv
    clock = time.perf_counter()
    specs = plan(stage, argv)
    kinds = stage.kinds
    state = decide(specs, kinds)
    selected = [s for s in specs if state[s.key] != "unselected"]
    prepare_cells(selected)
    entries: dict[str, dict[str, Any]] = {}
    for spec in selected:
        if state[spec.key] == "done":
            marker = read_marker(spec) or {}
            entries[spec.key] = {**marker, "status": "skipped", "skipped": "done earlier"}
            if marker.get("config_digest") != config_digest(spec.config):
                say(f"note: {spec.key} was done with another config; delete {spec.marker} "
                    f"(and its outputs) to redo it")
        elif state[spec.key] == "present":
            entries[spec.key] = {**_entry_base(spec), "status": "skipped",
                                 "skipped": "outputs present"}
    started_ray = _init_ray(ray, stage)
    record: dict[str, Any] = {}
    path = stage.record_path

    def checkpoint(complete: bool = False) -> None:
        record.clear()
        record.update(_record(stage, selected, entries, time.perf_counter() - clock, ray,
                              complete, argv))
        atomic_write_json(path, record)

    try:
        n_run = sum(state[s.key] == "run" for s in selected)
        say(f"guardrl sweep {stage.name}: {len(selected)} stages, {n_run} to run, "
            f"{len(selected) - n_run} done earlier; {len(_alive_nodes(ray))} Ray node(s), "
            f"{ray.cluster_resources().get('CPU', 0):g} CPUs; logs in "
            f"{stage.root.resolve()}/<task>/{LOGS_DIR}/; record {path}")
        checkpoint()
        _execute(ray, selected, state, stage, entries, say, checkpoint)
        sweep_seconds = time.perf_counter() - clock
        checkpoint(complete=True)
        if stage.serial_baseline:
            ran = [s for s in selected if state[s.key] == "run"
                   and entries[s.key]["status"] == "done"]
            record["serial_baseline"] = serial_baseline(stage, specs, ran, say)
            serial = record["serial_baseline"].get("wall_seconds")
            skipped = len(selected) - len(ran)
            record["serial_baseline"]["speedup"] = (
                round(serial / sweep_seconds, 2) if serial and not skipped else None)
            if skipped:
                record["serial_baseline"]["note"] = (
                    f"{skipped} stages were skipped or failed in this sweep, so its wall "
                    f"time is not that of the same stages; the speed-up is left out")
            record["sweep_wall_seconds"] = round(sweep_seconds, 2)
            atomic_write_json(path, record)
    finally:
        if started_ray:
            ray.shutdown()
    return record


def _alive_nodes(ray: Any) -> list[dict[str, Any]]:
    return [{"node_id": n["NodeID"], "node_ip": n.get("NodeManagerAddress"),
             "cpus": n.get("Resources", {}).get("CPU", 0)}
            for n in ray.nodes() if n.get("Alive")]


def _record(stage: SweepStage, selected: list[StageSpec], entries: dict[str, dict[str, Any]],
            seconds: float, ray: Any, complete: bool,
            argv: tuple[str, ...]) -> dict[str, Any]:
    from guardrl.experiments.provenance import git_commit

    rows = [_record_entry(entries.get(s.key, {**_entry_base(s), "status": "pending"}))
            for s in selected]
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    results = []
    for spec in selected:
        if spec.kind != "evaluate":
            continue
        summary = entries.get(spec.key, {}).get("summary") or {}
        results.append({"task": spec.task, "variant": spec.variant,
                        "online_steps": spec.online_steps,
                        "training_seeds": list(spec.config.training_seeds),
                        "run_dir": str(spec.run_dir), "results": summary.get("results"),
                        "methods": summary.get("methods")})
    ran = [r["seconds"] for r in rows if r["status"] == "done" and "seconds" in r]
    return {
        "name": stage.name, "complete": complete and counts.get("done", 0)
        + counts.get("skipped", 0) == len(rows),
        "command": " ".join(["guardrl", *argv[1:]]) if argv else "",
        "git_commit": git_commit(), "grid": to_jsonable(stage),
        "runs_root": str(stage.root.resolve()),
        "ray": {"address": stage.address or "local", "nodes": _alive_nodes(ray),
                "cpus_per_stage": stage.cpus_per_stage},
        "wall_seconds": round(seconds, 2), "stage_seconds_sum": round(sum(ran), 2),
        "counts": counts, "stages": rows, "results": results,
        "nodes_used": sorted({r["node_id"] for r in rows
                              if r["status"] == "done" and r.get("node_id")}),
    }


# -- the serial baseline ------------------------------------------------------------------


def serial_baseline(stage: SweepStage, specs: list[StageSpec], ran: list[StageSpec],
                    say: Callable[[str], None]) -> dict[str, Any]:
    """The stages this sweep ran, again, one after another in this process, from the same
    inputs (linked or copied from the sweep's run folders) in ``<runs_root>/serial-baseline``.
    """
    if not ran:
        return {"wall_seconds": None, "note": "no stage ran in this sweep"}
    root = stage.root.resolve() / SERIAL_DIR
    shutil.rmtree(root, ignore_errors=True)
    base = plan(dataclasses.replace(stage, runs_root=root), tuple(ran[0].argv))
    by_key = {s.key: s for s in base}
    main = {s.key: s for s in specs}
    keys = {s.key for s in ran}
    prepare_cells([by_key[k] for k in keys])
    for key, spec in by_key.items():  # inputs the sweep did not make now: from its folders
        if key in keys:
            continue
        source = main[key]
        if spec.kind in SHARED:
            src = source.task_dir / SHARED[spec.kind]
            dst = spec.task_dir / SHARED[spec.kind]
            if src.exists() and not dst.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                dst.symlink_to(src, target_is_directory=True)
        elif spec.kind == "online" and any(
                key in by_key[k].deps for k in keys) and spec.seed is not None:
            from guardrl.experiments.artifacts import online_dir

            src, dst = online_dir(source.run_dir, spec.seed), online_dir(spec.run_dir, spec.seed)
            if src.is_dir():
                shutil.copytree(src, dst, dirs_exist_ok=True)
    say(f"serial baseline: {len(ran)} stages one after another in {root}")
    clock = time.perf_counter()
    stage_seconds: dict[str, float] = {}
    for spec in base:
        if spec.key in keys:
            entry = execute_stage(spec, threads=int(max(1, stage.cpus_per_stage)))
            stage_seconds[spec.key] = entry["seconds"]
            say(f"serial baseline: {spec.key} {entry['seconds']:.1f} s")
    wall = time.perf_counter() - clock
    return {"runs_root": str(root), "wall_seconds": round(wall, 2),
            "stage_seconds": stage_seconds, "node": node_info()}


def record_summary(record: dict[str, Any]) -> str:
    """A few lines for the terminal: counts, wall time, speed-up, the results files."""
    lines = [f"sweep {record['name']}: {record['counts']} in {record['wall_seconds']:.1f} s "
             f"on {len(record['nodes_used'])} node(s)"]
    baseline = record.get("serial_baseline")
    if baseline and baseline.get("wall_seconds"):
        speed = baseline.get("speedup")
        lines.append(f"serial baseline: {baseline['wall_seconds']:.1f} s"
                     + (f" (speed-up {speed:.2f}x)" if speed else f" ({baseline.get('note')})"))
    for row in record["results"]:
        if row["results"] is None:
            continue
        lines.append(f"{row['task']} {row['variant']} {row['online_steps']} steps: "
                     f"{row['results']}")
    failed = [r for r in record["stages"] if r["status"] in ("failed", "cancelled")]
    for row in failed:
        where = f" (log {row['log']})" if row["status"] == "failed" else ""
        lines.append(f"{row['status']}: {row['key']}: {row.get('error')}{where}")
    return "\n".join(lines)


__all__ = ["KINDS", "SweepStage", "StageSpec", "load_grid", "plan", "run_sweep",
           "execute_stage", "RayMissingError"]
