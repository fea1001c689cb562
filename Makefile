# nerflab: every stage is a directory; make chains the directories.
#
#   make pipeline           synth -> pose -> train -> eval on the default scene (report in runs/default)
#   make pipeline IMAGES=DIR  pose -> train -> eval on a folder of photos (VIDEO=FILE: frames first)
#   make test               run the test suite (not the slow tests)
#
# Both create or refresh the virtual environment (.venv) first.

SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch: this pin resolves to the CPU wheel where one is provided locally and to the normal
# PyPI build elsewhere; override, e.g. `make test TORCH_SPEC=torch`, to take another release.
TORCH_SPEC ?= torch==2.13.0

SCENE ?= default
IMAGES ?=
VIDEO ?=
FRAMES ?= 48
ifneq ($(VIDEO),)
OUT ?= runs/$(basename $(notdir $(VIDEO)))
else ifneq ($(IMAGES),)
OUT ?= runs/$(notdir $(patsubst %/,%,$(patsubst %/images,%,$(patsubst %/,%,$(IMAGES)))))
endif
OUT ?= runs/$(SCENE)
RES ?= 256
VIEWS ?= $(if $(filter capture,$(SCENE)),48,40)
SPP ?= 64
SEED ?= 0
PRESET ?= fast
POSES ?= colmap
ITERS ?=
MINUTES ?=
DOWNSCALE ?= 1
PYTEST_ARGS ?=

.PHONY: lint docs venv synth pose train render export geometry-table bench-nerf bench-roofline tradeoff pipeline batch bench bench-update ablation capture-study test test-slow test-all llvm clean help

help:
	@sed -n '1,8p' Makefile

$(VENV)/.stamp: pyproject.toml Makefile
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	@$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[dev,view]"
	@$(MAKE) --no-print-directory llvm
	@touch $@

venv: $(VENV)/.stamp

# Mitsuba's llvm_ad_rgb needs LLVM >= 16 (Debian's 14/15 crash it). Install libllvm19 when we are
# root on a Debian-like system; otherwise synth falls back to scalar_rgb and says so.
llvm:
	@if ls /usr/lib/*/libLLVM.so.19* /usr/lib/*/libLLVM-19.so* >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing libllvm19 for Mitsuba's LLVM back end"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null) \
	    || echo "warning: libllvm19 could not be installed; synth will use scalar_rgb"; \
	else echo "note: no libLLVM >= 16 found and not root; synth will use the slower scalar_rgb variant"; fi

# synth itself skips a dataset whose fingerprint (scene + settings) is unchanged.
synth: venv
	$(BIN)/nerflab synth --scene $(SCENE) --out $(OUT)/data --res $(RES) --views $(VIEWS) --spp $(SPP) --seed $(SEED)

MAPPER ?= global
pose: synth
	$(BIN)/nerflab pose $(OUT)/data --out $(OUT)/pose-$(MAPPER) --mapper $(MAPPER)

train: synth
	$(BIN)/nerflab train $(OUT)/data --out $(OUT)/nerf-$(PRESET) --preset $(PRESET) --downscale $(DOWNSCALE) \
	  $(if $(ITERS),--iters $(ITERS)) $(if $(MINUTES),--minutes $(MINUTES))

render: venv
	$(BIN)/nerflab render $(OUT)/nerf-$(PRESET) --out $(OUT)/render-$(PRESET)

# The pipeline's run along an orbit of its training cameras, colour | depth (runs/SCENE/orbit-PRESET-POSES.mp4),
# and the live web viewer of it (http://127.0.0.1:PORT; Ctrl-C stops it).
.PHONY: video view
PORT ?= 8080
video: venv
	$(BIN)/nerflab render $(OUT)/nerf-$(TAG) --path orbit --video $(OUT)/orbit-$(TAG).mp4 --with-depth --max-side 256
view: venv
	$(BIN)/nerflab view $(OUT)/nerf-$(TAG) --port $(PORT)

# Seconds per step, rays/s, peak memory and render time, against a straightforward implementation.
bench-nerf: venv
	$(BIN)/nerflab bench-speed $(BENCH_ARGS)

# How far the fast field's training step is from this machine's GEMM, bandwidth and gather limits, per phase
# (~1-2 min; QUICK=1: seconds; JSON=FILE writes the report).
bench-roofline: venv
	$(BIN)/nerflab roofline $(if $(QUICK),--quick) $(if $(JSON),--json $(JSON))

# Test PSNR/SSIM against training and render time for the presets and a sweep (~25 min; QUICK=1: a few).
tradeoff: venv
	$(BIN)/nerflab tradeoff --out runs/tradeoff $(if $(QUICK),--quick) $(if $(WORKERS),--workers $(WORKERS)) $(TRADEOFF_ARGS)

# ---- the pipeline: nerflab run skips each step whose output is complete and was made from the same inputs and
# arguments (its step.json), refuses one made from others, naming what changed (FORCE=1: redo it and every step after
# it), and resumes an interrupted one ----
TAG := $(PRESET)-$(POSES)
# VIDEOS=0: no orbit and depth videos in the report (they add about 10 s)
VIDEOS ?= 1
PIPELINE_INPUT := $(if $(IMAGES)$(VIDEO),$(if $(IMAGES),--images $(IMAGES),--video $(VIDEO) --frames $(FRAMES)) \
  $(if $(TRUTH),--truth $(TRUTH)),--scene $(SCENE) --poses $(POSES) --res $(RES) --views $(VIEWS) --spp $(SPP) --seed $(SEED))
