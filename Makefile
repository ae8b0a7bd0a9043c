# econsg: `make scene` runs the demo end to end, `make test` runs the suite (both set up .venv).
SCENE ?= demo
export OMP_WAIT_POLICY ?= PASSIVE
PY := .venv/bin/python
STAMP := .venv/.econsg-installed
RASTER_STAMP := build/raster_ext/.built

.PHONY: setup scene test bench ablation study clean-cache help

help:
	@echo "make scene [SCENE=demo|room0|lego]  set up .venv if needed, run configs/\$$SCENE.yaml"
	@echo "make test                           set up .venv if needed, run the test suite"
	@echo "make bench [EDIT_SEEDS=0,1,2]        benchmarks: a table, and outputs/bench.json (removal over those fits)"
	@echo "make ablation [SCENE=demo]          the paper's Table 4/5 rows on one scene"
	@echo "make study [STUDY_SCENES=8]         Table 4/5 rows and baselines over procedural test scenes, 95% CIs"

$(STAMP): pyproject.toml scripts/setup_venv.sh
	@scripts/setup_venv.sh
	@touch $@

$(RASTER_STAMP): $(STAMP) $(wildcard raster/csrc/*) raster/build.py raster/_ext.py
	@$(PY) -m raster.build
	@mkdir -p $(dir $@) && touch $@

setup: $(STAMP) $(RASTER_STAMP)

scene: setup
	$(PY) -m pipeline.cli run configs/$(SCENE).yaml

# The Dask / S3 tests run in their own process first: each starts real clusters and a moto server,
# and a hang there must not be able to take the rest of the suite with it (pytest-timeout bounds each test).
test: setup
	$(PY) -m pytest tests/pipeline/test_dask_s3.py
	$(PY) -m pytest --ignore=tests/pipeline/test_dask_s3.py

# The removal benchmark over three fits of the demo (one fit's removal figure is one draw; the two
# extra fits cost ~6 min the first time, then they are cached): EDIT_SEEDS= for one fit.
EDIT_SEEDS ?= 0,1,2
bench: setup
	ECONSG_BENCH_EDIT_SEEDS=$(EDIT_SEEDS) $(PY) -m bench

ablation: setup
	$(PY) -m apps.ablation configs/$(SCENE).yaml

STUDY_SCENES ?= 8
study: setup
	$(PY) -m apps.study simulator --split validation --scenes $(STUDY_SCENES)
	nice -n 10 $(PY) -m apps.study --split test --scenes $(STUDY_SCENES)

clean-cache:
	rm -rf cache/$(SCENE) outputs/$(SCENE)
