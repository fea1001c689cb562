# nerflab: every stage is a directory; make chains the directories.
#
#   make pipeline             synth -> pose -> train -> eval on the default scene (report in runs/default)
#   make pipeline IMAGES=DIR  pose -> train -> eval on a folder of photos (VIDEO=FILE: frames first)
#   make test                 run the test suite (not the slow tests)
#
# Both create or refresh the virtual environment (.venv) first. `make help` lists every target and
# variable: each has one `## ` line just above it, and that line is what help prints (a test checks
# that none is missing). docs/make.md has the details.

SHELL := /bin/bash
## the Python that creates the virtual environment
PYTHON ?= python3
## the virtual environment's folder
VENV ?= .venv
BIN := $(VENV)/bin
# torch: this pin resolves to the CPU wheel where one is provided locally and to the normal
# PyPI build elsewhere; override, e.g. `make test TORCH_SPEC=torch`, to take another release.
## what pip is asked for when the environment has no torch (TORCH_SPEC=torch: the newest)
TORCH_SPEC ?= torch==2.13.0

# ---- what a pipeline runs on ----
## a built-in scene (nerflab synth --list-scenes) or a scene file
SCENE ?= default
## a folder of PNG/JPG photos instead of a scene: pose -> train -> eval
IMAGES ?=
## a video instead of a scene: frames -> pose -> train -> eval
VIDEO ?=
## with VIDEO: frames kept, the sharpest of each window
FRAMES ?= 48
## with IMAGES or VIDEO: a dataset with the true cameras, to score the poses
TRUTH ?=
ifneq ($(VIDEO),)
OUT ?= runs/$(basename $(notdir $(VIDEO)))
else ifneq ($(IMAGES),)
OUT ?= runs/$(notdir $(patsubst %/,%,$(patsubst %/images,%,$(patsubst %/,%,$(IMAGES)))))
endif
## output root (with IMAGES or VIDEO: runs/NAME, the folder's or the video's name)
OUT ?= runs/$(SCENE)
## synth: image width = height in pixels
RES ?= 256
## synth: views rendered (48 for the capture scene, else 40)
VIEWS ?= $(if $(filter capture,$(SCENE)),48,40)
## synth: path-tracer samples per pixel
SPP ?= 64
## the seed of every step, synth's renders and the training (default: synth's 0, the preset's)
SEED ?=
## training preset: fast, balanced, paper-small or paper (docs/nerf.md#presets)
PRESET ?= fast
## colmap: train on the pose stage's cameras; true: on the true ones (scenes only)
POSES ?= colmap
## training steps (default: the preset's; batch: per preset, e.g. fast=2000,balanced=4000)
ITERS ?=
## training time budget in minutes (batch: per preset, e.g. fast=2,balanced=4)
MINUTES ?=
## 0: the report without its orbit and depth videos (they add about 10 s)
VIDEOS ?= 1
## 1: redo a step whose output was made from other inputs, and every step after it
FORCE ?=
TAG := $(PRESET)-$(POSES)
## the trained run that render, video, view and export read (make train's: RUN=OUT/nerf-PRESET)
RUN ?= $(OUT)/nerf-$(TAG)
RUN_DIR = $(patsubst %/,%,$(RUN))
RUN_ROOT = $(patsubst %/,%,$(dir $(RUN_DIR)))
RUN_NAME = $(patsubst nerf-%,%,$(notdir $(RUN_DIR)))
## pose: COLMAP's mapper, global or incremental
MAPPER ?= global
## train: image downscale factor, 1, 2, 4 or 8
DOWNSCALE ?= 1
## view: the live viewer's port (http://127.0.0.1:PORT)
PORT ?= 8080
## export: marching-cubes samples per side
RESOLUTION ?= 256
## 1: the short version (bench-nerf, bench-roofline, tradeoff, ablation, capture-study)
QUICK ?=
## bench-nerf, bench-roofline: also write the report as JSON to this file
JSON ?=
## bench-nerf: more nerflab bench-speed flags
BENCH_ARGS ?=
## pytest's arguments for test, test-slow and test-all, e.g. "-k pose -x"
PYTEST_ARGS ?=

comma := ,
space := $(subst ,, )

