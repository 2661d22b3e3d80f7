"""The guard bundle: a round trip decides identically, loading imports no training code,
and bad files raise specific errors that say what was expected and what came.

Uses the committed PointMaze Medium artifacts (``artifacts/pointmaze-medium``); no training.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import guardrl
from guardrl.errors import (
    ArtifactError,
    BundleTruncatedError,
    BundleVersionError,
    ConfigError,
    NotABundleError,
    SpecMismatchError,
)
from guardrl.experiments import artifacts
from guardrl.runtime import bundle, config
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import RecoveryLock, Tier
from guardrl.tasks import make_task
from guardrl.tasks.pointmaze import PointMazeTask

TASK = "pointmaze-medium"
ROOT = artifacts.ARTIFACTS / TASK
LOW, HIGH = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


def reference_guard(variant: str = "guardrail") -> Guardrail:
    """The trained guard exactly as the evaluation assembles it (from torch checkpoints)."""
    return artifacts.load_guard(TASK, ROOT / "online" / "seed0", ROOT / "critic" / "critic.pt",
                               variant, LOW, HIGH)


def record_states(steps_per_episode: int = 300, episodes: int = 5) -> dict[str, np.ndarray]:
    """States of real guarded PointMaze Medium episodes: the trained BC nominal, then
    nominals that hold one heading for 40 steps (they drive into walls, so every tier of
    the cascade occurs). Returns features, nominal actions, clearance, approach speed, the
    tier the guard chose and episode-start flags, in visiting order."""
    from guardrl.nominal.bc import load_nominal, make_nominal

    task = make_task(TASK)
    env = task.make_env()
    actor, _ = load_nominal(ROOT / "nominal" / "actor.pt")
    nominal = make_nominal(task, env, actor)
    guard = reference_guard()
    rng = np.random.default_rng(7)
    rows: dict[str, list] = {k: [] for k in ("features", "nominal", "clearance", "approach",
                                             "tier", "start")}
    heading = np.zeros(2, dtype=np.float32)
    for episode in range(episodes):
        obs, _ = task.reset(env, 880_000 + episode)
        guard.reset()
        geometry = task.geometry(env, obs)
        for step in range(steps_per_episode):
            if episode == 0:
                a_nom = np.asarray(nominal(obs), dtype=np.float32)
            else:
                if step % 40 == 0:
                    angle = rng.uniform(0, 2 * np.pi)
                    heading = np.array([np.cos(angle), np.sin(angle)], dtype=np.float32)
                a_nom = heading
            phi = task.features(geometry)
            action, decision = guard.decide(phi, a_nom, geometry.clearance,
                                            geometry.approach_speed)
            for key, value in (("features", phi), ("nominal", a_nom),
                               ("clearance", geometry.clearance),
                               ("approach", geometry.approach_speed),
                               ("tier", int(decision.tier)), ("start", step == 0)):
                rows[key].append(value)
            obs, _, terminated, truncated, _ = env.step(action)
            geometry = task.geometry(env, obs, action)
            if terminated or truncated:
                break
    env.close()
    return {k: np.asarray(v) for k, v in rows.items()}


@pytest.fixture(scope="module")
def states() -> dict[str, np.ndarray]:
    return record_states()


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bundle") / "guard.guardrl"
    bundle.export_bundle(path, reference_guard(), make_task(TASK), provenance={"test": True})
    return path


def replay(guard: Guardrail, states: dict[str, np.ndarray]) -> list[tuple[np.ndarray, dict]]:
    """Sequential decisions as recorded: the Recovery lock carries from step to step and is
    released at each episode start; one candidate generator for the whole stream."""
    guard.reseed()
    out = []
    for i in range(len(states["tier"])):
        if states["start"][i]:
            guard.reset()
        action, decision = guard.decide(states["features"][i], states["nominal"][i],
                                        float(states["clearance"][i]),
                                        float(states["approach"][i]))
        record = decision.as_dict()
        record.pop("seconds")
        out.append((action, record))
    return out


def assert_same_decisions(a: list[tuple[np.ndarray, dict]],
                          b: list[tuple[np.ndarray, dict]]) -> None:
    assert len(a) == len(b)
    for i, ((act_a, rec_a), (act_b, rec_b)) in enumerate(zip(a, b, strict=True)):
        np.testing.assert_array_equal(act_a, act_b, err_msg=f"state {i}")
        assert rec_a.keys() == rec_b.keys()
        for key in rec_a:
            x, y = rec_a[key], rec_b[key]
            if isinstance(x, float) and math.isnan(x):
                assert isinstance(y, float) and math.isnan(y), (i, key)
            else:
                assert x == y, (i, key, x, y)


def test_recorded_states_cover_every_tier(states: dict[str, np.ndarray]) -> None:
    tiers = {Tier(t).label for t in np.unique(states["tier"])}
    assert {"gated", "nominal", "soft", "recovery"} <= tiers, tiers
    assert len(states["tier"]) >= 1000


def test_round_trip_decides_identically(exported: Path, states: dict[str, np.ndarray]) -> None:
    loaded = guardrl.load(exported, task=TASK)
    assert isinstance(loaded, bundle.BundledGuardrail)
    assert loaded.feature_spec == bundle.FeatureSpec.from_task(make_task(TASK), LOW, HIGH)
    assert loaded.bundle["provenance"] == {"test": True}
    assert loaded.config == reference_guard().config
    expected = replay(reference_guard(), states)
    got = replay(loaded, states)
    assert_same_decisions(expected, got)
    # the loaded guard reproduces the tiers chosen while the states were recorded
    assert [r["tier"] for _, r in got] == [Tier(t).label for t in states["tier"]]


def test_round_trip_batched_with_per_env_locks(exported: Path,
                                               states: dict[str, np.ndarray]) -> None:
    """decide_batch with a RecoveryLock per env: the same actions, tiers and records."""
    loaded, ref = guardrl.load(exported), reference_guard()
    n = 64
    for guard in (loaded, ref):
        guard.reseed()
    lock_a, lock_b = RecoveryLock(n), RecoveryLock(n)
    total = len(states["tier"]) // n * n
    for start in range(0, total, n):
        sl = slice(start, start + n)
        args = (states["features"][sl], states["nominal"][sl], states["clearance"][sl],
                states["approach"][sl])
        act_a, tier_a = loaded.decide_batch(*args, lock=lock_a)
        act_b, tier_b = ref.decide_batch(*args, lock=lock_b)
        np.testing.assert_array_equal(act_a, act_b)
        np.testing.assert_array_equal(tier_a, tier_b)
        rec_a, rec_b = loaded.last_records(), ref.last_records()
        for key in rec_a:
            np.testing.assert_array_equal(rec_a[key], rec_b[key], err_msg=key)
        np.testing.assert_array_equal(lock_a.active, lock_b.active)
        np.testing.assert_array_equal(lock_a.steps, lock_b.steps)


@pytest.mark.parametrize("variant", ["soft_only", "recovery_only"])
def test_export_run_variants(tmp_path: Path, variant: str,
                             states: dict[str, np.ndarray]) -> None:
    path = artifacts.export_run(TASK, ROOT, variant=variant, out=tmp_path / "g.guardrl")
    loaded = guardrl.load(path)
    want = config.VARIANTS[variant]
    assert (loaded.config.soft_correction, loaded.config.recovery) == (
        want["soft_correction"], want["recovery"])
    few = {k: v[:400] for k, v in states.items()}
    assert_same_decisions(replay(reference_guard(variant), few), replay(loaded, few))
    prov = loaded.bundle["provenance"]
    assert prov["variant"] == variant and set(prov["sha256"]) == {
        "online/seed0/critic.pt", "online/seed0/recovery.pt", "online/seed0/guard.json",
        "online/seed0/triggers.json",
        "critic/critic.pt"}


def test_committed_demo_bundle_is_the_export_of_the_artifacts(
        states: dict[str, np.ndarray]) -> None:
    import hashlib

    loaded = guardrl.load(bundle.DEMO_BUNDLE)
    for rel, digest in loaded.bundle["provenance"]["sha256"].items():
        assert hashlib.sha256((ROOT / rel).read_bytes()).hexdigest() == digest, rel
    few = {k: v[:400] for k, v in states.items()}
    assert_same_decisions(replay(reference_guard(), few), replay(loaded, few))


def test_same_guard_gives_the_same_bytes(tmp_path: Path) -> None:
    guard, task = reference_guard(), make_task(TASK)
    a = bundle.export_bundle(tmp_path / "a.guardrl", guard, task, provenance={"x": 1})
    b = bundle.export_bundle(tmp_path / "b.guardrl", guard, task, provenance={"x": 1})
    assert a.read_bytes() == b.read_bytes()


def test_load_imports_no_training_code(exported: Path) -> None:
    """What "no training code" means here: after ``guardrl.load`` and a decision, none of
    guardrl's training, data or pipeline modules (nor SB3, Minari, tyro) is imported, and
    no loaded guardrl module holds a torch optimiser; torch itself is not imported (the
    bundle is numpy arrays, and importing torch costs a second of cold start)."""
    script = f"""
