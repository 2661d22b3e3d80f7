# guardrl: `make test` and `make demo` set up .venv on a fresh machine (pinned by
# constraints.txt; torch 2.13.0 CPU build) and then run.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test test-all check-wheel demo lint venv clean bench-alloc bench-latency bench-robustness-recovery-scale2 bench-pointmaze bench-pointmaze-medium bench-pointmaze-large \
	bench-guard-pointmaze-medium bench-guard-pointmaze-large \
	bench-baselines-pointmaze-medium bench-baselines-pointmaze-large \
	bench-stress-pointmaze-medium bench-stress-pointmaze-large bench-unseen-pointmaze-medium bench-unseen-pointmaze-large \
	bench-metaworld bench-panda bench-panda-variants

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first and pinned, so nothing can pull a CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev,arm,onnx,cluster]'
	@touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/mypy

# Two pytest workers (pytest-xdist), one thread each; a test file stays on one worker.
test: $(STAMP) lint
	OMP_NUM_THREADS=1 $(BIN)/pytest -q -m "not slow" -n 2 --dist loadfile

# Every test, the slow end-to-end cases included.
test-all: $(STAMP) lint
	OMP_NUM_THREADS=1 $(BIN)/pytest -q -n 2 --dist loadfile

# `pip install .` into a fresh venv (not editable), then `guardrl demo` from elsewhere.
check-wheel:
	scripts/check_wheel_install.sh

demo: $(STAMP)
	OMP_NUM_THREADS=2 $(BIN)/guardrl demo

clean:
	rm -rf $(VENV) runs/demo

# Full-size PointMaze data pipeline: dataset, nominal (100 held-out
# episodes -> results/TASK/nominal.json), offline critic (-> results/TASK/critic_quality.json).
bench-pointmaze: bench-pointmaze-medium bench-pointmaze-large

bench-pointmaze-medium bench-pointmaze-large: bench-pointmaze-%: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/guardrl collect pointmaze-$* --no-progress
	OMP_NUM_THREADS=1 $(BIN)/guardrl train-nominal pointmaze-$* --no-progress
	OMP_NUM_THREADS=1 $(BIN)/guardrl train-critic pointmaze-$* --no-progress

# The guardrail on PointMaze (docs/results/pointmaze.md): every stage (skipping those already done),
# online learning for 3 seeds, evaluation of Nominal / Full / Soft-only / Recovery-only on
# 100 held-out episodes per seed, figures and the latency benchmark. ONLINE_STEPS defaults
# to 30,000 per seed here (the thesis uses 100,000; about 10 minutes per seed on 2 cores).
ONLINE_STEPS ?= 30000
bench-guard-pointmaze-medium bench-guard-pointmaze-large: bench-guard-pointmaze-%: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/guardrl reproduce pointmaze-$* --online-steps $(ONLINE_STEPS) --no-progress

# PointMaze baselines and generalisation, after bench-guard-*: Recovery RL
# for the same 3 seeds at the thesis's 100,000 online steps (RECOVERY_RL_STEPS; issue 16:
# a starved baseline flatters the guard), then the baseline rows (Nominal,
# Guardrail, DWA, Recovery RL at ε 0.5 and 0.8) on the same held-out episodes
# (results/TASK/baselines.json), the velocity-perturbation test (perturbed.json) and, for
# Large, the zero-shot Narrow Wall test (results/pointmaze-large-narrow/narrow_wall.json).
BASELINE_ROWS := nominal guardrail dwa recovery_rl recovery_rl_eps0.8
RECOVERY_RL_STEPS ?= 100000
bench-baselines-pointmaze-medium bench-baselines-pointmaze-large: bench-baselines-pointmaze-%: $(STAMP)
	for seed in 0 1 2; do OMP_NUM_THREADS=1 $(BIN)/guardrl train-recovery-rl pointmaze-$* \
		--recovery-rl.seed $$seed --recovery-rl.total-steps $(RECOVERY_RL_STEPS) --no-progress || exit 1; done
	OMP_NUM_THREADS=1 $(BIN)/guardrl evaluate pointmaze-$* --protocol baselines \
		--methods $(BASELINE_ROWS) --no-progress
	$(MAKE) bench-stress-pointmaze-$*

# The preventive tier under stress, after bench-guard-*: the velocity perturbation
# (results/TASK/perturbed.json) and, for Large, the zero-shot Narrow Wall
# (results/pointmaze-large-narrow/narrow_wall.json), per layer and with the ablated
# Recovery release; the tier funnel (tiers.json) and the per-intervention counterfactuals
# of Full and Soft-only (counterfactual.json, counterfactual_soft_only.json).
STRESS_ROWS := nominal guardrail recovery_only guardrail_settled_release recovery_only_settled_release \
	guardrail_uncalibrated guardrail_nearest guardrail_corner0 guardrail_trust0.5
