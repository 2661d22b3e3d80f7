"""The intervention audit log: GuardedEnv(log=...) on real PointMaze Medium episodes read
back by read_log / summarize / `guardrl inspect`, DecisionLog.append_batch against
Guardrail.last_records, the crash guarantee under a real SIGKILL, and bad logs.

Uses the committed demo bundle (artifacts/pointmaze-medium/guard.guardrl); no training.
No test times anything (the overhead is printed by benchmarks/alloc_per_decision.py).
"""

from __future__ import annotations

import doctest
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import guardrl
import guardrl.runtime.audit
from guardrl.cli import main
from guardrl.errors import ArtifactError, ConfigError, InvalidInputError
from guardrl.evaluation.inspect_log import log_columns, read_log, summarize
from guardrl.runtime.audit import COLUMNS, DecisionLog, part_files
from guardrl.runtime.bundle import DEMO_BUNDLE
from guardrl.runtime.records import Decision, Tier, Triggers
from guardrl.runtime.wrappers import GuardedEnv
from guardrl.tasks import make_task

EPISODES, STEPS = 20, 40
INVALID_AT = (3, 5)  # (episode, step) that gets a NaN nominal action


def _nan_none(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_guarded_run_log_matches_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """20 short PointMaze Medium episodes through GuardedEnv(log=...): every row of the log
    is the decision reported in info["guardrail"], and read_log/summarize and `guardrl
    inspect` give the per-tier and per-episode counts of those reports."""
    task = make_task("pointmaze-medium")
    path = tmp_path / "decisions"
    guard = guardrl.load(DEMO_BUNDLE, on_invalid="stop")
    log = DecisionLog(path, chunk_rows=64)
    env = GuardedEnv(task.make_env(), guard, task, log=log, env_index=3)
    reports: list[tuple[int, int, dict[str, Any]]] = []
    for episode in range(EPISODES):
        env.reset(seed=episode)
        angle = 2 * np.pi * episode / EPISODES  # head off in a different direction each time
        heading = np.array([np.cos(angle), np.sin(angle)], dtype=np.float32)
        for step in range(STEPS):
            nominal = heading if (episode, step) != INVALID_AT else \
                np.array([np.nan, 0.0], dtype=np.float32)
            _, _, terminated, truncated, info = env.step(nominal)
            reports.append((episode, step, info["guardrail"]))
            assert not (terminated or truncated)
    env.close()
    assert not log.closed and log.pending == 0  # a log passed in is flushed, not closed
    log.close()
    assert log.parts_written == math.ceil(EPISODES * STEPS / 64)

    table = read_log(path)
    assert table.column_names == list(COLUMNS)
    cols = log_columns(table)
    assert len(table) == len(reports) == EPISODES * STEPS
    for i, (episode, step, r) in enumerate(reports):
        assert (cols["env"][i], cols["episode"][i], cols["step"][i]) == (3, episode, step)
        assert cols["tier"][i] == r["tier_code"] and cols["tier_label"][i] == r["tier"]
        assert [cols[c][i] for c in ("c1", "c2", "c3")] == list(r["triggers"].values())
        assert cols["accepted"][i] == r["accepted"] and cols["lock_steps"][i] == r["lock_steps"]
        for name in ("hard_risk_before", "soft_cost_before", "hard_risk_after",
                     "soft_cost_after", "disagreement", "clearance", "approach_speed"):
            assert _same(float(cols[name][i]), _nan_none(r[name])), (i, name)
        assert cols["seconds"][i] == r["seconds"] > 0
        assert cols["invalid_reason"][i] == r["invalid_reason"]
        np.testing.assert_array_equal(cols["executed_action"][i], r["executed_action"])
        np.testing.assert_array_equal(cols["nominal_action"][i], r["nominal_action"])
        change = float(np.linalg.norm(r["executed_action"].astype(np.float64)
                                      - r["nominal_action"].astype(np.float64)))
        assert _same(float(cols["action_change"][i]), change)
    assert np.all(np.diff(cols["wall_time"]) >= 0)
    invalid = INVALID_AT[0] * STEPS + INVALID_AT[1]
    assert cols["tier_label"][invalid] == "invalid"
    assert cols["invalid_reason"][invalid].startswith("nominal_action: expected finite")

    expected = Counter(r["tier"] for _, _, r in reports)
    assert {"gated", "soft", "recovery", "invalid"} <= set(expected), expected
    summary = summarize(table)
    assert {k: v["count"] for k, v in summary["tiers"].items() if v["count"]} == expected
    assert summary["decisions"] == EPISODES * STEPS and summary["episodes"] == EPISODES
    per_episode = Counter(e for e, _, r in reports if r["intervened"])
    assert [row["interventions"] for row in summary["per_episode"]] == \
        [per_episode[e] for e in range(EPISODES)]
    assert summary["interventions"]["total"] == sum(per_episode.values())
    seconds = np.array([r["seconds"] for _, _, r in reports]) * 1e6
    assert summary["latency_us"]["median"] == pytest.approx(np.median(seconds))
    assert summary["latency_us"]["max"] == pytest.approx(seconds.max())

    out = tmp_path / "timelines"
    assert main(["inspect", str(path), "--out", str(out), "--max-episodes", "2"]) == 0
    printed = capsys.readouterr().out
    for label, count in expected.items():
        assert f"{label:<14} {count:>8} " in printed, (label, printed)
    assert f"{EPISODES * STEPS} decisions, {EPISODES} episodes" in printed
    pngs = sorted(out.iterdir())
    assert [p.name for p in pngs] == ["env3-episode0000.png", "env3-episode0001.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_append_batch_matches_last_records(tmp_path: Path) -> None:
    """append_batch stores Guardrail.last_records() row by row, across chunk boundaries,
    with and without the optional invalid_reason key."""
    guard = guardrl.load(DEMO_BUNDLE)
    rng = np.random.default_rng(0)
    b = 10
    phi = np.tile(np.array([1.0, 0.0, -1.0, 0.2, 1.0, 2.0, 0.3], np.float32), (b, 1))
    phi[:, :4] += rng.normal(0, 0.2, (b, 4)).astype(np.float32)
    nominal = rng.uniform(-1, 1, (b, 2)).astype(np.float32)
    clearance = rng.uniform(0.05, 0.6, b)
    approach = rng.choice([-1.0, 1.0], b)
    path = tmp_path / "batch"
    calls = []
    with DecisionLog(path, chunk_rows=4) as log:
        for call in range(2):
            actions, tiers = guard.decide_batch(phi, nominal, clearance, approach)
            records = guard.last_records()
            if call == 0:
                records.pop("invalid_reason", None)  # a guard without the key: '' per row
            else:
                records["invalid_reason"] = [f"row {i}" for i in range(b)]
            log.append_batch(records, episode=call, step=np.arange(b) + 100, nominal=nominal,
                             executed=actions, clearance=clearance, approach=approach,
                             seconds=0.25)
            calls.append((actions, records))
        assert log.rows == 2 * b and log.pending == (2 * b) % 4
    assert len(part_files(path)) == math.ceil(2 * b / 4)
    cols = log_columns(read_log(path))
    for call, (actions, records) in enumerate(calls):
        rows = slice(call * b, (call + 1) * b)
        np.testing.assert_array_equal(cols["tier"][rows], records["tier"])
        for name in ("hard_risk_before", "soft_cost_before", "hard_risk_after",
                     "soft_cost_after", "disagreement", "accepted", "lock_steps"):
            np.testing.assert_array_equal(cols[name][rows], records[name])
        np.testing.assert_array_equal(np.stack([cols[c][rows] for c in ("c1", "c2", "c3")], 1),
                                      records["triggers"])
        np.testing.assert_array_equal(cols["env"][rows], np.arange(b))
        np.testing.assert_array_equal(cols["episode"][rows], call)
        np.testing.assert_array_equal(cols["step"][rows], np.arange(b) + 100)
        np.testing.assert_array_equal(cols["executed_action"][rows], actions)
        np.testing.assert_allclose(cols["action_change"][rows],
                                   np.linalg.norm(actions.astype(np.float64) - nominal, axis=1))
        np.testing.assert_array_equal(cols["clearance"][rows], clearance)
        assert np.all(cols["seconds"][rows] == 0.25)
        want = [""] * b if call == 0 else [f"row {i}" for i in range(b)]
        assert list(cols["invalid_reason"][rows]) == want
    with DecisionLog(tmp_path / "bad", chunk_rows=4) as log, \
            pytest.raises(InvalidInputError, match=r"append_batch: clearance: expected shape "
                                                   r"\(10,\), got \(3,\)"):
        log.append_batch(calls[0][1], episode=0, step=0, nominal=nominal,
                         executed=calls[0][0], clearance=clearance[:3], approach=approach,
                         seconds=0.1)


_CHILD = """
import sys
import guardrl.runtime.audit as audit
from guardrl.runtime.records import Decision, Tier, Triggers
lazy = "pyarrow" not in sys.modules  # the runtime imports pyarrow only when a log opens
log = audit.DecisionLog(sys.argv[1], chunk_rows=int(sys.argv[2]))
d = Decision(Tier.SOFT, 0.5, 1.0, 0.1, 0.9, 0.01, Triggers(True, False, False), True,
             2e-5, 0)
for i in range(int(sys.argv[3])):
    log.append(d, episode=i // 10, step=i % 10, nominal=[0.5, 0.0],
               executed=[0.0, 0.5], clearance=0.3, approach=0.1)
print(f"ready {log.parts_written} {log.pending} {lazy}", flush=True)
if sys.argv[4] == "kill":
    sys.stdin.readline()  # wait to be killed
# else: a normal exit without close(), which still writes the pending rows
"""


def test_sigkill_keeps_flushed_chunks(tmp_path: Path) -> None:
    """A writer killed with SIGKILL after N full chunks and a partial one leaves exactly the
    N chunks, readable (a normal exit without close() keeps the partial one too); importing
    the audit module does not import pyarrow."""
    chunk, full, partial = 16, 3, 7
    path = tmp_path / "killed"
    child = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(_CHILD), str(path), str(chunk),
         str(full * chunk + partial), "kill"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        line = child.stdout.readline().split()
        assert line == ["ready", str(full), str(partial), "True"], line
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    (path / ".part-000003.parquet.tmp").write_bytes(b"PAR1 torn write")  # a crash mid-write
    cols = log_columns(read_log(path))
    assert len(cols["step"]) == full * chunk
    np.testing.assert_array_equal(cols["episode"] * 10 + cols["step"], np.arange(full * chunk))
    assert set(cols["tier_label"]) == {"soft"}
    np.testing.assert_allclose(cols["action_change"], math.sqrt(0.5))
    with DecisionLog(path, chunk_rows=chunk, append=True) as log:  # a restart continues it
        log.append(Decision(Tier.GATED, *[math.nan] * 5, Triggers(False, False, False), False,
                            1e-5, 0), episode=0, step=0, nominal=[0.0, 0.0],
                   executed=[0.0, 0.0], clearance=1.0, approach=-1.0)
    assert [p.name for p in part_files(path)][-1] == f"part-{full:06d}.parquet"
    assert len(read_log(path)) == full * chunk + 1

    exited = tmp_path / "exited"
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(_CHILD), str(exited),
                           str(chunk), str(chunk + partial), "exit"],
                          capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.split() == ["ready", "1", str(partial), "True"]
    assert len(read_log(exited)) == chunk + partial  # the atexit hook flushed the rest


def test_runtime_imports_pyarrow_lazily() -> None:
    """No runtime module imports pyarrow at module level (a deployment without a log never
    loads it); the audit module imports it inside functions."""
    import ast

    root = Path(guardrl.runtime.audit.__file__).parent
    top = []
    for file in sorted(root.glob("*.py")):
        for node in ast.parse(file.read_text()).body:
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            top += [f"{file.name}: {n}" for n in names if n.split(".")[0] == "pyarrow"]
    assert not top, top


def test_bad_logs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope"
    with pytest.raises(ArtifactError, match=rf"^decision log {missing}: not found$"):
        read_log(missing)
    assert main(["inspect", str(missing)]) == 1
    assert capsys.readouterr().err == f"guardrl inspect: error: decision log {missing}: " \
                                      "not found\n"
    with pytest.raises(SystemExit):  # argparse: LOG is required
        main(["inspect"])
    assert "the following arguments are required: log" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ArtifactError, match=r"no part files \(part-NNNNNN.parquet\); not a "
                                            r"decision log, or nothing was flushed yet"):
        read_log(empty)
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "part-000000.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(ArtifactError, match=r"cannot read part-000000.parquet: the part is "
                                            r"damaged or not Parquet"):
        read_log(damaged)
    foreign = tmp_path / "foreign.parquet"
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"x": [1, 2]}), foreign)
    with pytest.raises(ArtifactError, match=r"foreign.parquet is not a decision-log part"):
        read_log(foreign)
    with pytest.raises(ConfigError, match=r"DecisionLog: .* is a file; a decision log is a "
                                          r"directory"):
        DecisionLog(foreign)
    with pytest.raises(ConfigError, match=r"chunk_rows must be an integer >= 1, got 0"):
        DecisionLog(tmp_path / "zero", chunk_rows=0)
    with pytest.raises(ConfigError, match=r"already holds a decision log \(1 part files\); "
                                          r"pass append=True"):
        DecisionLog(damaged)
    log = DecisionLog(tmp_path / "closed")
    log.close()
    d = Decision(Tier.GATED, *[math.nan] * 5, Triggers(False, False, False), False, 1e-5, 0)
    with pytest.raises(InvalidInputError, match=r"closed; no more appends"):
        log.append(d, episode=0, step=0, nominal=[0, 0], executed=[0, 0], clearance=1.0,
                   approach=0.0)
    assert json.loads(json.dumps(summarize({c: [] for c in ("tier", "seconds", "env",
                                                             "episode", "clearance")})))[
        "decisions"] == 0


def test_docstring_example_runs() -> None:
    result = doctest.testmod(guardrl.runtime.audit, raise_on_error=False)
    assert result.attempted >= 5
    assert result.failed == 0