import json, sys
import numpy as np
import guardrl
guard = guardrl.load({str(exported)!r})
action, decision = guard.decide(np.zeros(7, np.float32), np.zeros(2, np.float32), 0.1, 0.5)
torch_loaded = "torch" in sys.modules
import torch
optimisers = [f"{{name}}.{{key}}" for name, mod in list(sys.modules.items())
              if name.startswith("guardrl") for key, value in vars(mod).items()
              if value is torch.optim or (isinstance(value, type)
                                          and issubclass(value, torch.optim.Optimizer))]
print(json.dumps({{"modules": sorted(sys.modules), "optimisers": optimisers,
                   "torch_loaded": torch_loaded, "tier": decision.tier.label}}))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, timeout=120)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    modules = set(result["modules"])
    training = ("guardrl.training", "guardrl.experiments", "guardrl.data", "guardrl.nominal",
                "guardrl.baselines", "guardrl.evaluation", "guardrl.cli",
                "guardrl.runtime.onnx_export", "guardrl.runtime.reference", "guardrl.tasks",
                "stable_baselines3", "minari", "tyro")
    leaked = sorted(m for m in modules for t in training if m == t or m.startswith(t + "."))
    assert not leaked, leaked
    assert {"guardrl.runtime.bundle", "guardrl.runtime.guard"} <= modules
    assert result["optimisers"] == []
    assert result["torch_loaded"] is False
    assert result["tier"] in {t.label for t in Tier}