pipeline: venv
	$(BIN)/nerflab run $(PIPELINE_INPUT) --out $(OUT) --preset $(PRESET) \
	  $(if $(ITERS),--iters $(ITERS)) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(filter 0,$(VIDEOS)),--no-videos) \
	  $(if $(FORCE),--force)

# The trained run's surface as a mesh (RESOLUTION samples per side, marching cubes at ln 2 / cell) and its
# training views' depths as a point cloud: runs/SCENE/export-PRESET-POSES/{mesh,points}.ply (nerflab export).
RESOLUTION ?= 256
export: venv
	$(BIN)/nerflab export $(OUT)/nerf-$(TAG) --mesh $(OUT)/export-$(TAG)/mesh.ply --points $(OUT)/export-$(TAG)/points.ply \
	  --resolution $(RESOLUTION)

# Every built-in scene x (fast, balanced, paper-small): PSNR beside Chamfer-L1 and F-score against the true meshes
# (runs/geometry-table/geometry.md). GEOMETRY_MINUTES bounds each preset's training (each a budget it can use: the
# slower presets need more steps before they form surfaces); MINUTES=2 gives every preset the same 2 minutes.
# untextured gives COLMAP no features to match (it registers no views), so it trains on its true poses.
GEOMETRY_SCENES ?= default glossy multi sphere env_visible capture
GEOMETRY_TRUE_POSE_SCENES ?= untextured
GEOMETRY_MINUTES ?= fast=2,balanced=3,paper-small=4
geometry-table: venv
	$(MAKE) --no-print-directory batch SCENES="$(GEOMETRY_SCENES)" PRESETS="fast balanced paper-small" \
	  BATCH_OUT=runs/geometry-table MINUTES=$(or $(MINUTES),$(GEOMETRY_MINUTES))
	$(MAKE) --no-print-directory batch SCENES="$(GEOMETRY_TRUE_POSE_SCENES)" PRESETS="fast balanced paper-small" \
	  MINUTES=$(or $(MINUTES),$(GEOMETRY_MINUTES)) POSES=true BATCH_OUT=runs/geometry-table

# Scene x preset combinations as one batch of jobs (pipeline/orchestrate/scene_batch.py): an embedded local Ray on this
# machine's cores, or the cluster at RAY_ADDRESS; WORKERS=1: no Ray. Then one summary table.
# make batch-SCENE-PRESET runs one combination through make pipeline (the same layout).
# WORKERS (batch, ablation, tradeoff, bench): most jobs at once; 1: no Ray, one after the other.
SCENES ?= default glossy
PRESETS ?= fast
BATCH_OUT ?= runs/batch
WORKERS ?=
BATCH_ARGS ?=
batch-%: venv
	$(MAKE) --no-print-directory pipeline SCENE=$(word 1,$(subst -, ,$*)) PRESET=$(subst $(word 1,$(subst -, ,$*))-,,$*) \
	  OUT=$(BATCH_OUT)/$(word 1,$(subst -, ,$*)) POSES=$(POSES) ITERS=$(ITERS) MINUTES=$(MINUTES)
batch: venv
	$(BIN)/nerflab batch --scenes $(subst $(space),$(comma),$(strip $(SCENES))) \
	  --presets $(subst $(space),$(comma),$(strip $(PRESETS))) --poses $(POSES) --out $(BATCH_OUT) \
	  $(if $(ITERS),--iters $(ITERS)) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(WORKERS),--workers $(WORKERS)) $(BATCH_ARGS)

# The paper's Table 2 ablation (PROTOCOL=cpu: about 2 h on 2 cores; QUICK=1: minutes; PROTOCOL=paper: a GPU's work).
PROTOCOL ?= cpu
comma := ,
space := $(subst ,, )
ablation: venv
	$(BIN)/nerflab ablation --out runs/ablation-$(if $(QUICK),quick,$(PROTOCOL)) --protocol $(PROTOCOL) $(if $(QUICK),--quick) \
	  $(if $(WORKERS),--workers $(WORKERS)) $(if $(DRY_RUN),--dry-run) \
	  $(if $(ABLATION_SCENES),--scenes $(ABLATION_SCENES),$(if $(filter command line environment,$(origin SCENES)),--scenes $(subst $(space),$(comma),$(strip $(SCENES)))))

# What each capture artefact costs (make capture-study QUICK=1: under an hour; the full study about two).
capture-study: venv
	$(BIN)/nerflab capture-study --out runs/capture-study $(if $(QUICK),--quick) $(if $(MINUTES),--minutes $(MINUTES))

# Regression benchmarks against pipeline/benchmarks/baselines.json (exit 1 on a regression).
bench: venv
	$(BIN)/nerflab bench $(if $(WORKERS),--workers $(WORKERS))

bench-update: venv
	$(BIN)/nerflab bench --update --repeats 3 $(if $(WORKERS),--workers $(WORKERS))

# ruff: imports, undefined names, style, lines of at most 100 columns, and the formatter's layout
lint: venv
	$(BIN)/ruff check synth nerf pipeline tests
	$(BIN)/ruff format --check synth nerf pipeline tests

# docs/cli.md from the argument parsers (a test fails when it drifts)
docs: venv
	$(BIN)/python -c "from pipeline.commands.main import reference_markdown as r; open('docs/cli.md', 'w').write(r())"

test: venv
	$(BIN)/python -m pytest -m "not slow" $(PYTEST_ARGS)

test-slow: venv
	$(BIN)/python -m pytest -m slow $(PYTEST_ARGS)

test-all: venv
	$(BIN)/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf runs .pytest_cache
