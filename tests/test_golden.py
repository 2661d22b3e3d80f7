"""Golden files: behaviour that a refactoring must not change.

The files in ``tests/golden/`` were written by ``tests/golden/make_golden.py`` before the
package was redrawn into layers. This test recomputes them through the public API only
(``tests/golden/golden_api.py``) and compares: the bundle a fresh ``guardrl export`` writes
(every member's sha256), the committed guard's actions, tiers and decision records on
recorded states (single, batched, batched with a ``RecoveryLock``; preset and sensitive
thresholds), every task × stage preset and every stage's ``--help``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).resolve().parent / "golden"
sys.path.insert(0, str(GOLDEN))

import golden_api  # noqa: E402


@pytest.fixture(scope="module")
def states() -> dict[str, np.ndarray]:
    with np.load(GOLDEN / "states.npz") as data:
        return {k: data[k] for k in data.files}


def test_bundle_export_is_byte_identical(tmp_path: Path) -> None:
    expected = json.loads((GOLDEN / "bundle.json").read_text())
    assert golden_api.bundle_digest(tmp_path / "guard.guardrl") == expected


def test_decisions_match_golden(states: dict[str, np.ndarray]) -> None:
    got = golden_api.decisions(states)
    with np.load(GOLDEN / "decisions.npz") as data:
        expected = {k: data[k] for k in data.files}
    assert sorted(got) == sorted(expected)
    # the sensitive config really exercises every tier the golden file is meant to cover
    tiers = set(expected["sensitive/single/tier"].tolist())
    assert {0, 1, 2, 3, 4} <= tiers
    for key, value in expected.items():
        g = np.asarray(got[key])
        if value.dtype.kind != "f":
            np.testing.assert_array_equal(g, value, err_msg=key)
        elif key.startswith("sensitive/"):
            # the demo guard refines with λ_S = λ_a = 0, so where the hinge is met the
            # normalised step ∇L/(‖∇L‖ + ε) of Eq. 4.19 points where float32 rounding says,
            # and rounding differs with the CPU's BLAS kernels (an AMD EPYC's OpenBLAS moves
            # 9 of 2,874 action components by up to 1.6e-3, every tier the same): a few
            # such components may move within the step size, all the rest by the last bit
            off = ~np.isclose(g, value, rtol=1e-6, atol=1e-6, equal_nan=True)
            assert off.mean() <= 0.01, f"{key}: {off.sum()} of {off.size} values moved"
            np.testing.assert_allclose(g, value, rtol=0, atol=5e-3, err_msg=key)
        else:  # float32 numerics: tolerate another CPU's last bit
            np.testing.assert_allclose(g, value, rtol=1e-6, atol=1e-6, err_msg=key)


def test_presets_match_golden() -> None:
    expected = json.loads((GOLDEN / "presets.json").read_text())
    assert golden_api.presets() == expected


def test_stage_help_matches_golden() -> None:
    expected = json.loads((GOLDEN / "help.json").read_text())
    got = golden_api.helps()
    assert sorted(got) == sorted(expected)
    for key in expected:
        assert got[key] == expected[key], key