bench-stress-pointmaze-medium bench-stress-pointmaze-large: bench-stress-pointmaze-%: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/guardrl evaluate pointmaze-$* --protocol perturbed --perturb \
		--methods $(STRESS_ROWS) --no-progress
	if [ "$*" = large ]; then OMP_NUM_THREADS=1 $(BIN)/guardrl evaluate pointmaze-large-narrow \
		--methods $(STRESS_ROWS) --no-progress; fi
	OMP_NUM_THREADS=1 $(BIN)/guardrl tiers pointmaze-$* --no-progress
	OMP_NUM_THREADS=1 $(BIN)/guardrl counterfactual pointmaze-$* --training-seeds 0 1 2 --no-progress
	OMP_NUM_THREADS=1 $(BIN)/guardrl counterfactual pointmaze-$* --training-seeds 0 1 2 \
		--method soft_only --no-progress

# Zero-shot in front of nominals the guard was not trained with (docs/results/pointmaze.md#unseen-nominals),
# after bench-guard-*: four BC nominals trained from fresh demonstrations (seeds 1 and 2 of the
# preset recipe; seed 3 from clean demonstrations only, no execution noise; seed 4 from 30
# demonstrations and 10 epochs, a weaker imitator), each behind the
# run's guards (GUARD_RUN, % = medium or large) with the Nominal / Full / Soft-only / Recovery-only
# rows on the usual held-out episodes -> results/TASK/unseen_<name>.json, then a summary
# (results/unseen_nominals.md + .png).
GUARD_RUN ?= runs/pointmaze-%
UNSEEN_NOMINALS := "bc1 --bc.seed 1" "bc2 --bc.seed 2" "bc3clean --bc.seed 3 --bc.noisy-fraction 0" \
	"bc4small --bc.seed 4 --bc.demo-episodes 30 --bc.epochs 10"
bench-unseen-pointmaze-medium bench-unseen-pointmaze-large: bench-unseen-pointmaze-%: $(STAMP)
	for spec in $(UNSEEN_NOMINALS); do set -- $$spec; name=$$1; shift; \
		rd=runs/unseen/pointmaze-$*-$$name; mkdir -p runs/unseen/nominals/pointmaze-$* && \
		OMP_NUM_THREADS=1 $(BIN)/guardrl train-nominal pointmaze-$* --run-dir $$rd --eval-episodes 0 \
			--results-dir None --no-progress "$$@" && \
		cp $$rd/nominal/actor.pt runs/unseen/nominals/pointmaze-$*/$$name.pt && \
		OMP_NUM_THREADS=1 $(BIN)/guardrl evaluate pointmaze-$* --run-dir $(subst %,$*,$(GUARD_RUN)) \
			--nominal runs/unseen/nominals/pointmaze-$*/$$name.pt --methods nominal guardrail soft_only recovery_only \
			--protocol unseen --no-progress || exit 1; done
	$(BIN)/python scripts/unseen_nominals_report.py

# The real-time budget (docs/results/latency.md): per-decision time of the trained Medium guard on one
# thread, per forced path (gated / no trigger / soft correction / Recovery), against the
# torch-autograd reference path, with warm start, and batched throughput
# (-> results/latency.json). Needs runs/pointmaze-medium from bench-guard-pointmaze-medium.
bench-latency: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/guardrl bench-latency pointmaze-medium --json

# Meta-World pick-place-wall (docs/results/metaworld-pick-place-wall.md): every stage of `guardrl reproduce` (skipping
# those done): dataset, BC nominal (results/.../nominal.json), offline critic, threshold
# calibration (Appendix A), online guardrail (three training seeds; the thesis has one), Recovery RL,
# the paired K = 150 protocol (paired.json, Figs. 5.6/5.7) and the official MT1 protocol
# (mt1_official.json), their agreement (protocol_agreement.json). MW_ONLINE_STEPS and
# MW_RECOVERY_RL_STEPS default to 40,000 and 20,000 (Table B.6: 200,000; ~35 steps/s here).
MW_ONLINE_STEPS ?= 40000
MW_RECOVERY_RL_STEPS ?= 20000
bench-metaworld: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/guardrl reproduce metaworld-pick-place-wall --training-seeds 0 1 2 \
		--online-steps $(MW_ONLINE_STEPS) --recovery-rl-steps $(MW_RECOVERY_RL_STEPS) --no-progress

