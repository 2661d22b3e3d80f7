"""ONNX export of the critic and the Recovery Actor: onnxruntime's outputs match the torch
networks they came from (and the guard's numpy copies) within 1e-5.

Uses the committed PointMaze Medium artifacts; no training.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from guardrl.experiments import artifacts
from guardrl.runtime import bundle
from guardrl.runtime.onnx_export import export_onnx
from guardrl.training.critic import load_critic
from guardrl.training.recovery import RecoveryActor, RecoveryConfig

ort = pytest.importorskip("onnxruntime", reason="the optional extra guardrl[onnx]")

ROOT = artifacts.ARTIFACTS / "pointmaze-medium"
ONLINE = ROOT / "online" / "seed0"
TOL = 1e-5


@pytest.fixture(scope="module")
def onnx_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("onnx")
    export_onnx(bundle.DEMO_BUNDLE, out)
    return out


def session(path: Path) -> Any:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def sample_inputs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """PointMaze-like features (ĝ on the unit circle, velocities, clearance) and actions,
    plus some far outside the training range (large logits and soft values)."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, n)
    away = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    vel = rng.uniform(-5, 5, (n, 2))
    approach = -(vel * away).sum(axis=1, keepdims=True)
    goal = rng.uniform(0, 12, (n, 1))
    clear = rng.uniform(-0.2, 1.0, (n, 1))
    phi = np.concatenate([away, vel, approach, goal, clear], axis=1).astype(np.float32)
    phi[: n // 10] *= 20.0  # out of range: saturating sigmoids and large softplus inputs
    action = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    return phi, action


@pytest.mark.parametrize(("name", "checkpoint"), [("critic", ONLINE / "critic.pt"),
                                                  ("reference_critic",
                                                   ROOT / "critic" / "critic.pt")])
def test_critic_parity(onnx_dir: Path, name: str, checkpoint: Path) -> None:
    critic, _ = load_critic(checkpoint)
    sess = session(onnx_dir / f"{name}.onnx")
    assert [i.name for i in sess.get_inputs()] == ["features", "action"]
    assert [o.name for o in sess.get_outputs()] == ["hard_risk", "soft_cost", "disagreement"]
    guard = bundle.read_bundle(bundle.DEMO_BUNDLE).guard()
    twin = guard.critic if name == "critic" else guard.reference
    for n in (1, 257, 4096):  # the batch axis is dynamic
        phi, action = sample_inputs(n, seed=n)
        got = sess.run(None, {"features": phi, "action": action})
        with torch.no_grad():
            want = critic.evaluate(torch.from_numpy(phi), torch.from_numpy(action))
        numpy_copy = twin.evaluate_pairs(phi, action)
        for g, w, c, label in zip(got, want, numpy_copy, ("hard", "soft", "dis"), strict=True):
            assert g.shape == (n,)
            # onnxruntime, torch and the guard's numpy kernel sum in their own orders, which
            # differ with the CPU: equal to float32 resolution (soft values of the
            # out-of-range inputs reach ~200, where 1 ulp is 1.5e-5; a 256-wide float32 sum
            # in another order differs by a few ulps: 2e-6 relative on an AMD EPYC)
            # the out-of-range rows (the first tenth, 20x the range) cancel large terms
            # down to small values, so their error is relative to those terms: 1e-4
            far = n // 10
            for other in (w.numpy(), c):
                np.testing.assert_allclose(g[far:], other[far:], rtol=1e-5, atol=TOL,
                                           err_msg=label)
                np.testing.assert_allclose(g[:far], other[:far], rtol=1e-4, atol=1e-4,
                                           err_msg=label)
    # the parity is not vacuous: the sample spans the critic's whole output range
    hard = sess.run(None, dict(zip(("features", "action"), sample_inputs(4096), strict=True)))[0]
    assert hard.min() < 0.05 and hard.max() > 0.95


def test_recovery_parity(onnx_dir: Path) -> None:
    payload = torch.load(ONLINE / "recovery.pt", map_location="cpu", weights_only=True)
    config = RecoveryConfig(**json.loads((ONLINE / "guard.json").read_text())["recovery"])
    actor = RecoveryActor(payload["feature_dim"], payload["action_dim"], config,
                          np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    actor.load_state_dict(payload["state_dict"])
    sess = session(onnx_dir / "recovery.onnx")
    assert [i.name for i in sess.get_inputs()] == ["features", "nominal_action"]
    guard = bundle.read_bundle(bundle.DEMO_BUNDLE).guard()
    assert guard.recovery is not None
    for n in (1, 300):
        phi, nominal = sample_inputs(n, seed=100 + n)
        (got,) = sess.run(None, {"features": phi, "nominal_action": nominal})
        with torch.no_grad():
            want = actor(torch.from_numpy(phi), torch.from_numpy(nominal)).numpy()
        assert got.shape == (n, 2)
        np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
        np.testing.assert_allclose(got, guard.recovery(phi, nominal), rtol=0, atol=TOL)
        assert np.all(got >= -1.0) and np.all(got <= 1.0)
    assert np.abs(got - nominal).max() > 0.05  # the actor does move actions


def test_guard_json_describes_the_files(onnx_dir: Path) -> None:
    meta = json.loads((onnx_dir / "guard.json").read_text())
    assert meta["format"] == bundle.FORMAT and meta["format_version"] == bundle.FORMAT_VERSION
    assert meta["onnx_files"] == {"critic": "critic.onnx",
                                  "reference_critic": "reference_critic.onnx",
                                  "recovery": "recovery.onnx"}
    assert meta["feature_spec"]["feature_dim"] == 7 and meta["feature_spec"]["action_dim"] == 2
    assert meta["guard_config"]["candidates"] == 64
    assert "arrays" not in meta


def test_cli_export_onnx(tmp_path: Path) -> None:
    from guardrl import cli

    code = cli.main(["export", "pointmaze-medium", "--run-dir", str(ROOT), "--out",
                     str(tmp_path / "g.guardrl"), "--onnx", str(tmp_path / "onnx")])
    assert code == 0
    names = sorted(p.name for p in (tmp_path / "onnx").iterdir())
    assert names == ["critic.onnx", "guard.json", "recovery.onnx", "reference_critic.onnx"]
