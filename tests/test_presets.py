"""The presets: one table per task family, adapters that know their action size."""

from __future__ import annotations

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
