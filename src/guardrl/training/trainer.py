"""Resumable offline training of the safety critic (checkpointed every log step)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from guardrl.errors import ArtifactError
from guardrl.io import atomic_torch_save
from guardrl.training.critic import (
    CriticTrainer,
)


def fit_resumable(trainer: CriticTrainer, arrays: dict[str, np.ndarray], seed: int,
                  log_fn: Any, progress: bool, checkpoint: Path) -> None:
    """``trainer.fit`` for ``config.steps`` updates, checkpointed at every log step (500
    updates) to ``checkpoint`` and resumed from it after an interruption."""

    from guardrl.io import rng_from_state, rng_state

    critic, total = trainer.critic, trainer.config.steps
    rng = np.random.default_rng(seed)
    if checkpoint.is_file():
        try:
            payload = torch.load(checkpoint, map_location="cpu", weights_only=True)
            critic.load_state_dict(payload["critic"])
            trainer.q_optimizer.load_state_dict(payload["q_optimizer"])
            trainer.v_optimizer.load_state_dict(payload["v_optimizer"])
            trainer.num_updates = int(payload["updates"])
            rng = rng_from_state(payload["rng"])
        except Exception as exc:  # a damaged checkpoint: say so rather than start over
            raise ArtifactError(f"cannot resume critic training from {checkpoint}: {exc}; "
                                "delete it to start afresh") from exc

    def log_and_checkpoint(step: int, values: dict[str, float]) -> None:
        log_fn(step, values)
        atomic_torch_save(checkpoint, {
            "critic": critic.state_dict(), "updates": trainer.num_updates,
            "q_optimizer": trainer.q_optimizer.state_dict(),
            "v_optimizer": trainer.v_optimizer.state_dict(), "rng": rng_state(rng)})

    remaining = total - trainer.num_updates
    if remaining > 0:
        trainer.fit(arrays, steps=remaining, rng=rng, log_fn=log_and_checkpoint,
                    progress=progress)