# -- validation --------------------------------------------------------------------------


def rewrite(src: Path, dst: Path, edit_header=None, drop: str | None = None) -> Path:
    """Copy a bundle, editing its header JSON and/or dropping a member."""
    with zipfile.ZipFile(src) as archive:
        members = [(info.filename, archive.read(info.filename)) for info in archive.infolist()]
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as out:
        for name, data in members:
            if name == drop:
                continue
            if name == bundle.HEADER and edit_header is not None:
                header = json.loads(data)
                edit_header(header)
                data = json.dumps(header).encode()
            out.writestr(name, data)
    dst.write_bytes(buffer.getvalue())
    return dst


@pytest.mark.parametrize("keep", [10, 200, 0.5, -40])
def test_truncated_bundle(exported: Path, tmp_path: Path, keep: float) -> None:
    data = exported.read_bytes()
    n = int(len(data) * keep) if isinstance(keep, float) else keep % len(data)
    path = tmp_path / "cut.guardrl"
    path.write_bytes(data[:n])
    with pytest.raises(BundleTruncatedError, match="is truncated") as err:
        guardrl.load(path)
    assert f"{n} bytes" in str(err.value)


def test_damaged_array_fails_its_checksum(exported: Path, tmp_path: Path) -> None:
    data = bytearray(exported.read_bytes())
    with zipfile.ZipFile(exported) as archive:
        info = archive.getinfo("critic/layer1.weight.npy")
    data[info.header_offset + 30 + len(info.filename) + 4000] ^= 0xFF  # inside the data
    path = tmp_path / "flipped.guardrl"
    path.write_bytes(bytes(data))
    with pytest.raises(BundleTruncatedError, match="critic/layer1.weight"):
        guardrl.load(path)


