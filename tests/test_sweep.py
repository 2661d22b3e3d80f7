"""``guardrl sweep``: the grid, the Ray execution (local, killed and resumed, two nodes) and
the import contract that keeps Ray optional."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from guardrl.cli import main
from guardrl.errors import ConfigError
from guardrl.experiments import sweep
from guardrl.experiments.sweep import SweepStage

TASK = "pointmaze-medium"

TINY = ("online.online.update_after=100", "online.online.batch_size=32",
        "online.online.recovery_pretrain=5", "online.online.checkpoint_every=100",
        "online.guard.candidates=16", "online.recovery.hidden_dim=16")
"""conftest.tiny_online_stage as sweep overrides."""


@pytest.fixture
def sweep_root(tiny_guard_run: Path, tmp_path: Path) -> Path:
    """A runs root whose task folder has the tiny dataset, nominal and critic (the shared
    stages done), so a sweep runs only online learning and evaluation."""
    root = tmp_path / "runs"
    for part in ("dataset", "nominal", "critic"):
        shutil.copytree(tiny_guard_run / part, root / TASK / part)
    return root


def _tiny(root: Path, **kw: Any) -> SweepStage:
    defaults: dict[str, Any] = {
        "tasks": (TASK,), "seeds": (0, 1), "online_steps": (200,),
        "stages": ("online", "evaluate"), "episodes": 1, "methods": ("guardrail",),
        "overrides": TINY, "runs_root": root, "name": "tiny", "progress": False}
    return SweepStage(**{**defaults, **kw})


def _cli_args(root: Path, **extra: str) -> list[str]:
    args = ["sweep", TASK, "--seeds", "0", "1", "--online-steps", "300", "--stages", "online",
            "evaluate", "--episodes", "1", "--methods", "guardrail", "--runs-root", str(root),
            "--name", "killed", "--no-progress", "--overrides", *TINY]
    for key, value in extra.items():
        args += [f"--{key.replace('_', '-')}", value]
    return args


def _check_record(record: dict[str, Any], root: Path, seeds: tuple[int, ...],
                  steps: int) -> None:
    assert record["complete"], record["counts"]
    keys = {row["key"] for row in record["stages"]}
    assert keys == {f"{TASK}/online-default-{steps}-seed{s}" for s in seeds} | {
        f"{TASK}/evaluate-default-{steps}"}
    cell = root / TASK / f"default-{steps}"
    for seed in seeds:
        summary = json.loads((cell / "online" / f"seed{seed}" / "summary.json").read_text())
        assert summary["steps"] == steps
        assert (cell / "online" / f"seed{seed}" / "recovery.pt").is_file()
    evaluation = json.loads((cell / "evaluation" / "guardrail.json").read_text())
    assert evaluation["training_seeds"] == list(seeds)
    (result,) = record["results"]
    assert result["training_seeds"] == list(seeds) and "guardrail" in result["methods"]
    assert result["results"] == str(cell / "evaluation" / "guardrail.json")


# -- the grid, without Ray ------------------------------------------------------------------


def test_grid_file_gives_the_same_plan_as_the_flags(tmp_path: Path) -> None:
    grid = tmp_path / "grid.toml"
    grid.write_text("""
name = "g"
tasks = ["pointmaze-medium"]
seeds = [0, 1]
online-steps = [300, 600]
stages = ["online", "train-guard", "evaluate"]
episodes = 2

[variants]
default = {}
rscale3 = { "recovery.scale" = 3.0, "guard.recovery_enter" = 0.25 }