.PHONY: help venv llvm synth pose train render video view export pipeline geometry-table batch \
  ablation capture-study multiscale tradeoff bench bench-update bench-nerf bench-roofline lint docs test \
  test-slow test-all clean

## this list of every target and variable
help:
	@awk 'BEGIN { print "make TARGET [VARIABLE=value ...]; docs/make.md has the details" } \
	  /^## / { doc = substr($$0, 4); next } \
	  doc != "" && /^[a-z][a-z0-9%-]*:/ { split($$0, t, ":"); tg[++nt] = sprintf("  %-18s %s", t[1], doc) } \
	  doc != "" && /^[A-Z_]+ [?]=/ { v = $$0; sub(/^[A-Z_]+ [?]= ?/, "", v); \
	    if (index(v, "$$") > 0) v = "..."; vr[++nv] = sprintf("  %-30s %s", $$1 "=" v, doc) } \
	  { doc = "" } \
	  END { print "\ntargets:"; for (i = 1; i <= nt; i++) print tg[i]; \
	    print "\nvariables (VARIABLE=default; ...: see its line):"; for (i = 1; i <= nv; i++) print vr[i] }' \
	  $(firstword $(MAKEFILE_LIST))

$(VENV)/.stamp: pyproject.toml Makefile
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	@$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[dev,view]"
	@$(MAKE) --no-print-directory llvm
	@touch $@

## create or refresh .venv (torch, nerflab editable with its dev and view extras, then make llvm)
venv: $(VENV)/.stamp

# Mitsuba's llvm_ad_rgb needs LLVM >= 16 (Debian's 14/15 crash it). Install libllvm19 when we are
# root on a Debian-like system; otherwise synth falls back to scalar_rgb and says so.
## install libllvm19 for Mitsuba when root on Debian/Ubuntu, else say what synth will use
llvm:
	@if ls /usr/lib/*/libLLVM.so.19* /usr/lib/*/libLLVM-19.so* >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing libllvm19 for Mitsuba's LLVM back end"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null) \
	    || echo "warning: libllvm19 could not be installed; synth will use scalar_rgb"; \
	else echo "note: no libLLVM >= 16 found and not root; synth will use the slower scalar_rgb variant"; fi

# ---- one stage at a time: each runs its command every time, into its own directory (synth itself
# skips a dataset whose scene and settings are unchanged). They keep no pipeline records, so these
# directories are apart from the pipeline's, except synth's OUT/data. ----
## one stage: render SCENE's dataset into OUT/data
synth: venv
	$(BIN)/nerflab synth --scene $(SCENE) --out $(OUT)/data --res $(RES) --views $(VIEWS) --spp $(SPP) $(if $(SEED),--seed $(SEED))

## one stage: COLMAP on OUT/data into OUT/pose-MAPPER (not the pipeline's OUT/pose)
pose: synth
	$(BIN)/nerflab pose $(OUT)/data --out $(OUT)/pose-$(MAPPER) --mapper $(MAPPER)

## one stage: train on the TRUE cameras of OUT/data into OUT/nerf-PRESET (not on make pose's)
train: synth
	$(BIN)/nerflab train $(OUT)/data --out $(OUT)/nerf-$(PRESET) --preset $(PRESET) --downscale $(DOWNSCALE) \
	  $(if $(ITERS),--iters $(ITERS)) $(if $(MINUTES),--minutes $(MINUTES))

# ---- on a trained run: RUN, by default the pipeline's OUT/nerf-PRESET-POSES; each writes beside it,
# named after it (RUN=runs/default/nerf-paper-small: runs/default/render-paper-small, ...) ----
## RUN's test views into render-NAME beside it (RUN=.../nerf-NAME)
render: venv
	$(BIN)/nerflab render $(RUN_DIR) --out $(RUN_ROOT)/render-$(RUN_NAME)

## RUN along an orbit of its training cameras, colour | depth: orbit-NAME.mp4 beside it
video: venv
	$(BIN)/nerflab render $(RUN_DIR) --path orbit --video $(RUN_ROOT)/orbit-$(RUN_NAME).mp4 --with-depth --max-side 256

## the live web viewer of RUN at http://127.0.0.1:PORT (Ctrl-C stops it)
view: venv
	$(BIN)/nerflab view $(RUN_DIR) --port $(PORT)

