# `make train` sets up and trains PPG on AntBulletEnv-v0; `make test` sets up and runs ruff, mypy and the tests
# (two at a time: pytest-xdist; `make test-all` adds the slow ones);
# `make bench` runs the benchmarks of docs/benchmarks.md.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch is pinned to the CPU build that these machines install from their local wheel set;
# an unpinned torch pulls a multi-GB CUDA build.
TORCH := torch==2.13.0

.PHONY: train test test-all setup bench chromium

$(BIN)/ppg-viz: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

setup: $(BIN)/ppg-viz

train: setup
	$(BIN)/ppg-viz train --env AntBulletEnv-v0 $(ARGS)

# The browser tests drive Debian's Chromium (Playwright cannot download browsers here).
chromium:
	@command -v chromium >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

test: setup chromium
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/pytest -n 2 --dist loadgroup --durations=15

test-all: setup chromium
	$(BIN)/pytest -n 2 --dist loadgroup -m ''

# `make bench` runs the command of every table in docs/benchmarks.md, in its order. Lab latency,
# replay and recording size read RUN, a 1M-step HopperBulletEnv-v0 run trained once (its run.rrd
# is removed again when the training fails, so the next `make bench` trains it anew).
RUN := bench/out/hopper-1m

$(RUN)/run.rrd: | setup
	rm -rf $(RUN)
	$(BIN)/ppg-viz train --env HopperBulletEnv-v0 --total-steps 1000000 --no-viewer --no-control-room --no-open --out $(RUN) || { rm -f $@; exit 1; }

bench: setup chromium $(RUN)/run.rrd
	$(BIN)/python bench/throughput.py --env AntBulletEnv-v0 --epochs 5
	$(BIN)/python bench/startup.py --env AntBulletEnv-v0 --runs 3
	$(BIN)/python bench/grid_overhead.py --env HopperBulletEnv-v0 --epochs 5 --repeats 3
	$(BIN)/python bench/grid_page.py --env HopperBulletEnv-v0 --every-secs 2 10 30 --repeats 1
	$(BIN)/python bench/viewer_overhead.py --env AntBulletEnv-v0 --epochs 10 --rounds 2
	$(BIN)/python bench/viewer_overhead.py --env AntBulletEnv-v0 --epochs 6 --rounds 2 --robot-every 2
	$(BIN)/python bench/viewer_overhead.py --env AntBulletEnv-v0 --epochs 10 --rounds 2 --page --skip-epochs 4
	$(BIN)/python bench/page_arrivals.py --rrd $(RUN)/run.rrd
	$(BIN)/python bench/sb3_overhead.py --steps 20480 --rounds 3
	$(BIN)/python bench/sb3_overhead.py --modes loss/epoch loss/step rollout/epoch rollout/step --rounds 3
	$(BIN)/python bench/trl_overhead.py --models tiny --rounds 20 --steps 24
	$(BIN)/python bench/trl_overhead.py --models 10m --rounds 3 --steps 12
	$(BIN)/python bench/whatif.py
	$(BIN)/python bench/whatif.py --env AntBulletEnv-v0
	$(BIN)/python bench/lab_latency.py --run-dir $(RUN) --rrd $(RUN)/run.rrd
	$(BIN)/python bench/lab_latency.py --run-dir $(RUN) --server-threads 2
	rm -rf bench/out/soak
	$(BIN)/python bench/soak.py --out bench/out/soak
	$(BIN)/python bench/learning.py --envs InvertedPendulumBulletEnv-v0 HopperBulletEnv-v0 --algos ppg ppo vpg --seeds 10000 10001 --total-steps 40000
	$(BIN)/python bench/rrd_budget.py --run-dir $(RUN)
