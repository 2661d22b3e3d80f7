"""Time two pieces of the compiled soft correction on recorded states: preparing a state's
split of layer 0 (``kernels._prepare_state``) and one forward pass of the split network
on n actions (``kernels._forward_split``, n = n_refine for a descent step, n = K for the
candidates). Median µs over the states, one thread::

    OMP_NUM_THREADS=1 python benchmarks/soft_kernel_pieces.py pointmaze-medium RUN [--states 300]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from guardrl.experiments.pipeline import latency_inputs
from guardrl.runtime import kernels
from guardrl.tasks import make_task


def _median_us(fn: object, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--training-seed", type=int, default=0)
    parser.add_argument("--states", type=int, default=300)
    args = parser.parse_args()
    task = make_task(args.task)
    trained, states, _, _ = latency_inputs(task, args.run_dir, args.training_seed, args.states)
    cfg, critic = trained.config, trained.critic
    k, m = cfg.candidates, min(cfg.refine, cfg.candidates)
    st, hflat, _, acts, _, _, _, pts = critic._soft_work(k)
    wt, wb, _ = critic._plain
    rng = np.random.default_rng(0)
    prepare, refine, score = [], [], []
    with threadpool_limits(limits=1):
        for i in range(len(states)):
            phi = np.ascontiguousarray(states.features[i], dtype=np.float32)
            nom = np.ascontiguousarray(states.nominal[i], dtype=np.float32)
            offsets = rng.uniform(-1.0, 1.0, size=(k, nom.shape[0])).astype(np.float32)
            pts[:k] = nom + cfg.trust_radius * offsets / np.sqrt(nom.shape[0])
            prepare.append(_median_us(lambda phi=phi, nom=nom: kernels._prepare_state(
                phi, nom, cfg.trust_radius, wt, wb, st)))
            refine.append(_median_us(lambda nom=nom: kernels._forward_split(
                pts, m, nom, wt, wb, st, hflat, acts)))
            score.append(_median_us(lambda nom=nom: kernels._forward_split(
                pts, k, nom, wt, wb, st, hflat, acts)))
    print(json.dumps({  # noqa: T201
        "task": task.name, "run_dir": str(args.run_dir), "states": len(states),
        "kernels": kernels.__file__, "candidates": k, "refine": m,
        "prepare_state_us": round(float(np.median(prepare)), 1),
        f"forward_split_{m}_us": round(float(np.median(refine)), 1),
        f"forward_split_{k}_us": round(float(np.median(score)), 1)}))


if __name__ == "__main__":
    main()
