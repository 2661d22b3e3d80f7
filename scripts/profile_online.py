"""Where an online-learning step's time goes: cProfile of a short ``train-guard`` run on a
tiny Meta-World pipeline (2,000-step dataset, 200-step critic) with the preset's guard,
critic width and update schedule, printing the top functions by cumulative time.

    OMP_NUM_THREADS=1 python scripts/profile_online.py [STEPS] [--task TASK] [--out DIR]

The share of ``soft_correct_rows`` (reached through ``Guardrail.decide_batch`` in the
policy-consistent target) in ``update`` is the figure the notes quote.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import shutil
from dataclasses import replace
from pathlib import Path

from guardrl.experiments import pipeline, presets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("steps", type=int, nargs="?", default=3000)
    parser.add_argument("--task", default="metaworld-pick-place-wall")
    parser.add_argument("--out", type=Path, default=Path("runs/profile_online"))
    args = parser.parse_args()
    run_dir = args.out
    if not (run_dir / "critic" / "critic.pt").is_file():
        col = presets.collect_stage(args.task)
        pipeline.run_collect(replace(col, run_dir=run_dir, progress=False, collect=replace(
            col.collect, steps=2000, episode_steps=100)))
        nom = presets.nominal_stage(args.task)
        pipeline.run_train_nominal(replace(nom, run_dir=run_dir, progress=False, results_dir=None,
                                           eval_episodes=0,
                                           bc=replace(nom.bc, demo_episodes=2, epochs=2)))
        cri = presets.critic_stage(args.task)
        pipeline.run_train_critic(replace(cri, run_dir=run_dir, progress=False, results_dir=None,
                                          shuffled_control=False,
                                          critic=replace(cri.critic, steps=200)))
    st = presets.online_stage(args.task)
    cfg = replace(st, run_dir=run_dir, progress=False, online=replace(
        st.online, total_steps=args.steps, update_after=500, intervention_start=1000,
        recovery_pretrain=50, checkpoint_every=10**6, reference_sync=0))
    shutil.rmtree(run_dir / "online", ignore_errors=True)
    profile = cProfile.Profile()
    profile.runcall(pipeline.run_train_guard, cfg)
    pstats.Stats(profile).sort_stats("cumulative").print_stats(30)


if __name__ == "__main__":
    main()
