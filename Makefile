# pss-drake: the two commands a newcomer needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip --disable-pip-version-check -q
# torch is pinned and installed before the `vlm` extra: any other torch request pulls a
# multi-GB CUDA build, while 2.13.0 resolves to the CPU build.
TORCH  ?= torch==2.13.0

.PHONY: demo test lint format assets bench benchmark calibrate pictures clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip

$(VENV)/.installed: pyproject.toml | $(PY)
	$(PIP) install -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(PY)
	$(PIP) install "$(TORCH)"
	$(PIP) install -e ".[dev,vlm,ray]"
	touch $@ $(VENV)/.installed

assets: $(VENV)/.installed
	$(VENV)/bin/pss-drake assets

demo: $(VENV)/.installed assets
	MUJOCO_GL=egl $(VENV)/bin/pss-drake walk --out out/walk
	MUJOCO_GL=egl $(VENV)/bin/pss-drake demo --out out/demo
	cp out/demo/ceiling_00_speed.png out/walk/walk_velocity.png docs/

test: $(VENV)/.installed-dev assets
	$(VENV)/bin/ruff check .
	HF_HUB_OFFLINE=1 MUJOCO_GL=egl $(PY) -m pytest

lint: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(VENV)/.installed-dev
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(VENV)/.installed assets
	$(VENV)/bin/pss-drake bench locomotion
	$(VENV)/bin/pss-drake bench filter
	$(VENV)/bin/pss-drake bench startup
	$(VENV)/bin/pss-drake bench parser
	MUJOCO_GL=egl $(VENV)/bin/pss-drake bench tracking

clean:
	rm -rf $(VENV) out build *.egg-info .pytest_cache .ruff_cache

# The full benchmark (every method x 150 configurations, ~20 min on 2 cores) and its summary.
benchmark: $(VENV)/.installed assets
	MUJOCO_GL=egl $(VENV)/bin/pss-drake benchmark --methods plain_cbf backup_cbf pss pss_no_conformal pss_oracle omnivla --workers 2 --out out/benchmark
	$(VENV)/bin/pss-drake summarize out/benchmark
	cp out/benchmark/results.csv docs/benchmark_results.csv
	cp out/benchmark/summary.md docs/benchmark_summary.md
	cp out/benchmark/headline.md docs/benchmark_headline.md
	cp out/benchmark/safe_rate.png docs/benchmark_safe_rate.png

# The shipped conformal calibration, made in pss's own closed loop to a fixed point (a round of
# the data policy, then up to 2 rounds of pss with the previous file in the loop, 600
# trajectories each, and 600 held out in the shipped file's loop; resumable: run it again after
# an interruption), and its coverage. Delete out/calibration to remake it from scratch.
calibrate: $(VENV)/.installed assets
	MUJOCO_GL=egl $(VENV)/bin/pss-drake calibrate --workers 2 --coverage --resplits 1000 --out models/calibration.json

# The README's Meshcat picture: a frame of ceiling_00's pss replay, rendered by Debian's
# chromium (apt-get install chromium) headless with software WebGL.
CHROMIUM ?= chromium
pictures: $(VENV)/.installed assets
	mkdir -p out/pictures
	MUJOCO_GL=egl $(VENV)/bin/pss-drake episode ceiling_00 --method pss --full --meshcat-html out/pictures/ceiling_00_pss.html
	$(CHROMIUM) --headless --no-sandbox --no-first-run --disable-background-networking --disable-component-update --disable-sync --user-data-dir=out/pictures/chromium --enable-unsafe-swiftshader --use-angle=swiftshader --window-size=1280,800 --virtual-time-budget=9000 --screenshot=docs/meshcat_ceiling_00.png file://$(CURDIR)/out/pictures/ceiling_00_pss.html
