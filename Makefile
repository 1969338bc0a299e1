# Every target sets up what it needs: a fresh machine runs `make submit EXP=...` or `make test`.
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU wheel of this pin lies on the project's machines; on a GPU cluster set TORCH_SPEC to
# the CUDA build you want. Installed first, so no dependency range pulls a multi-GB CUDA torch.
TORCH_SPEC ?= torch==2.13.0

EXP ?=
SEED ?=
SEEDS ?=
OVERRIDES ?=
CLUSTER ?= auto
WAIT ?=
RUNS ?= runs
RESULTS ?= results
EPISODES ?= 100
EXPS ?=
BY ?=
STAT ?= iqm
PROFILE_AT ?=
MAX_EPISODE_STEPS ?=
PUBLISHED ?= results/published
PYTEST_ARGS ?=
SWEEP ?=
MAX_RUNNING ?=
EVAL_FOLLOW ?=
PARTIAL ?=
KEEP ?=
DROP ?=
PAIRS ?=
SPACE ?=
TRIALS ?=
PRUNER ?=
SAMPLER ?=
RUNGS ?=
NAME ?=
SEARCH ?=

# User values reach the commands as environment variables ("$$VAR"), never pasted into the
# shell line: a quote, $ or ; in OVERRIDES is text for the spec parser, not shell syntax.
export EXP SEED SEEDS OVERRIDES CLUSTER RUNS RESULTS EPISODES EXPS BY STAT PROFILE_AT MAX_EPISODE_STEPS PUBLISHED SWEEP MAX_RUNNING EVAL_FOLLOW PARTIAL KEEP DROP PAIRS
export SPACE TRIALS PRUNER SAMPLER RUNGS NAME SEARCH
WAIT_FLAG := $(if $(filter 1 yes true,$(WAIT)),--wait)
RUN_ARGS := --runs "$$RUNS" $(if $(EXP),--exp "$$EXP") $(if $(SEED),--seed "$$SEED")

.PHONY: help venv submit search status logs cancel test test-unit lint slurm-up analyze compare videos publish report bench check-node

help:
	@echo "make submit EXP=<experiment> [SEED=n | SEEDS=0-4] [OVERRIDES='a.b=v ...'] [CLUSTER=auto|local|slurm|debug] [WAIT=1] [RUNS=runs/]"
	@echo "make status | make logs EXP=.. SEED=.. | make cancel EXP=.. [SEED=..]"
	@echo "make search EXP=.. SPACE='key=a,b key2=log:lo..hi' TRIALS=N [SEEDS MAX_RUNNING OVERRIDES PRUNER=sha|hyperband|median|none SAMPLER=tpe|random|grid RUNGS=s1,s2 NAME WAIT=1] | make status SEARCH=<name>"
	@echo "make analyze EXP=.. | make compare EXPS='a b' [BY=lives|steps|hours: lives for one game, steps for several] [STAT=iqm|mean] [PAIRS='x:y ...'] | make videos EXP=.."
	@echo "make publish EXPS='a b' | SWEEP=<name> [PUBLISHED=results/published] [KEEP=all|'a b'] [DROP=all|'a b'] [PARTIAL=1] [PAIRS='x:y ...']"
	@echo "make report [RESULTS=results] [RUNS=runs] [EXPS='a b'] (RESULTS/report/index.html: one page, opens from disk)"
	@echo "make test | make test-unit (the quick tier) | make lint | make slurm-up | make bench | make check-node [EXP=..] [CLUSTER=slurm]"

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check "$(TORCH_SPEC)"
	$(PY) -m pip install -q --disable-pip-version-check -e ".[dev]"
	@touch $@

venv: $(VENV)/.installed

submit: venv
	@$(PY) -m jobs submit --exp "$$EXP" --runs "$$RUNS" --cluster "$$CLUSTER" $(WAIT_FLAG) \
		$(if $(SEED),--seed "$$SEED") $(if $(SEEDS),--seeds "$$SEEDS") --overrides "$$OVERRIDES" \
		--sweep "$$SWEEP" --results "$$RESULTS" $(if $(MAX_RUNNING),--max-running "$$MAX_RUNNING") \
		$(if $(EVAL_FOLLOW),--follow "$$EVAL_FOLLOW")

