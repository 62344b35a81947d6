# The two commands of the README. Both create .venv on a fresh machine and install from PyPI.
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: run test test-all bench results curriculum paper robustness defence traffic clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Re-install when pyproject.toml changes (editable install: source edits need no reinstall).
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@ $(VENV)/.installed

# The trained policies of a reproduction (config.json + policy.msgpack of every trial, ~180-400
# kB each; with checkpoint selection also the last policy and selection.json) into
# results/<name>/trials: run directories camappo evaluate / attack / render accept.
define copy_policies
	for d in runs/$(1)/trials/*/; do n=$$(basename $$d); mkdir -p $(2)/trials/$$n; \
	  cp $$d/config.json $$d/policy.msgpack $(2)/trials/$$n/; \
	  for f in policy_last.msgpack selection.json; do \
	    if [ -f $$d/$$f ]; then cp $$d/$$f $(2)/trials/$$n/; fi; done; done
endef

# The main job: the paper's tables and figures from the committed policies of results/paper,
# evaluated afresh, and one short training run (runs/main; about 4 minutes on 2 cores).
run: $(VENV)/.installed
	$(BIN)/camappo run

# Two pytest workers (pytest-xdist): the tests are mostly XLA compilations, one core each.
# loadgroup: tests marked with one xdist_group share a worker (and its compiled programs).
TEST_WORKERS ?= 2
XDIST := -n $(TEST_WORKERS) --dist loadgroup

test: $(VENV)/.installed-test
	$(BIN)/python -m pytest $(XDIST)

# Also the slow end-to-end tests (the 200-episode fidelity check, the Ray Tune executor).
test-all: $(VENV)/.installed-test
	$(BIN)/python -m pytest $(XDIST) -m "slow or not slow"

bench: $(VENV)/.installed
	$(BIN)/camappo bench --json runs/bench.json

# What results/ holds: MAPPO, MAACKTR, Ad-MAPPO and CA-MAPPO (K_target 5, trained against either
# straight), CA-MAPPO trained against the paper's first straight, 3 seeds, evaluated at K = 5;
# the PPO family on the recommended configuration's options. One trial at a time on both cores, so that each
# run's training time is the learner's alone (about 2 hours; rerun to resume). Trials already in
# runs/results/trials (e.g. the paper grid's MAACKTR, copied there) are only evaluated. The run
# directories stay in runs/results.
results: $(VENV)/.installed
	$(BIN)/camappo reproduce --preset results --out runs/results --jobs 1
	rm -rf results/trials
	mkdir -p results
	cp runs/results/REPORT.md runs/results/summary.json runs/results/runs.json \
	   runs/results/curves.json runs/results/mpc.json runs/results/preset.json \
	   runs/results/*.png results/
	$(call copy_policies,results,results)

# What results/curriculum holds: Ad-MAPPO and CA-MAPPO at K_target 3, 3 seeds, tested at K = 3
# (about 35 minutes on 2 cores, two trials at a time): its report and summary only (the same
# trials are the paper grid's K_target 3 trials, whose policies results/paper keeps).
curriculum: $(VENV)/.installed
	$(BIN)/camappo reproduce --preset curriculum --out runs/curriculum --jobs 2
	mkdir -p results/curriculum
	cp runs/curriculum/REPORT.md runs/curriculum/summary.json results/curriculum/

# What results/paper holds: the whole study (MAPPO and MAACKTR, Ad- and CA-MAPPO at K_target 1, 3
# and 5, 3 seeds, evaluated at K = 1, 3, 5; the Fig. 3 sweep; about 3.5 h on 2 cores, two trials
# at a time; rerun to resume). Copy results/curriculum/trials/* into runs/paper/trials/ first to
# reuse the K_target 3 trials (the same configurations: the grid only evaluates them). The
# trials' learning curves are kept too: the main job (make run) draws Figs. 6 and 7 from them.
paper: $(VENV)/.installed
	$(BIN)/camappo reproduce --preset paper --out runs/paper --jobs 2
	mkdir -p results/paper
	cp runs/paper/REPORT.md runs/paper/summary.json runs/paper/runs.json runs/paper/curves.json \
	   runs/paper/mpc.json runs/paper/preset.json runs/paper/*.png results/paper/
	$(call copy_policies,paper,results/paper)
	for d in runs/paper/trials/*/; do cp $$d/metrics.jsonl results/paper/trials/$$(basename $$d)/; done