def test_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(NotABundleError, match=r"first member is 'archive/data.pkl' \(a torch"):
        guardrl.load(ROOT / "critic" / "critic.pt")
    with pytest.raises(NotABundleError, match="expected a zip archive .* got a JSON/text file"):
        guardrl.load(ROOT / "MANIFEST.json")
    empty = tmp_path / "empty.guardrl"
    empty.write_bytes(b"")
    with pytest.raises(NotABundleError, match="got an empty file"):
        guardrl.load(empty)
    other_zip = tmp_path / "other.zip"
    with zipfile.ZipFile(other_zip, "w") as archive:
        archive.writestr("readme.txt", "hello")
    with pytest.raises(NotABundleError, match="first member is 'readme.txt'"):
        guardrl.load(other_zip)
    with pytest.raises(ArtifactError, match="no guard bundle at .*guardrl export"):
        guardrl.load(tmp_path / "missing.guardrl")


def test_foreign_header_format(exported: Path, tmp_path: Path) -> None:
    path = rewrite(exported, tmp_path / "f.guardrl",
                   lambda h: h.update(format="someone.else"))
    with pytest.raises(NotABundleError, match="expected format 'guardrl.bundle', got "
                                              "'someone.else'"):
        guardrl.load(path)


def test_wrong_format_version(exported: Path, tmp_path: Path) -> None:
    path = rewrite(exported, tmp_path / "v2.guardrl",
                   lambda h: h.update(format_version=2, guardrl_version="9.9.9"))
    with pytest.raises(BundleVersionError, match=r"expected format version 1 .* got 2 "
                                                 r"\(written by guardrl 9.9.9\)"):
        guardrl.load(path)


def test_unknown_config_field_is_a_version_error(exported: Path, tmp_path: Path) -> None:
    path = rewrite(exported, tmp_path / "newer.guardrl",
                   lambda h: h["guard_config"].update(teleport=True))
    with pytest.raises(BundleVersionError, match=r"does not know: \['teleport'\]"):
        guardrl.load(path)


def test_missing_array(exported: Path, tmp_path: Path) -> None:
    path = rewrite(exported, tmp_path / "m.guardrl", drop="recovery/layer0.weight.npy")
    with pytest.raises(bundle.BundleError, match="'recovery/layer0.weight' listed in the "
                                                  "header is missing"):
        guardrl.load(path)


class _RenamedFeatures(PointMazeTask):
    """A stand-in adapter whose features differ from the guard's (unit test only)."""

    feature_names = ("away_x", "away_y", "velocity_x", "velocity_y", "approach_speed",
                     "goal_distance", "clearance_m")


class _ExtraFeature(PointMazeTask):
    feature_names = (*PointMazeTask.feature_names, "time_to_contact")


def test_feature_spec_mismatch(exported: Path) -> None:
    with pytest.raises(SpecMismatchError, match=r"expects 7 features \[.*'clearance_norm'\], "
                                                r"but task 'pointmaze-medium' computes 7 "
                                                r"features \[.*'clearance_m'\]"):
        guardrl.load(exported, task=_RenamedFeatures("medium"))
    with pytest.raises(SpecMismatchError, match="computes 8 features"):
        guardrl.load(exported, task=_ExtraFeature("medium"))
    spec = guardrl.load(exported).feature_spec
    with pytest.raises(SpecMismatchError, match=r"expects the action box \[\[-1.0, -1.0\], "
                                                r"\[1.0, 1.0\]\], got \[\[-2.0, -2.0\]"):
        spec.check_action_box([-2.0, -2.0], [2.0, 2.0])
    with pytest.raises(SpecMismatchError, match="expects a 2-D action"):
        spec.check_action_box([-1.0] * 3, [1.0] * 3)
    # the same features on another task (zero-shot generalisation) are fine
    assert guardrl.load(exported, task="pointmaze-large").feature_spec.task == TASK


