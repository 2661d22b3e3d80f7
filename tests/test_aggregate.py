"""The 95% interval over training seeds × episodes (``guardrl.evaluation.aggregate``):
exact properties on synthetic matrices, hand-computed small cases, and the fields
``guardrl evaluate`` writes per row."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from guardrl.evaluation.aggregate import seed_episode_ci, seed_episode_cis, summarize_with_cis
from guardrl.evaluation.faults import robustness_markdown
from guardrl.evaluation.report import methods_table
from guardrl.evaluation.rollout import (
    EPISODE_METRICS,
    EpisodeMetrics,
    bootstrap_mean_ci,
    summarize,
)

REPS = 2_000  # enough for the properties below; the default (10,000) in the last tests


def bernoulli(shape: tuple[int, int], p: float, seed: int) -> np.ndarray:
    return (np.random.default_rng(seed).random(shape) < p).astype(np.float64)


def width(y: np.ndarray) -> float:
    _, low, high = seed_episode_ci(y, reps=REPS)
    return high - low


@pytest.mark.parametrize("seed", range(6))
def test_the_interval_contains_the_mean(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for y in (bernoulli((3, 100), 0.3, seed), bernoulli((5, 40), 0.02, seed),
              rng.normal(240.0, 30.0, (3, 100)), rng.poisson(4.0, (2, 50)).astype(float)):
        mean, low, high = seed_episode_ci(y, reps=REPS)
        assert mean == pytest.approx(y.mean(), abs=1e-12)
        assert low <= mean <= high
        assert y.min() <= low < high <= y.max()


def test_hand_computed_small_cases() -> None:
    # one seed, episodes (0, 1): resampled means 0, ½, 1 with P ¼, ½, ¼ → [0, 1]
    assert seed_episode_ci([[0.0, 1.0]], reps=REPS) == (0.5, 0.0, 1.0)
    # one episode, seeds (0, 1): the same through the seed draw
    assert seed_episode_ci([[0.0], [1.0]], reps=REPS) == (0.5, 0.0, 1.0)
    # crossed: the four cells' resampled means lie on the grid k/4
    _, low, high = seed_episode_ci([[0.0, 1.0], [0.0, 1.0]], reps=REPS)
    assert (low, high) == (0.0, 1.0)


def test_an_all_equal_matrix_gives_a_zero_width_interval() -> None:
    for value in (0.0, 1.0, 0.1, 240.97333333333333):
        y = np.full((3, 100), value)
        mean, low, high = seed_episode_ci(y)
        assert low == high == mean == pytest.approx(value, abs=1e-12)
    # a row of all-equal metrics beside a varying one: each gets its own
    scores = np.stack([np.full((3, 50), 0.1), bernoulli((3, 50), 0.5, 0)])
    means, lows, highs = seed_episode_cis(scores, reps=REPS)
    assert lows[0] == highs[0] == means[0] and lows[1] < highs[1]


def test_the_interval_shrinks_with_more_episodes() -> None:
    pattern = bernoulli((3, 40), 0.3, 1)
    widths = [width(np.tile(pattern, (1, k))) for k in (1, 4, 16)]
    assert widths[0] > widths[1] > widths[2]
    # seeds that agree on every episode: the width falls as 1/√(episodes)
    shared = np.repeat(pattern[:1], 3, axis=0)
    widths = [width(np.tile(shared, (1, k))) for k in (1, 16)]
    assert widths[1] == pytest.approx(widths[0] / 4, rel=0.15)


def test_the_interval_shrinks_with_more_seeds_that_differ() -> None:
    # seed effects ±0.2 on top of the same 50 episodes: more such seeds, narrower interval
    episodes = bernoulli((1, 50), 0.5, 2)
    two = np.vstack([episodes * 0.6 + 0.2, episodes * 0.6])
    widths = [width(np.tile(two, (k, 1))) for k in (1, 4, 16)]
    assert widths[0] > widths[1] > widths[2]


def test_repeating_a_seed_adds_no_information() -> None:
    """The episodes are shared by the seeds: k copies of one seed give the one-seed
    interval (a bootstrap that resamples episodes within each seed would be √k narrower)."""
    one = bernoulli((1, 100), 0.3, 3)
    alone = seed_episode_ci(one, reps=REPS)
    for copies in (2, 3, 10):
        assert seed_episode_ci(np.repeat(one, copies, axis=0), reps=REPS) == pytest.approx(
            alone, abs=1e-12)


def test_one_seed_is_the_plain_episode_bootstrap() -> None:
    y = bernoulli((1, 100), 0.3, 4)
    _, low, high = seed_episode_ci(y, reps=20_000)
    ref = bootstrap_mean_ci(y[0], 20_000, np.random.default_rng(7))
    assert (low, high) == pytest.approx(ref, abs=0.011)  # Monte Carlo error only


def test_ragged_or_empty_matrices_are_rejected() -> None:
    with pytest.raises(ValueError, match="same held-out episodes.*\\[3, 2\\]"):
        seed_episode_ci([[1.0, 0.0, 1.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="non-empty"):
        seed_episode_ci([])
    with pytest.raises(ValueError, match="finite"):
        seed_episode_ci([[1.0, float("nan")]])


def test_reproducible_with_the_seed() -> None:
    y = bernoulli((3, 100), 0.3, 5)
    assert seed_episode_ci(y, reps=REPS, seed=0) == seed_episode_ci(y, reps=REPS, seed=0)
    assert seed_episode_ci(y, reps=REPS, seed=0) != seed_episode_ci(y, reps=REPS, seed=1)
    # the default: fixed seed, so the same data give the same interval in every run
    assert seed_episode_ci(y) == seed_episode_ci(y)


def episodes_of(seed: int, n: int) -> list[EpisodeMetrics]:
    rng = np.random.default_rng(seed)
    return [EpisodeMetrics(seed=900_000_000 + i, task_success=bool(rng.random() < 0.9),
                           collisions=int(rng.poisson(0.5)), steps=int(rng.integers(90, 130)),
                           min_clearance=float(rng.uniform(0.01, 0.05)),
                           soft_triggers=int(rng.poisson(9)), soft_accepted=int(rng.poisson(8)),
                           recovery_steps=int(rng.poisson(2)),
                           recovery_entries=int(rng.poisson(1))) for i in range(n)]


def test_summarize_with_cis_keeps_the_means_and_stds_and_adds_the_interval() -> None:
    per_episode = [episodes_of(s, 30) for s in range(3)]
    rows = [summarize(e) for e in per_episode]
    rows = [{**r, "survival_10": 0.9 + 0.01 * i} for i, r in enumerate(rows)]  # per seed only
    out = summarize_with_cis(rows, per_episode)
    assert out["n_seeds"] == 3 and out["n_episodes"] == 30
    for key in EPISODE_METRICS:
        assert out[key] == pytest.approx(np.mean([r[key] for r in rows]), abs=1e-15)
        assert out[f"{key}_std"] == pytest.approx(np.std([r[key] for r in rows]), abs=1e-15)
        low, high = out[f"{key}_ci"]
        assert low <= out[key] <= high
        alone = seed_episode_ci([[EPISODE_METRICS[key](e) for e in s] for s in per_episode])
        assert (low, high) == pytest.approx(alone[1:], abs=1e-12)  # one way to compute it
    assert "survival_10_ci" not in out and "survival_10_std" in out
    assert "bounce_episodes_ci" not in out and "episodes_ci" not in out
    # as run_evaluate stores them (dataclasses.asdict) and as JSON reads them back
    stored = json.loads(json.dumps([[dataclasses.asdict(e) for e in s] for s in per_episode]))
    assert summarize_with_cis(rows, stored) == out


def test_a_row_repeating_one_evaluation_counts_it_once() -> None:
    nominal = episodes_of(0, 40)
    row = summarize(nominal)
    out = summarize_with_cis([row, row, row], [nominal])
    assert out["n_seeds"] == 1 and out["n_episodes"] == 40
    assert out["collision_rate_ci"] == summarize_with_cis([row], [nominal])["collision_rate_ci"]


def test_summarize_with_cis_rejects_what_it_cannot_resample() -> None:
    a, b = episodes_of(0, 10), episodes_of(1, 9)
    with pytest.raises(ValueError, match=r"same held-out episodes.*\[10, 9\]"):
        summarize_with_cis([summarize(a), summarize(b)], [a, b])
    shifted = [replace(e, seed=e.seed + 1) for e in episodes_of(1, 10)]
    with pytest.raises(ValueError, match="different episode seeds"):
        summarize_with_cis([summarize(a), summarize(shifted)], [a, shifted])
    with pytest.raises(ValueError, match="disagree"):
        summarize_with_cis([summarize(b)], [a])


def test_tables_show_the_interval_and_the_runs_behind_each_row() -> None:
    per_episode = [episodes_of(s, 30) for s in range(3)]
    guard = summarize_with_cis([summarize(e) for e in per_episode], per_episode)
    nominal = summarize_with_cis([summarize(per_episode[0])] * 3, per_episode[:1])
    table = methods_table({"methods": {"nominal": nominal, "guardrail": guard},
                           "interval": {"reps": 10_000}})
    low, high = guard["collision_rate_ci"]
    assert f"{guard['collision_rate']:.3f} [{low:.3f}, {high:.3f}]" in table
    assert "| Method | Seeds × episodes |" in table
    assert "| nominal | 1 × 30 |" in table and "| guardrail | 3 × 30 |" in table
    assert "95% CI" in table and "10,000 resamples" in table
    # results from before the intervals keep mean ± std
    old = {k: v for k, v in guard.items() if not k.endswith("_ci") and not k.startswith("n_")}
    legacy = methods_table({"methods": {"guardrail": old}})
    assert "±" in legacy and "[" not in legacy and "Seeds × episodes" not in legacy
    row = summarize_with_cis([summarize(per_episode[0])], per_episode[:1])
    markdown = robustness_markdown({"task": "t", "episodes": 30, "conditions": {
        "clean": {"fault": "clean", "level": 0.0, "methods": {"guardrail": row}}}})
    low, high = row["collision_rate_ci"]
    assert f"| clean | guardrail | {row['collision_rate']:.3f} [{low:.3f}, {high:.3f}] |" \
        in markdown
    assert "1 training seed × 30 episodes" in markdown


def test_run_evaluate_rows_carry_the_interval(tmp_path: Path) -> None:
    """Two training seeds (the committed demo guard under both names) × 2 episodes."""
    from guardrl.experiments import artifacts, pipeline, presets

    src = artifacts.ARTIFACTS / "pointmaze-medium"
    run = tmp_path / "run"
    (run / "online").mkdir(parents=True)
    for part in ("nominal", "critic"):
        (run / part).symlink_to(src / part)
    for k in (0, 1):
        (run / "online" / f"seed{k}").symlink_to(src / "online" / "seed0")
    stage = replace(presets.evaluate_stage("pointmaze-medium"), run_dir=run,
                    training_seeds=(0, 1), episodes=2, methods=("nominal", "recovery_only"),
                    results_dir=tmp_path / "results", progress=False)
    summary = pipeline.run_evaluate(stage)
    result = json.loads(Path(summary["results"]).read_text())
    assert result["interval"]["level"] == 0.95 and result["interval"]["reps"] == 10_000
    shape = {"nominal": (1, 2), "recovery_only": (2, 2)}  # the nominal runs once
    for name, row in result["methods"].items():
        assert (row["n_seeds"], row["n_episodes"]) == shape[name]
        for key in EPISODE_METRICS:
            low, high = row[f"{key}_ci"]
            assert low <= row[key] <= high, key
            assert f"{key}_std" in row
    assert summary["methods"] == result["methods"]
    table = Path(summary["results"]).with_suffix(".md").read_text()
    assert "| recovery_only | 2 × 2 |" in table and "95% CI" in table