[overrides.online]
"online.batch_size" = 32
[overrides.evaluate]
methods = ["nominal", "guardrail"]
""")
    from_file = sweep.load_grid(grid)
    flags = SweepStage(tasks=(TASK,), seeds=(0, 1), online_steps=(300, 600),
                       stages=("online", "evaluate"), episodes=2, name="g",
                       variants=("default", "rscale3:recovery.scale=3.0,guard.recovery_enter=0.25"),
                       overrides=("online.online.batch_size=32",
                                  'evaluate.methods=["nominal", "guardrail"]'))
    a, b = sweep.plan(from_file), sweep.plan(flags)
    assert [s.key for s in a] == [s.key for s in b]
    assert [s.config for s in a] == [s.config for s in b]
    by_id = {s.id: s for s in a}
    # per task the shared stages once; per cell online + calibrate per seed, one evaluate
    assert len(a) == 3 + 2 * 2 * (2 * 2 + 1)
    online = by_id["online-rscale3-600-seed1"]
    assert online.config.recovery.scale == 3.0 and online.config.guard.recovery_enter == 0.25
    assert online.config.online.total_steps == 600 and online.config.online.seed == 1
    assert online.config.online.batch_size == 32
    assert online.run_dir == (Path("runs/sweeps/g") / TASK / "rscale3-600").resolve()
    assert by_id["online-default-300-seed0"].config.recovery.scale == 2.0  # the preset
    evaluate = by_id["evaluate-rscale3-600"]
    assert evaluate.config.methods == ("nominal", "guardrail")
    assert evaluate.config.training_seeds == (0, 1) and evaluate.config.episodes == 2
    assert set(evaluate.deps) == {f"{TASK}/online-rscale3-600-seed{s}" for s in (0, 1)}
    assert set(evaluate.optional_deps) == {f"{TASK}/calibrate-rscale3-600-seed{s}"
                                           for s in (0, 1)}
    assert by_id["critic"].deps == (f"{TASK}/collect",)
    assert from_file.kinds == ("online", "evaluate")


@pytest.mark.parametrize("override, message", [
    ("online.guard.recovery_entr=0.3", "GuardConfig has no field 'recovery_entr'"),
    ("online.online.seed=3", "the sweep sets online.seed itself"),
    ("train.critic.steps=5", "STAGE one of"),
    ("critic.critic.steps=fast", "expected int"),
])
def test_bad_overrides_name_the_problem(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        sweep.plan(SweepStage(tasks=(TASK,), overrides=(override,)))


def test_missing_inputs_of_unselected_stages_are_an_error(tmp_path: Path) -> None:
    stage = SweepStage(tasks=(TASK,), stages=("evaluate",), runs_root=tmp_path)
    specs = sweep.plan(stage)
    with pytest.raises(ConfigError, match="online-default-100000-seed0"):
        sweep.decide(specs, stage.kinds)


def test_sweep_without_ray_says_how_to_get_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main(["sweep", TASK, "--runs-root", str(tmp_path), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "pip install 'guardrl[cluster]'" in err
    assert not (tmp_path / TASK).exists()


def test_only_the_sweep_imports_ray() -> None:
    from tests.test_architecture import MODULES, imports

    users = sorted(m for m in MODULES for target, *_ in imports(m)
                   if target == "ray" or target.startswith("ray."))
    assert users == ["guardrl.experiments.sweep"]
    script = ("import sys, guardrl.cli, guardrl.experiments.reproduce, guardrl.experiments.sweep;"
              "from guardrl.cli import main; main(['--help']);"
              "assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, timeout=120)


# -- local Ray ---------------------------------------------------------------------------------


@pytest.fixture
def local_ray() -> Any:
    ray = pytest.importorskip("ray")
    # "local": a new instance even where a `ray start` cluster of this machine is recorded
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_local_sweep_runs_each_seed_then_evaluates(local_ray: Any, sweep_root: Path,
                                                   tmp_path: Path) -> None:
    stage = _tiny(sweep_root, results_dir=tmp_path / "results")
    record = sweep.run_sweep(stage)
    _check_record(record, sweep_root, (0, 1), 200)
    assert record["counts"] == {"done": 3}
    path = tmp_path / "results" / "sweeps" / "tiny.json"
    assert json.loads(path.read_text()) == json.loads(json.dumps(record))
    assert record["grid"]["seeds"] == [0, 1] and record["wall_seconds"] > 0
    for row in record["stages"]:
        assert row["status"] == "done" and row["seconds"] > 0
        assert row["node_id"] and row["node_ip"] and row["started_at"] < row["finished_at"]
        log = Path(row["log"]).read_text()
        assert log.startswith(f"== guardrl sweep tiny: {row['key']} on ")
        assert f"{row['key']} done in" in log
        assert Path(row["log"]).parent == sweep_root / TASK / "logs"
    online = [r for r in record["stages"] if r["kind"] == "online"]
    evaluate = next(r for r in record["stages"] if r["kind"] == "evaluate")
    assert evaluate["started_unix"] >= max(r["started_unix"] + r["seconds"] for r in online)
    # the same sweep again: nothing left to do
    again = sweep.run_sweep(stage)
    assert again["complete"] and again["counts"] == {"skipped": 3}


# -- a killed sweep resumes ------------------------------------------------------------------


def _session_pids(sid: int) -> list[int]:
    """Live processes of session ``sid`` (the sweep's, started with start_new_session)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(entry.name))
    return pids


def _end_session(sid: int, timeout: float = 15.0) -> list[int]:
    """Wait for the session's processes to exit; SIGKILL (by pid) any still alive after
    ``timeout``. Returns those that had to be killed."""
    deadline = time.monotonic() + timeout
    while _session_pids(sid) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = _session_pids(sid)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return left


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log, "ab") as out:
        return subprocess.Popen([sys.executable, "-m", "guardrl.cli", *args], env=env,
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


@pytest.mark.slow  # ~30 s (two local Ray starts); `make test-all`
def test_killed_sweep_resumes_without_redoing_finished_stages(sweep_root: Path,
                                                              tmp_path: Path) -> None:
    pytest.importorskip("ray")
    import tempfile

    ray_tmp = Path(tempfile.mkdtemp(prefix="grs-", dir="/tmp"))  # short: Ray's socket paths
    args = _cli_args(sweep_root, num_cpus="1", ray_temp_dir=str(ray_tmp))
    ledger = sweep_root / TASK / sweep.LEDGER_DIR
    out = tmp_path / "driver.log"
    try:
        proc = _start(args, out)
        start = time.monotonic()
        while not list(ledger.glob("*.json")):
            assert proc.poll() is None, out.read_text()[-3000:]
            assert time.monotonic() - start < 180, "no stage finished"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        assert _end_session(proc.pid) == [], "Ray processes outlived the killed driver"
        finished = {p.name: (p.stat().st_mtime_ns, p.read_text()) for p in ledger.glob("*.json")}
        logs = {name: (sweep_root / TASK / "logs" / name.replace(".json", ".log")).read_text()
                for name in finished}
        # the kill came mid-sweep: the evaluation (which needs both online runs) had not
        # finished, so the rerun below has work left to resume
        assert "evaluate-default-300.json" not in finished, sorted(finished)
        assert not (sweep_root / "killed.json").exists() or \
            not json.loads((sweep_root / "killed.json").read_text())["complete"]

        proc = _start(args, out)
        assert proc.wait(timeout=300) == 0, out.read_text()[-3000:]
        assert _end_session(proc.pid) == []
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    record = json.loads((sweep_root / "killed.json").read_text())
    _check_record(record, sweep_root, (0, 1), 300)
    for name, (mtime, text) in finished.items():
        assert (ledger / name).stat().st_mtime_ns == mtime and (ledger / name).read_text() == text
        log = sweep_root / TASK / "logs" / name.replace(".json", ".log")
        assert log.read_text() == logs[name], f"{name} ran again"
    rows = {row["stage"]: row["status"] for row in record["stages"]}
    assert [rows[n.removesuffix(".json")] for n in finished] == ["skipped"] * len(finished)
    assert record["counts"] == {"skipped": len(finished), "done": 3 - len(finished)}


# -- two nodes ---------------------------------------------------------------------------------


@pytest.mark.slow  # ~40 s; `make test-all`
def test_two_node_sweep_uses_both_nodes(sweep_root: Path) -> None:
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        stage = _tiny(sweep_root, address=cluster.address, serial_baseline=True)
        record = sweep.run_sweep(stage)
        assert not ray.is_initialized()  # the sweep disconnected what it connected
    finally:
        cluster.shutdown()
    _check_record(record, sweep_root, (0, 1), 200)
    assert len(record["ray"]["nodes"]) == 2
    online = [r for r in record["stages"] if r["kind"] == "online"]
    assert len({r["node_id"] for r in online}) == 2, online
    assert set(record["nodes_used"]) == {n["node_id"] for n in record["ray"]["nodes"]}
    baseline = record["serial_baseline"]
    assert set(baseline["stage_seconds"]) == {r["key"] for r in record["stages"]}
    assert baseline["wall_seconds"] >= sum(baseline["stage_seconds"].values())
    assert baseline["speedup"] == pytest.approx(
        baseline["wall_seconds"] / record["sweep_wall_seconds"], abs=0.01)
    serial_cell = Path(baseline["runs_root"]) / TASK / "default-200"
    assert (serial_cell / "evaluation" / "guardrail.json").is_file()
    assert (serial_cell / "online" / "seed1" / "summary.json").is_file()