# What results/robustness/learners holds: the paper's four learners at K_target 5 under every
# attack kind and target at K = 5 (the robustness preset restricted to K = 5; without --eval-k
# also K = 3 and 1). Its trials are the paper grid's K_target 5 trials: copy those of
# runs/paper/trials/ into runs/robustness/trials/ first to reuse them.
robustness: $(VENV)/.installed
	$(BIN)/camappo reproduce --preset robustness --out runs/robustness --eval-k 5 --jobs 2
	mkdir -p results/robustness/learners
	cp runs/robustness/REPORT.md runs/robustness/summary.json runs/robustness/runs.json \
	   runs/robustness/preset.json runs/robustness/*.png results/robustness/learners/

# What results/robustness holds: the defences (camappo/configs.py: the ATLA defence, all its
# stages, and the gate, both parts), 3 seeds, under every attack at K = 5 and the paper's noise
# at K = 1, 3, 5, beside MAPPO, the recommended and the paper's CA-MAPPO under the faults that
# persist; sampled and greedy (about 2 h a seed on one core; rerun to resume).
# `sh results/robustness/reuse.sh` first puts the committed policies where it evaluates them
# only. Its trials keep their policies and training logs where no other folder of results/
# keeps them (else the last line, for the training time), evaluations and adversaries.
defence: $(VENV)/.installed
	$(BIN)/camappo reproduce --preset defence --out runs/defence --jobs 2
	mkdir -p results/robustness
	cp runs/defence/REPORT.md runs/defence/summary.json runs/defence/runs.json \
	   runs/defence/preset.json runs/defence/*.png results/robustness/
	for d in runs/defence/trials/*/; do n=$$(basename $$d); m=results/robustness/trials/$$n; \
	  mkdir -p $$m; cp $$d/config.json $$d/done.json $$d/eval_*.json $$m/; \
	  case $$n in defence_*) cp $$d/policy.msgpack $$d/metrics.jsonl $$m/;; \
	    gate_*) for p in fast robust; do mkdir -p $$m/$$p; \
	      cp $$d/$$p/config.json $$d/$$p/policy.msgpack $$m/$$p/; done; \
	      cp $$d/robust/metrics.jsonl $$m/robust/; tail -n 1 $$d/fast/metrics.jsonl > $$m/fast/metrics.jsonl;; \
	    *) tail -n 1 $$d/metrics.jsonl > $$m/metrics.jsonl;; esac; \
	  for a in $$d/adversary/*/; do [ -d $$a ] || continue; \
	    m=results/robustness/trials/$$n/adversary/$$(basename $$a); \
	    mkdir -p $$m; cp $$a/config.json $$a/policy.msgpack $$m/; done; done

# What results/traffic holds: the learners of results/ in every traffic mode with identical and
# mixed drivers, the planner row per condition, and the traffic-mixture learner (3 seeds,
# trained here; resumable). Copy results/traffic/ into runs/traffic/ first to reuse its
# policies and evaluations.
traffic: $(VENV)/.installed
	$(BIN)/camappo reproduce --preset traffic --out runs/traffic
	mkdir -p results/traffic
	cp -r runs/traffic/summary.json runs/traffic/summary.md runs/traffic/evals \
	   runs/traffic/planner results/traffic/
	for d in runs/traffic/trials/*/; do n=$$(basename $$d); mkdir -p results/traffic/trials/$$n; \
	  cp $$d/config.json $$d/policy.msgpack $$d/metrics.jsonl $$d/selection.json \
	     results/traffic/trials/$$n/; done

clean:
	rm -rf $(VENV) runs .pytest_cache .jax_cache