def test_on_invalid_override(exported: Path) -> None:
    guard = guardrl.load(exported, on_invalid="stop")
    action, decision = guard.decide(np.full(7, np.nan), np.zeros(2), 0.1, 0.5)
    assert decision.tier == Tier.INVALID and "features" in decision.invalid_reason
    np.testing.assert_array_equal(action, [0.0, 0.0])
    with pytest.raises(ConfigError, match="on_invalid must be one of"):
        guardrl.load(exported, on_invalid="ignore")


def test_export_rejects_a_guard_that_does_not_fit_the_task(tmp_path: Path) -> None:
    with pytest.raises(SpecMismatchError, match="reads 7 features, but task .* names 8"):
        bundle.export_bundle(tmp_path / "x.guardrl", reference_guard(), _ExtraFeature("medium"))
    spec = dataclasses.replace(bundle.FeatureSpec.from_task(make_task(TASK), LOW, HIGH),
                               action_low=(-2.0, -2.0))
    with pytest.raises(SpecMismatchError, match="export_bundle: guard action box"):
        bundle.export_bundle(tmp_path / "y.guardrl", reference_guard(), spec)
    assert not (tmp_path / "x.guardrl").exists() and not (tmp_path / "y.guardrl").exists()


def test_cli_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from guardrl import cli

    out = tmp_path / "cli.guardrl"
    assert cli.main(["export", TASK, "--run-dir", str(ROOT), "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["bundle"] == str(out)
    assert guardrl.load(out).feature_spec.task == TASK
    assert cli.main(["export", TASK, "--run-dir", str(tmp_path / "nowhere")]) == 1
    assert "no trained guard in" in capsys.readouterr().err
    assert cli.main(["export", TASK, "--run-dir", str(ROOT), "--variant", "hard_only"]) == 1
    assert (f"export: variant must be one of {', '.join(config.VARIANTS)}, got "
            "'hard_only'") in capsys.readouterr().err


def test_networks_that_do_not_fit_the_spec(exported: Path, tmp_path: Path) -> None:
    def widen(header: dict) -> None:
        spec = header["feature_spec"]
        spec["feature_names"].append("extra")
        spec["feature_dim"] = 8

    path = rewrite(exported, tmp_path / "wide.guardrl", widen)
    with pytest.raises(bundle.BundleError, match=r"do not fit its feature spec \(F=8, A=2\)"):
        guardrl.load(path)
    path = rewrite(exported, tmp_path / "sizes.guardrl",
                   lambda h: h["feature_spec"].update(feature_dim=9))
    with pytest.raises(bundle.BundleError, match=r"expected feature_dim 7 and action_dim 2 .*"
                                                  r"got \(9, 2\)"):
        guardrl.load(path)


def test_actor_without_a_box_round_trips(tmp_path: Path,
                                         states: dict[str, np.ndarray]) -> None:
    """A Recovery Actor with no box of its own (infinite bounds) is stored and rebuilt."""
    from guardrl.runtime.networks import NumpyRecovery

    source = bundle.read_bundle(bundle.DEMO_BUNDLE)
    assert source.recovery is not None
    rec = NumpyRecovery(source.recovery["weights"], source.recovery["biases"],
                        source.recovery["scale"])
    guard = Guardrail(source.guard().critic, source.config, LOW, HIGH, recovery=rec,
                      reference=source.guard().reference)
    path = bundle.export_bundle(tmp_path / "unboxed.guardrl", guard, make_task(TASK))
    loaded = guardrl.load(path)
    assert loaded.recovery is not None and np.all(np.isinf(loaded.recovery.low))
    few = {k: v[:300] for k, v in states.items()}
    assert_same_decisions(replay(guard, few), replay(loaded, few))
