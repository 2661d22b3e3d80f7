"""Where the first decision after ``guardrl.load`` spends its time, piece by piece.

Loads the demo bundle in this (fresh) process, forces one path of the cascade and times the
parts of :meth:`Guardrail.decide` (input checks, the cascade, building the ``Decision``) on
the first calls, to tell loading a compiled kernel (gone since the warm-up) from cold
caches (every part slower, compiled or not)::

    OMP_NUM_THREADS=1 python scripts/first_decision_pieces.py gated
    OMP_NUM_THREADS=1 python scripts/first_decision_pieces.py gated --warm-again --no-gc
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np
from threadpoolctl import threadpool_limits

from guardrl.runtime.bundle import load
from guardrl.runtime.config import PATHS, forced_config
from guardrl.runtime.records import Decision, Tier, Triggers

BUNDLE = "artifacts/pointmaze-medium/guard.guardrl"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("path", choices=PATHS)
    parser.add_argument("--calls", type=int, default=4)
    parser.add_argument("--warm-again", action="store_true", help="warm_up() once more first")
    parser.add_argument("--no-gc", action="store_true", help="disable the garbage collector")
    args = parser.parse_args()
    threadpool_limits(1)
    rng = np.random.default_rng(5)
    phi = (np.array([1.0, 0, -0.8, 0.1, 0.8, 3.0, 0.3]) + rng.normal(0, 0.2, 7)).astype(
        np.float32)
    nom = rng.uniform(-1, 1, 2).astype(np.float32)
    g = load(BUNDLE)
    g.config = forced_config(g.config, args.path)
    if args.warm_again:
        g.warm_up()
    if args.no_gc:
        gc.disable()
    print("µs per part: checks, copy-in, cascade, Decision")  # noqa: T201
    for _ in range(args.calls):
        g.reset()
        t0 = time.perf_counter()
        clr, app = g._validate_one(phi, nom, 0.3, 0.5)
        t1 = time.perf_counter()
        g._phi[0], g._nom[0], g._clr[0], g._app[0] = phi, nom, clr, app
        t2 = time.perf_counter()
        g._cascade(1, g.lock)
        t3 = time.perf_counter()
        rf, tr = g._recf[0], g._trig[0]
        Decision(tier=Tier(int(g._tier[0])), hard_risk_before=float(rf[0]),
                 soft_cost_before=float(rf[1]), hard_risk_after=float(rf[2]),
                 soft_cost_after=float(rf[3]), disagreement=float(rf[4]),
                 triggers=Triggers(bool(tr[0]), bool(tr[1]), bool(tr[2])),
                 accepted=bool(g._acc[0]), seconds=0.0, lock_steps=int(g._lsteps[0]))
        t4 = time.perf_counter()
        print([round((b - a) * 1e6, 1) for a, b in ((t0, t1), (t1, t2), (t2, t3), (t3, t4))])  # noqa: T201


if __name__ == "__main__":
    main()