# The surface as a mesh (RESOLUTION samples per side, marching cubes at ln 2 / cell) and the training
# views' depths as a point cloud (nerflab export).
## RUN's surface and depths: export-NAME/mesh.ply and points.ply beside it
export: venv
	$(BIN)/nerflab export $(RUN_DIR) --mesh $(RUN_ROOT)/export-$(RUN_NAME)/mesh.ply \
	  --points $(RUN_ROOT)/export-$(RUN_NAME)/points.ply --resolution $(RESOLUTION)

# ---- the pipeline: nerflab run skips each step whose output is complete and was made from the same inputs and
# arguments (its step.json), refuses one made from others, naming what changed (FORCE=1: redo it and every step after
# it), and resumes an interrupted one. PRESET, ITERS, MINUTES, SEED, VIDEOS and FORCE apply on every path; one not
# given is left to nerflab run's default, so `make pipeline` and `nerflab run` with the same options are the same run. ----
PIPELINE_INPUT = $(if $(IMAGES)$(VIDEO),$(if $(IMAGES),--images $(IMAGES),--video $(VIDEO) --frames $(FRAMES)) \
  $(if $(TRUTH),--truth $(TRUTH)),--scene $(SCENE) --poses $(POSES) --res $(RES) --views $(VIEWS) --spp $(SPP))
## synth -> pose -> train -> eval of SCENE (IMAGES, VIDEO: a capture's) into OUT, then the report's path
pipeline: venv
	$(BIN)/nerflab run $(PIPELINE_INPUT) --out $(OUT) --preset $(PRESET) $(if $(SEED),--seed $(SEED)) \
	  $(if $(ITERS),--iters $(ITERS)) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(filter 0,$(VIDEOS)),--no-videos) \
	  $(if $(FORCE),--force)

# ---- batches and tables ----
# Scene x preset combinations as one batch of jobs (pipeline/orchestrate/scene_batch.py): an embedded local Ray on this
# machine's cores, or the cluster at RAY_ADDRESS; WORKERS=1: no Ray. Then one summary table.
## batch: space-separated scenes
SCENES ?= default glossy
## batch: space-separated presets
PRESETS ?= fast
## batch: output root
BATCH_OUT ?= runs/batch
## batch, ablation, tradeoff, bench: most jobs at once (default: as the CPUs allow); 1: no Ray
WORKERS ?=
## batch: more nerflab batch flags, e.g. --dry-run
BATCH_ARGS ?=
## SCENES x PRESETS through the pipeline as parallel jobs, then BATCH_OUT/summary.{csv,json,md}
batch: venv
	$(BIN)/nerflab batch --scenes $(subst $(space),$(comma),$(strip $(SCENES))) \
	  --presets $(subst $(space),$(comma),$(strip $(PRESETS))) --poses $(POSES) --out $(BATCH_OUT) \
	  $(if $(ITERS),--iters $(ITERS)) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(WORKERS),--workers $(WORKERS)) $(BATCH_ARGS)

## make batch-SCENE-PRESET: one combination through make pipeline, into BATCH_OUT/SCENE
batch-%: venv
	$(MAKE) --no-print-directory pipeline SCENE=$(word 1,$(subst -, ,$*)) PRESET=$(subst $(word 1,$(subst -, ,$*))-,,$*) \
	  OUT=$(BATCH_OUT)/$(word 1,$(subst -, ,$*)) POSES=$(POSES) ITERS=$(ITERS) MINUTES=$(MINUTES)

# untextured gives COLMAP no features to match (it registers no views), so it trains on its true poses.
## geometry-table: the scenes trained on COLMAP's poses
GEOMETRY_SCENES ?= default glossy multi sphere env_visible capture
## geometry-table: the scenes trained on their true poses (COLMAP registers no views of them)
GEOMETRY_TRUE_POSE_SCENES ?= untextured
## geometry-table: each preset's training budget (MINUTES=2: the same 2 minutes for every preset)
GEOMETRY_MINUTES ?= fast=2,balanced=3,paper-small=4
## every built-in scene x (fast, balanced, paper-small): PSNR beside Chamfer-L1 and F-score
geometry-table: venv
	$(MAKE) --no-print-directory batch SCENES="$(GEOMETRY_SCENES)" PRESETS="fast balanced paper-small" \
	  BATCH_OUT=runs/geometry-table MINUTES=$(or $(MINUTES),$(GEOMETRY_MINUTES))
	$(MAKE) --no-print-directory batch SCENES="$(GEOMETRY_TRUE_POSE_SCENES)" PRESETS="fast balanced paper-small" \
	  MINUTES=$(or $(MINUTES),$(GEOMETRY_MINUTES)) POSES=true BATCH_OUT=runs/geometry-table