search: venv
	@$(PY) -m jobs search --exp "$$EXP" --space "$$SPACE" --trials "$$TRIALS" --seeds "$$SEEDS" \
		--max-running "$$MAX_RUNNING" --overrides "$$OVERRIDES" --runs "$$RUNS" --results "$$RESULTS" \
		--cluster "$$CLUSTER" --pruner "$$PRUNER" --sampler "$$SAMPLER" --rungs "$$RUNGS" --name "$$NAME" $(WAIT_FLAG)

status: venv
	@$(PY) -m jobs status --runs "$$RUNS" --sweep "$$SWEEP" --search "$$SEARCH"

logs: venv
	@$(PY) -m jobs logs $(RUN_ARGS)

cancel: venv
	@$(PY) -m jobs cancel $(RUN_ARGS) --sweep "$$SWEEP"

test: venv
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-unit: venv
	$(PY) -m pytest -q -m unit $(PYTEST_ARGS)

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

slurm-up:
	@bash scripts/slurm-up.sh

analyze: venv
	@$(PY) -m analysis evaluate $(RUN_ARGS) --sweep "$$SWEEP" --results "$$RESULTS" --episodes "$$EPISODES" --cluster "$$CLUSTER" \
		$(WAIT_FLAG) $(if $(MAX_EPISODE_STEPS),--max-episode-steps "$$MAX_EPISODE_STEPS")

compare: venv
	@$(PY) -m analysis compare --exps "$$EXPS" --sweep "$$SWEEP" --runs "$$RUNS" --by "$$BY" --stat "$$STAT" \
		--profile-at "$$PROFILE_AT" --pairs "$$PAIRS" --results "$$RESULTS" --episodes "$$EPISODES" \
		$(if $(MAX_EPISODE_STEPS),--max-episode-steps "$$MAX_EPISODE_STEPS")

videos: venv
	@$(PY) -m analysis videos $(RUN_ARGS) --sweep "$$SWEEP" --results "$$RESULTS" --episodes "$$EPISODES" \
		$(if $(MAX_EPISODE_STEPS),--max-episode-steps "$$MAX_EPISODE_STEPS")

publish: venv
	@$(PY) -m analysis publish --exps "$$EXPS" --sweep "$$SWEEP" --runs "$$RUNS" --results "$$RESULTS" --out "$$PUBLISHED" --stat "$$STAT" \
		--partial "$$PARTIAL" --keep "$$KEEP" --drop "$$DROP" --pairs "$$PAIRS" \
		--episodes "$$EPISODES" $(if $(MAX_EPISODE_STEPS),--max-episode-steps "$$MAX_EPISODE_STEPS")

# RUNS left at its default: none where it is absent (a fresh clone, a copied RESULTS), and none for
# a publication (RESULTS=results/published), whose page shows its own runs/, never this checkout's
REPORT_RUNS = $(if $(and $(filter file,$(origin RUNS)),$(or $(if $(wildcard $(RUNS)),,absent),$(wildcard $(RESULTS)/.publication.json))),,$$RUNS)

report: venv
	@$(PY) -m analysis report --results "$$RESULTS" --runs "$(REPORT_RUNS)" --exps "$$EXPS" --sweep "$$SWEEP" \
		--pairs "$$PAIRS" --stat "$$STAT" --episodes "$$EPISODES" \
		$(if $(MAX_EPISODE_STEPS),--max-episode-steps "$$MAX_EPISODE_STEPS")

bench: venv
	$(PY) -m bench
	$(PY) -m bench.orchestration

# qualify a node: what it is, how fast the image agent trains there, and an exact resume
check-node: venv
	@$(PY) -m jobs.check_node --exp "$${EXP:-image-50k-buffer}" --overrides "$$OVERRIDES" --cluster "$$CLUSTER" --runs "$$RUNS"