# Panda reach-obstacle (docs/results/panda-reach-obstacle.md): every stage of `guardrl reproduce` (skipping those
# done): dataset, SAC+HER nominal for task success (results/.../nominal.json, resumable),
# offline critic, online guardrail (training seeds 0, 1 and 2; the thesis uses one), the layer
# ablation (Nominal / Full / Soft-only / Recovery-only) on 100 held-out episodes
# (guardrail.json, Figs. 5.4/5.5/D.5) and the latency benchmark.
# PANDA_NOMINAL_STEPS / PANDA_ONLINE_STEPS default to 40,000 / 30,000 (Table B.5: 200,000 each).
PANDA_NOMINAL_STEPS ?= 40000
PANDA_ONLINE_STEPS ?= 30000
bench-panda: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/guardrl reproduce panda-reach-obstacle --training-seeds 0 1 2 \
		--nominal-steps $(PANDA_NOMINAL_STEPS) --online-steps $(PANDA_ONLINE_STEPS) --no-progress

# Recovery-scale ablation (docs/robustness.md): the Medium guard retrained (seed 0, ONLINE_STEPS) with a Recovery
# residual of amplitude 2 but Table B.3's δ_enter 0.25 / exit 0.35 and max lock 20 (the
# preset uses 0.35 / 0.45 and 8), then the robustness suite (-> results/ablations/recovery_scale2/pointmaze-medium/).
# Reuses the dataset, nominal and offline critic of runs/pointmaze-medium.
bench-robustness-recovery-scale2: $(STAMP)
	mkdir -p runs/pointmaze-medium-rscale2
	for p in dataset nominal critic; do ln -sfn ../pointmaze-medium/$$p runs/pointmaze-medium-rscale2/$$p; done
	OMP_NUM_THREADS=1 $(BIN)/guardrl train-guard pointmaze-medium --run-dir runs/pointmaze-medium-rscale2 \
		--online.total-steps $(ONLINE_STEPS) --online.seed 0 --recovery.scale 2.0 \
		--guard.recovery-enter 0.25 --guard.recovery-exit 0.35 --guard.recovery-max-lock 20 --no-progress
	OMP_NUM_THREADS=1 $(BIN)/guardrl robustness pointmaze-medium --run-dir runs/pointmaze-medium-rscale2 \
		--results-dir results/ablations/recovery_scale2 --no-progress

# Panda variants (README), after bench-panda: the same pipeline with ε_unsafe = 0.04 m (now
# the preset's value) and 0.08 m (= d_safe) in the soft labels, same nominal
# and seeds; then the preset and 0.04 m guards
# trained on to 60,000 online steps (copies of the 30,000-step runs, resumed).
bench-panda-variants: $(STAMP)
	for u in 04 08; do rd=runs/panda-reach-obstacle-unsafe$$u && \
		mkdir -p $$rd/nominal && cp runs/panda-reach-obstacle/nominal/*.* $$rd/nominal/ && \
		OMP_NUM_THREADS=1 $(BIN)/guardrl collect panda-reach-obstacle --run-dir $$rd \
			--collect.labels.unsafe-threshold 0.$$u --no-progress && \
		OMP_NUM_THREADS=1 $(BIN)/guardrl train-critic panda-reach-obstacle --run-dir $$rd \
			--no-shuffled-control --results-dir $$rd/results --no-progress && \
		OMP_NUM_THREADS=1 $(BIN)/guardrl train-guard panda-reach-obstacle --run-dir $$rd \
			--online.total-steps 30000 --no-progress && \
		OMP_NUM_THREADS=1 $(BIN)/guardrl evaluate panda-reach-obstacle --run-dir $$rd --training-seeds 0 \
			--episodes 100 --protocol guardrail_unsafe$$u --results-dir results --no-progress || exit 1; done
	for v in panda-reach-obstacle panda-reach-obstacle-unsafe04; do rm -rf runs/$$v-60k && \
		mkdir -p runs/$$v-60k && cp -r runs/$$v/dataset runs/$$v/critic runs/$$v/online runs/$$v/nominal runs/$$v-60k/ && \
		OMP_NUM_THREADS=1 $(BIN)/guardrl train-guard panda-reach-obstacle --run-dir runs/$$v-60k \
		--online.total-steps 60000 --no-progress || exit 1; done
	OMP_NUM_THREADS=1 $(BIN)/guardrl evaluate panda-reach-obstacle --run-dir runs/panda-reach-obstacle-60k \
		--training-seeds 0 --episodes 100 --protocol guardrail_60k --results-dir results --no-progress
	OMP_NUM_THREADS=1 $(BIN)/guardrl evaluate panda-reach-obstacle --run-dir runs/panda-reach-obstacle-unsafe04-60k \
		--training-seeds 0 --episodes 100 --protocol guardrail_unsafe04_60k --results-dir results --no-progress

# Heap memory per guard decision (leak check + transient peak) and the audit log's cost per
# decision (DecisionLog.append), from the demo artifacts.
bench-alloc: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/python benchmarks/alloc_per_decision.py