# ---- studies and benchmarks ----
## ablation: cpu (about 2 h on 2 cores) or paper (a GPU's work)
PROTOCOL ?= cpu
## ablation: 1: print the jobs, their resources and estimated times only
DRY_RUN ?=
## ablation: comma-separated scenes (or SCENES, space-separated)
ABLATION_SCENES ?=
## the NeRF paper's Table 2 ablation into runs/ablation-PROTOCOL (QUICK=1: minutes)
ablation: venv
	$(BIN)/nerflab ablation --out runs/ablation-$(if $(QUICK),quick,$(PROTOCOL)) --protocol $(PROTOCOL) $(if $(QUICK),--quick) \
	  $(if $(WORKERS),--workers $(WORKERS)) $(if $(DRY_RUN),--dry-run) \
	  $(if $(ABLATION_SCENES),--scenes $(ABLATION_SCENES),$(if $(filter command line environment,$(origin SCENES)),--scenes $(subst $(space),$(comma),$(strip $(SCENES)))))

## what each capture artefact costs, into runs/capture-study (QUICK=1: under an hour; else about two)
capture-study: venv
	$(BIN)/nerflab capture-study --out runs/capture-study $(if $(QUICK),--quick) $(if $(MINUTES),--minutes $(MINUTES))

## the multi-scale benchmark (4 scales, near and far cameras, a dolly) into runs/multiscale (~20 min)
multiscale: venv
	$(BIN)/nerflab multiscale --out runs/multiscale $(if $(MINUTES),--minutes $(MINUTES)) $(if $(PRESET),--preset $(PRESET))

## tradeoff: more nerflab tradeoff flags
TRADEOFF_ARGS ?=
## test PSNR/SSIM against training and render time into runs/tradeoff (~25 min; QUICK=1: a few)
tradeoff: venv
	$(BIN)/nerflab tradeoff --out runs/tradeoff $(if $(QUICK),--quick) $(if $(WORKERS),--workers $(WORKERS)) $(TRADEOFF_ARGS)

## regression benchmarks against pipeline/benchmarks/baselines.json (exit 1 on a regression)
bench: venv
	$(BIN)/nerflab bench $(if $(WORKERS),--workers $(WORKERS))

## rewrite the benchmark baselines (the suite 3 times, to measure the noise)
bench-update: venv
	$(BIN)/nerflab bench --update --repeats 3 $(if $(WORKERS),--workers $(WORKERS))

## seconds per step, rays/s, peak memory, render time: straightforward vs fused (QUICK=1: seconds)
bench-nerf: venv
	$(BIN)/nerflab bench-speed $(if $(QUICK),--quick) $(if $(JSON),--json $(JSON)) $(BENCH_ARGS)

## the fast step per phase against this machine's limits (~1-2 min; QUICK=1: seconds)
bench-roofline: venv
	$(BIN)/nerflab roofline $(if $(QUICK),--quick) $(if $(JSON),--json $(JSON))

# ---- tests and housekeeping ----
## ruff check and ruff format --check over synth nerf pipeline tests
lint: venv
	$(BIN)/ruff check synth nerf pipeline tests
	$(BIN)/ruff format --check synth nerf pipeline tests

## regenerate docs/cli.md from the argument parsers (a test fails when it drifts)
docs: venv
	$(BIN)/python -c "from pipeline.commands.main import reference_markdown as r; open('docs/cli.md', 'w').write(r())"

## the test suite without the tests marked slow
test: venv
	$(BIN)/python -m pytest -m "not slow" $(PYTEST_ARGS)

## the slow tests only (COLMAP runs, real trainings, real Ray clusters)
test-slow: venv
	$(BIN)/python -m pytest -m slow $(PYTEST_ARGS)

## every test
test-all: venv
	$(BIN)/python -m pytest $(PYTEST_ARGS)

## remove runs/ and .pytest_cache
clean:
	rm -rf runs .pytest_cache
