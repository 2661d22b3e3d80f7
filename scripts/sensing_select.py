"""Choose the noise-aware sensing settings on selection-pool episodes (issue 18).

Runs the committed guard of ``RUN/online/seed<k>`` under the robustness suite's geometry
noise (``guardrl.evaluation.faults``, σ on d_obs and ĝ) on selection-pool seeds only
(``guardrl.seeds.SELECTION_SEED_BASE`` + i), for the plain guard and for
``GuardConfig.clearance_noise`` with a grid of filter gains K, margins z and ĝ filtered or
not
(:class:`guardrl.runtime.sensing.Sensing`), and prints and writes one row per setting:
collision rate, task success, Recovery steps per episode.

    python scripts/sensing_select.py panda-reach-obstacle runs/panda-reach-obstacle 60 \\
        --sigma 0.005 0.01 0.02 --spec 0.01 --gains 0.35 0.2 --margins 2 \
        --away filter raw --out results/ablations/sensing/panda-reach-obstacle.json

``--gates`` sets the innovation gate (``Sensing(gate=...)``, in standard deviations, or
``off``) and ``--turns`` the ĝ̂ restart angle (``Sensing(turn=...)``, degrees, or ``off``);
the defaults are the library's: off and 30.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _run import add_run_arguments, open_run, run_guard  # noqa: E402

from guardrl.evaluation.faults import FaultConfig, FaultyGuardedPolicy  # noqa: E402
from guardrl.evaluation.rollout import evaluate_policy  # noqa: E402
from guardrl.experiments.provenance import git_commit  # noqa: E402
from guardrl.io import atomic_write_json  # noqa: E402
from guardrl.runtime.sensing import Sensing  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser)
    parser.add_argument("--sigma", type=float, nargs="+", default=[0.01],
                        help="geometry-noise levels σ to run (the fault)")
    parser.add_argument("--spec", type=float, default=None,
                        help="the σ the guard is told (default: each level's own σ)")
    parser.add_argument("--gains", type=float, nargs="+", default=[1.0, 0.5, 0.35, 0.2])
    parser.add_argument("--margins", type=float, nargs="+", default=[0.0, 1.0, 2.0])
    parser.add_argument("--away", nargs="+", choices=("filter", "raw"), default=["filter"],
                        help="filter ĝ with the clearance, or use it as measured")
    parser.add_argument("--adaptive", nargs="+", choices=("off", "on"), default=["off"],
                        help="grow the margin with the noise level the innovations show")
    parser.add_argument("--gates", nargs="+", default=["off"],
                        help="innovation gates (standard deviations; 'off': none)")
    parser.add_argument("--turns", nargs="+", default=["30"],
                        help="ĝ̂ restart angles in degrees ('off': none)")
    parser.add_argument("--pessimistic", nargs="+", choices=("off", "on"), default=["off"],
                        help="compute the features at the lower bound too")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    task, env, low, high, _ = open_run(args)
    env.close()
    from guardrl.nominal.load import run_nominal_factory
    make_nominal = run_nominal_factory(task, args.run_dir)
    seeds = [args.seed_base + i for i in range(args.episodes)]
    rows: list[dict[str, Any]] = []

    def run(sigma: float, gain: float | None, margin: float, away: str = "filter",
            adaptive: str = "off", gate: str = "off", turn: str = "off",
            pessimistic: str = "off") -> dict[str, Any]:
        spec = sigma if args.spec is None else args.spec

        def make_policy(env: Any) -> Any:
            guard = run_guard(args, task, low, high)
            policy = FaultyGuardedPolicy(task, env, make_nominal(env), guard,
                                         FaultConfig(geometry_noise=sigma, seed=7))
            if gain is not None:
                policy.sensing = Sensing(task, noise=spec, gain=gain, margin=margin,
                                         filter_away=away == "filter",
                                         adaptive=adaptive == "on",
                                         gate=None if gate == "off" else float(gate),
                                         turn=None if turn == "off" else float(turn),
                                         pessimistic=pessimistic == "on")
            return policy

        summary, _ = evaluate_policy(task, make_policy, seeds, progress=False)
        row = {"sigma": sigma, "spec": spec if gain is not None else 0.0, "gain": gain,
               "margin": margin, "away": away if gain is not None else None,
               "adaptive": adaptive if gain is not None else None,
               "gate": gate if gain is not None else None,
               "turn": turn if gain is not None else None,
               "pessimistic": pessimistic if gain is not None else None, **{k: summary[k] for k in (
                   "collision_rate", "task_success", "cf_success", "recovery_steps",
                   "hard_frame_ratio")}}
        print(json.dumps(row), flush=True)
        return row

    for sigma in args.sigma:
        rows.append(run(sigma, None, 0.0))
        for adaptive in args.adaptive:
            for away in args.away:
                for gain in args.gains:
                    for margin in args.margins:
                        for gate in args.gates:
                            for turn in args.turns:
                                for pess in args.pessimistic:
                                    rows.append(run(sigma, gain, margin, away, adaptive,
                                                    gate, turn, pess))
    if args.out is not None:
        atomic_write_json(args.out, {"task": task.name, "run_dir": str(args.run_dir),
                                     "training_seed": args.training_seed,
                                     "episodes": args.episodes, "seed_base": args.seed_base,
                                     "git_commit": git_commit(), "command": " ".join(sys.argv),
                                     "rows": rows})


if __name__ == "__main__":
    main()
