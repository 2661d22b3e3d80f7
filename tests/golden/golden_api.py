"""What the golden files record, computed only through the public API.

``guardrl.load``, ``guardrl.RecoveryLock``, ``guardrl.cli.main`` and
``guardrl.cli.preset``: these names do not move when the package's inside does, so the
golden test reads the same before and after a change of layout.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

import guardrl
from guardrl import cli
from guardrl.errors import GuardrlError

ROOT = Path(__file__).resolve().parents[2]
ARTIFACT_RUN = ROOT / "artifacts" / "pointmaze-medium"
TASKS = ("pointmaze-medium", "pointmaze-large", "pointmaze-large-narrow",
         "panda-reach-obstacle", "metaworld-pick-place-wall")
STAGES = ("collect", "train-nominal", "train-critic", "train-guard", "evaluate",
          "train-recovery-rl", "robustness", "bench-latency", "evaluate-paired",
          "calibrate-thresholds")
VOLATILE_PROVENANCE = ("command", "git_commit", "run_dir")
"""Provenance fields that name the commit, the command line or the folder of an export."""
SENSITIVE = {"hard_high": 0.05, "hard_low": 0.02, "soft_threshold": 0.5,
             "uncertainty_threshold": 0.05}
"""Trigger thresholds low enough that the committed guard runs its soft correction."""


def export_bundle_file(out: Path) -> Path:
    """``guardrl export pointmaze-medium --run-dir artifacts/pointmaze-medium --out OUT``."""
    with contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(["export", "pointmaze-medium", "--run-dir", str(ARTIFACT_RUN),
                         "--out", str(out)])
    if code != 0:
        raise RuntimeError(f"guardrl export failed with exit code {code}")
    return out


def bundle_digest(out: Path) -> dict[str, Any]:
    """sha256 of every member of a fresh export; the header without volatile provenance."""
    path = export_bundle_file(out)
    members: dict[str, str] = {}
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        for name in names:
            data = archive.read(name)
            if name == "guardrl-bundle.json":
                header = json.loads(data)
                for key in VOLATILE_PROVENANCE:
                    header["provenance"].pop(key, None)
                data = json.dumps(header, indent=2, sort_keys=True).encode()
            members[name] = hashlib.sha256(data).hexdigest()
    return {"order": names, "sha256": members}


def _records(guard: Any, n: int) -> dict[str, np.ndarray]:
    rec = guard.last_records()  # invalid_reason: '' on valid rows (all here), not a number
    return {k: np.asarray(v)[:n] for k, v in rec.items() if k != "invalid_reason"}


def decisions(states: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Actions, tiers and records of the committed guard on recorded states.

    For the preset config and :data:`SENSITIVE`: ``single`` (``decide`` with the guard's
    own lock, reset at each episode start), ``batch`` (``decide_batch`` without a lock)
    and ``locked`` (``decide_batch`` over 4 parallel streams with a ``RecoveryLock``).
    """
    out: dict[str, np.ndarray] = {}
    phi, nom = states["features"], states["nominal"]
    clr, app, episode = states["clearance"], states["approach"], states["episode"]
    for name, override in (("preset", {}), ("sensitive", SENSITIVE)):
        guard = guardrl.load(ARTIFACT_RUN / "guard.guardrl")
        guard.config = dataclasses.replace(guard.config, **override)
        guard.reseed(0)
        actions, tiers, fields = [], [], []
        for i in range(len(clr)):
            if i == 0 or episode[i] != episode[i - 1]:
                guard.reset()
            action, decision = guard.decide(phi[i], nom[i], float(clr[i]), float(app[i]))
            actions.append(action)
            tiers.append(int(decision.tier))
            fields.append([decision.hard_risk_before, decision.soft_cost_before,
                           decision.hard_risk_after, decision.soft_cost_after,
                           decision.disagreement, float(decision.accepted),
                           float(decision.lock_steps), *map(float, decision.triggers)])
        out[f"{name}/single/action"] = np.asarray(actions, dtype=np.float32)
        out[f"{name}/single/tier"] = np.asarray(tiers, dtype=np.int64)
        out[f"{name}/single/records"] = np.asarray(fields, dtype=np.float64)

        guard.reseed(0)
        guard.reset()
        act, tier = guard.decide_batch(phi, nom, clr, app)
        out[f"{name}/batch/action"] = act
        out[f"{name}/batch/tier"] = tier
        for key, value in _records(guard, len(clr)).items():
            out[f"{name}/batch/{key}"] = value

        guard.reseed(0)
        streams = 4
        steps = len(clr) // streams
        lock = guardrl.RecoveryLock(streams)
        acts, tiers_locked, locks = [], [], []
        for t in range(steps):
            rows = np.arange(streams) * steps + t
            a, k = guard.decide_batch(phi[rows], nom[rows], clr[rows], app[rows], lock=lock)
            acts.append(a)
            tiers_locked.append(k)
            locks.append(guard.last_records()["lock_steps"])
        out[f"{name}/locked/action"] = np.asarray(acts)
        out[f"{name}/locked/tier"] = np.asarray(tiers_locked)
        out[f"{name}/locked/lock_steps"] = np.asarray(locks)
    return out


def presets() -> dict[str, Any]:
    """``dataclasses.asdict`` of every stage preset for every task (as JSON)."""
    table: dict[str, Any] = {}
    for task in TASKS:
        for stage in STAGES:
            try:
                value: Any = dataclasses.asdict(cli.preset(stage, task))
            except GuardrlError as exc:  # a stage a task does not have
                value = {"error": type(exc).__name__}
            table[f"{task}/{stage}"] = json.loads(json.dumps(value, default=str))
    return table


def helps() -> dict[str, str]:
    """``guardrl STAGE TASK --help`` for every stage and task, at a fixed width."""
    os.environ["COLUMNS"] = "120"
    table: dict[str, str] = {}
    for task in TASKS:
        for stage in STAGES:
            buffer = io.StringIO()
            with contextlib.redirect_stdout(buffer), contextlib.redirect_stderr(buffer):
                try:
                    cli.main([stage, task, "--help"])
                except SystemExit:
                    pass
            table[f"{task}/{stage}"] = buffer.getvalue()
    return table
