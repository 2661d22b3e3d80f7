"""Regenerate the golden files of ``tests/test_golden.py`` (run only when behaviour is
meant to change, and say so in the commit).

    .venv/bin/python tests/golden/make_golden.py

It records the inputs a guard sees on nominal rollouts of the committed PointMaze Medium
demo artifacts (``states.npz``), then writes what the public API answers on them: the
bundle's member bytes and sha256, the decisions of the committed guard (single with its
lock, batched with and without a ``RecoveryLock``, at the preset config and at a
sensitive config that exercises the soft correction), every task × stage preset and the
``--help`` of every stage. The recording part uses the adapter and nominal loaders; the
rest goes through the same functions as the test (``tests/golden/golden_api.py``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import golden_api  # noqa: E402


def record_states(episodes: int = 6, seed0: int = 777_000) -> dict[str, np.ndarray]:
    """Inputs (features, nominal action, clearance, gate approach) along nominal rollouts."""
    from guardrl.nominal.load import run_nominal_factory
    from guardrl.tasks import make_task
    task = make_task("pointmaze-medium")
    env = task.make_env()
    nominal = run_nominal_factory(task, golden_api.ARTIFACT_RUN)(env)
    rows: dict[str, list] = {"features": [], "nominal": [], "clearance": [], "approach": [],
                             "episode": []}
    for e in range(episodes):
        obs, _ = task.reset(env, seed0 + e)
        geometry = task.geometry(env, obs)
        for _ in range(task.max_episode_steps):
            act = getattr(nominal, "act", None)
            proposal = np.asarray(act(obs, geometry) if callable(act) else nominal(obs),
                                  dtype=np.float32)
            rows["features"].append(task.features(geometry))
            rows["nominal"].append(proposal)
            rows["clearance"].append(geometry.clearance)
            rows["approach"].append(task.gate_approach(geometry.approach_speed, geometry.away,
                                                       proposal))
            rows["episode"].append(e)
            obs, _, terminated, truncated, _ = env.step(proposal)
            geometry = task.geometry(env, obs, proposal)
            if terminated or truncated:
                break
    env.close()
    return {
        "features": np.asarray(rows["features"], dtype=np.float64),
        "nominal": np.asarray(rows["nominal"], dtype=np.float32),
        "clearance": np.asarray(rows["clearance"], dtype=np.float64),
        "approach": np.asarray(rows["approach"], dtype=np.float64),
        "episode": np.asarray(rows["episode"], dtype=np.int64),
    }


def main() -> None:
    states = record_states()
    np.savez_compressed(HERE / "states.npz", **states)
    print(f"states: {len(states['clearance'])} rows")
    bundle = golden_api.bundle_digest(HERE / "_tmp.guardrl")
    (HERE / "_tmp.guardrl").unlink()
    (HERE / "bundle.json").write_text(json.dumps(bundle, indent=1, sort_keys=True) + "\n")
    decisions = golden_api.decisions(states)
    np.savez_compressed(HERE / "decisions.npz", **decisions)
    tiers = {k: np.bincount(v.ravel(), minlength=7).tolist() for k, v in decisions.items()
             if k.endswith("/tier")}
    print(f"decisions: tier counts {tiers}")
    (HERE / "presets.json").write_text(
        json.dumps(golden_api.presets(), indent=1, sort_keys=True) + "\n")
    (HERE / "help.json").write_text(json.dumps(golden_api.helps(), indent=1, sort_keys=True) + "\n")
    written = sorted(HERE.glob("*.json")) + sorted(HERE.glob("*.npz"))
    print("wrote", ", ".join(p.name for p in written))


if __name__ == "__main__":
    main()
