"""The interaction loop shared by every online learner (the guardrail's, Recovery RL's).

A learner plays whole episodes; every ``update_every`` environment steps after
``update_after`` it updates; at the first episode end past each ``checkpoint_every``
boundary (and at the end) it saves everything needed to resume. Rerunning the same command
after an interruption resumes from the last checkpoint; a fresh run first pre-trains.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm.auto import tqdm


class EpisodicLearner(Protocol):
    """What :func:`run_interaction` needs from a learner."""

    config: Any
    """Has ``total_steps``, ``update_after``, ``update_every`` and ``checkpoint_every``."""
    state: Any
    """Has ``step`` (environment steps so far) and ``history`` (one dict per episode)."""

    def pretrain(self, progress: bool) -> None: ...

    def run_episode(self, on_step: Callable[[], None]) -> dict[str, float]: ...

    def update_step(self) -> dict[str, float]: ...

    def after_step(self) -> None: ...

    def save(self, path: Path) -> None: ...

    def load(self, path: Path) -> None: ...


def recent_rates(episodes: Sequence[dict[str, float]]) -> dict[str, float]:
    """Live collision / success / intervention rates over recent episodes."""
    steps = max(sum(e["steps"] for e in episodes), 1.0)
    rates = {
        "charts/collision_rate": float(np.mean([e["collisions"] > 0 for e in episodes])),
        "charts/success_rate": float(np.mean([e["success"] for e in episodes])),
    }
    for key in ("soft", "recovery"):
        if key in episodes[0]:
            rates[f"charts/{key}_per_step"] = sum(e[key] for e in episodes) / steps
    return rates


def run_interaction(learner: EpisodicLearner, checkpoint: Path | None, desc: str,
                    progress: bool = True,
                    log_fn: Callable[[int, dict[str, float]], None] | None = None) -> int:
    """Resume from ``checkpoint`` (or pre-train), then interact until ``total_steps``.

    Returns the step the run started from (0 for a fresh run).
    """
    cfg = learner.config
    if checkpoint is not None and checkpoint.exists():
        learner.load(checkpoint)
    else:
        learner.pretrain(progress)
    st = learner.state
    start_step = int(st.step)
    recent: deque[dict[str, float]] = deque(maxlen=20)
    bar = tqdm(total=cfg.total_steps, initial=min(st.step, cfg.total_steps), desc=desc,
               unit="step", disable=not progress)
    last: dict[str, float] = {}
    next_checkpoint = (st.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every

    def on_step() -> None:
        bar.update(1)
        if st.step >= cfg.update_after and st.step % cfg.update_every == 0:
            last.update(learner.update_step())
        learner.after_step()

    try:
        while st.step < cfg.total_steps:
            episode = learner.run_episode(on_step)
            recent.append(episode)
            rates = recent_rates(recent)
            st.history.append({"step": float(st.step), **episode})
            bar.set_postfix({k.split("/")[1].replace("_per_step", ""): f"{v:.3f}"
                             for k, v in rates.items() if k != "charts/success_rate"})
            if log_fn is not None:
                log_fn(st.step, {**rates, **last})
            if checkpoint is not None and st.step >= next_checkpoint:
                learner.save(checkpoint)
                next_checkpoint = (st.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    finally:
        bar.close()
    if checkpoint is not None:
        learner.save(checkpoint)
    return start_step
