# The README's two commands: `make demo` and `make test`. Both create .venv and install the project.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

# constraints.txt pins every package the tests passed with (pip constraints: versions, not what to
# install); a changed constraints.txt or pyproject.toml reinstalls. `make lock` regenerates it.
LOCK := constraints.txt

$(BIN)/propvent: pyproject.toml $(LOCK)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade -c $(LOCK) pip
	$(BIN)/pip install -q -c $(LOCK) -e '.[test]'
	touch $@

install: $(BIN)/propvent

demo: install
	$(BIN)/propvent demo

test: install
	$(BIN)/python -m pytest

# Regenerate the pins from what the registry resolves today, in a throw-away venv (the extras of the
# tests, of `make reports` and of `make browser-test` included); then run `make test` and commit constraints.txt if it passes.
lock:
	rm -rf .venv-lock && $(PY) -m venv .venv-lock
	.venv-lock/bin/pip install -q --upgrade pip
	.venv-lock/bin/pip install -q '.[test,fast,reports,browser]'
	{ echo "# pip constraints: the versions the tests passed with (make lock regenerates; make install uses them)"; \
	  echo "# $$(.venv-lock/bin/python -c 'import platform as p; print(p.python_implementation(), p.python_version(), p.system(), p.machine())')"; \
	  .venv-lock/bin/pip freeze --all --exclude-editable | grep -v -i -E '^(propvent|setuptools|wheel)( @|==)'; } > $(LOCK)
	rm -rf .venv-lock

# The check that an unpinned install still works: what a user gets from `pip install propvent` today.
test-unpinned:
	rm -rf .venv-unpinned && $(PY) -m venv .venv-unpinned
	.venv-unpinned/bin/pip install -q --upgrade pip
	.venv-unpinned/bin/pip install -q -e '.[test]'
	PROPVENT_UNPINNED=1 .venv-unpinned/bin/python -m pytest

# The web viewer in a real browser (issue 21 item 8, tests/test_browser.py; ~4 min on 2 cores, outside `make test`):
# Playwright from the [browser] extra drives the system Chromium, which this does not install (Debian:
# apt-get install chromium; elsewhere PROPVENT_CHROMIUM=PATH). Never `playwright install`.
CHROMIUM ?= $(or $(PROPVENT_CHROMIUM),/usr/bin/chromium)

browser-test: install
	$(BIN)/pip install -q -c $(LOCK) -e '.[test,browser]'
	@test -x '$(CHROMIUM)' || { echo "make browser-test: no Chromium at $(CHROMIUM): apt-get install chromium (or PROPVENT_CHROMIUM=PATH)"; exit 2; }
	PROPVENT_CHROMIUM='$(CHROMIUM)' $(BIN)/python -m pytest -m browser tests/test_browser.py -rs

.PHONY: install demo test lock test-unpinned browser-test

# Everything behind the numbers of docs/results.md, in order (about 4 h on 2 cores, alone on the machine:
# tuning ~1.5 h, evaluate ~30 min, control-eval ~40 min, the benchmarks ~20 min, the drill 30 min).
# The only target that writes the tracked reports/ and models/: each command is given its output here
# (without one, every command writes under runs/<command>/).
reports: install
	$(BIN)/pip install -q -e '.[reports,fast]'
	$(BIN)/propvent dataset --out data/regular --duration 120 --sea regular
	$(BIN)/propvent dataset --out data/irregular --duration 600 --sea irregular
	$(BIN)/propvent tune --jobs 2 --out reports/tuning.json
	$(BIN)/propvent train --from-tuning reports/tuning.json --out models/default.ubj
	$(BIN)/propvent train --from-tuning reports/tuning.json --variant motion --out models/motion.ubj
	$(BIN)/propvent train --from-tuning reports/tuning.json --kind horizon --out models/horizon.ubj
	$(BIN)/propvent train --from-tuning reports/tuning.json --kind horizon --variant motion --out models/horizon-motion.ubj
	$(BIN)/propvent evaluate --model models/default.ubj --tuning reports/tuning.json --out reports
	$(BIN)/python -m propvent.training.broad data --root data/broad
	$(BIN)/python -m propvent.training.broad train --root data/broad --models models
	$(BIN)/python -m propvent.training.broad report --root data/broad --variants forecast --out reports/broad/forecast
	$(BIN)/python -m propvent.training.broad report --root data/broad --variants motion_forecast --out reports/broad/motion_forecast
	$(BIN)/python -m propvent.training.broad learning --root data/broad --variants forecast --out reports/broad/forecast
	$(BIN)/python -m propvent.training.broad learning --root data/broad --variants motion_forecast --out reports/broad/motion_forecast
	$(BIN)/propvent evaluate --tradeoff --broad-root data/broad --out reports/tradeoff --nthread 2
	$(BIN)/propvent evaluate --table5-models --seas regular --out reports/table5_broad
	$(BIN)/propvent control-eval --out reports/control_eval_broad_motion --conditions "$$($(BIN)/python -m propvent.training.broad conditions --splits test)" --sea irregular --variants motion_forecast --strategies never,identify,predict,horizon,oracle --duration 240 --no-figures
	$(BIN)/propvent control-eval --out reports/control_eval_broad_motion_seeds --conditions "$$($(BIN)/python -m propvent.training.broad conditions --splits test)" --sea irregular --variants motion_forecast --strategies never,predict,horizon,oracle --seeds 1001,1002 --duration 240 --no-figures
	$(BIN)/propvent control-eval --out reports/control_eval_broad --conditions "$$($(BIN)/python -m propvent.training.broad conditions --splits test)" --sea both --variants forecast --strategies never,identify,predict,horizon,oracle --duration 120 --no-figures
	$(BIN)/propvent control-eval --transition-times 0.25,0.5,1 --out reports
	$(BIN)/propvent bench-plant --out reports/bench_plant.json
	$(BIN)/propvent bench --rates 1000 --thrusters 1,4,16,40 --batch 1,10 --receive block --duration 10 --out reports/bench
	$(BIN)/propvent bench --rates 1000 --thrusters 1 --batch 1 --receive block,spin --duration 10 --no-input-cost --out reports/bench_echo
	$(BIN)/propvent bench --rates 1000 --thrusters 40 --batch 10 --receive block --duration 600 --echo-duration 10 --no-input-cost --out reports/bench_soak
	$(BIN)/python -m propvent.bench_classifier --blocks --thrusters 1 40 --block 1 10 --samples 1000 > reports/bench/blocks.txt
	$(BIN)/propvent drill --duration 1800 --thrusters 4 --out reports/drill

.PHONY: reports
