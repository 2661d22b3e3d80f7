"""The presets: one table per task family, adapters that know their action size."""

from __future__ import annotations

from pathlib import Path

import pytest

from guardrl.errors import UnknownTaskError
from guardrl.experiments import presets
from guardrl.tasks import make_task, task_names


@pytest.mark.parametrize("name", task_names())
def test_adapter_action_dim_matches_its_env(name: str) -> None:
    task = make_task(name)
    env = task.make_env()
    try:
        assert env.action_space.shape == (task.action_dim,)
    finally:
        env.close()


def test_every_registered_task_has_a_preset() -> None:
    for name in task_names():
        assert isinstance(presets.preset(name), presets.TaskPreset)
    with pytest.raises(UnknownTaskError, match="no preset for task 'other'"):
        presets.preset("other")


def test_families_differ_where_the_tables_do() -> None:
    maze, panda = presets.preset("pointmaze-large"), presets.preset("panda-reach-obstacle")
    assert presets.preset("pointmaze-large-narrow") is maze  # zero-shot on Large's models
    assert maze.guard.recovery_max_lock == 8 and panda.nominal_kind == "sac_her"
    assert presets.critic_config("panda-reach-obstacle").hard_discount == 0.50
    assert presets.critic_config("metaworld-pick-place-wall").soft_expectile == 0.8


def test_row_names_name_their_ablation() -> None:
    from guardrl.experiments.stages import merge_deploys, split_method

    assert split_method("guardrail") == ("guardrail", True, {})
    assert split_method("soft_only_uncalibrated") == ("soft_only", False, {})
    exit_release = {"guard": {"recovery_release": "exit"}}
    assert split_method("recovery_only_exit_release") == ("recovery_only", True, exit_release)
    assert split_method("guardrail_exit_release_uncalibrated") == ("guardrail", False,
                                                                   exit_release)
    assert split_method("soft_only_trust0.75") == ("soft_only", True,
                                                   {"guard": {"trust_radius": 0.75}})
    assert split_method("guardrail_trust0.5_uncalibrated") == (
        "guardrail", False, {"guard": {"trust_radius": 0.5}})
    assert split_method("guardrail_corner0.45") == ("guardrail", True,
                                                    {"guard": {"corner_clearance": 0.45}})
    assert split_method("guardrail_corner0.45_trust0.5") == (
        "guardrail", True, {"guard": {"corner_clearance": 0.45, "trust_radius": 0.5}})
    # a stage-wide deployment override keeps its other fields; the row's own field wins
    merged = merge_deploys({"guard": {"hinge_ratio": 0.5, "recovery_release": "settled"},
                            "recovery": {"scale": 1.0}}, exit_release)
    assert merged == {"guard": {"hinge_ratio": 0.5, "recovery_release": "exit"},
                      "recovery": {"scale": 1.0}}


def test_long_lock_rows_and_the_selection_pool() -> None:
    from guardrl.errors import ConfigError
    from guardrl.experiments.stages import EvaluateStage, split_method

    assert split_method("guardrail_handover_lock20") == (
        "guardrail", True, {"guard": {"recovery_handover": 20, "recovery_max_lock": 20}})
    assert EvaluateStage(task="pointmaze-medium", run_dir=Path("runs"),
                         pool="selection").pool == "selection"
    with pytest.raises(ConfigError, match="pool"):
        EvaluateStage(task="pointmaze-medium", run_dir=Path("runs"), pool="test")
