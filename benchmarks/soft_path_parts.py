"""Where a forced soft correction's time goes: the same recorded states decided with parts
of the search switched off.

Rows (one thread, forced soft path as in ``guardrl bench-latency``, median µs):

* ``full``: the config as trained;
* ``no_refine``: T_proj = 0, the K candidates scored and the best picked (no descent);
* ``k_refine``: K = n_refine candidates, the descent only;
* ``critic_only``: a forced trigger with soft correction off, i.e. the critic at a_nom and
  the cascade around it, what every soft correction pays before its search.

The differences split the soft path into scoring the K candidates, the descent, and the
rest. Prints one JSON object::

    OMP_NUM_THREADS=1 python benchmarks/soft_path_parts.py pointmaze-medium RUN [--states 3000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from guardrl.evaluation import latency
from guardrl.experiments.pipeline import latency_inputs
from guardrl.runtime.guard import Guardrail
from guardrl.tasks import make_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--training-seed", type=int, default=0)
    parser.add_argument("--states", type=int, default=3000)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    task = make_task(args.task)
    trained, states, low, high = latency_inputs(task, args.run_dir, args.training_seed,
                                                args.states)
    sources = trained.sources()
    soft = latency.forced_config(trained.config, "soft")
    rows = {
        "full": soft,
        "no_refine": dataclasses.replace(soft, projection_steps=0),
        "k_refine": dataclasses.replace(soft, candidates=soft.refine),
        "critic_only": dataclasses.replace(soft, soft_correction=False),
    }
    out: dict[str, object] = {"task": task.name, "run_dir": str(args.run_dir),
                              "states": len(states),
                              "guard": {"candidates": soft.candidates, "refine": soft.refine,
                                        "projection_steps": soft.projection_steps,
                                        "trust_radius": soft.trust_radius}}
    with threadpool_limits(limits=1):
        for name, config in rows.items():
            guard = Guardrail(sources["critic"], config, low, high,
                              recovery=sources["recovery"], reference=sources["reference"])
            seconds, tiers, _ = latency.time_path(guard, states)
            out[name] = {"median_us": round(float(np.median(seconds)) * 1e6, 1), "tiers": tiers}
        units = latency.boundary_units(Guardrail(
            sources["critic"], soft, low, high, recovery=sources["recovery"],
            reference=sources["reference"]), states, min(300, len(states)))
    out["boundary_units"] = units
    print(json.dumps(out, indent=1))  # noqa: T201


if __name__ == "__main__":
    main()
