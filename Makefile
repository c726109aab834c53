# The two commands of the README:  `make demo` (the main job)  and  `make test` (the tests; CI runs it).
# Both create the virtual environment on first use, from pyproject.toml alone.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test fleet lint clean reproduce reproduce-tiny

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Replay the example drive twice through the embedded tile server: the second run reads the prior the first wrote.
demo: $(STAMP)
	$(BIN)/nmp-client replay examples/straight-road/scene.json --out out/demo/run-1
	$(BIN)/nmp-client replay examples/straight-road/scene.json --out out/demo/run-2
	$(BIN)/python -c "import json; [print(r, json.load(open(f'out/demo/{r}/summary.json'))['prior']) for r in ('run-1', 'run-2')]"

test: $(STAMP)
	$(BIN)/python -m pytest

fleet: $(STAMP)
	$(BIN)/nmp-client fleet examples/straight-road/scene.json --vehicles 8 --out out/fleet

# Issue 4 / paper Table 1 on our data: render the datasets, train both base models and their NMP fusion,
# evaluate baseline vs +NMP, write results/full/ and ship model/checkpoints/*.pt + MODEL_CARD.md.
# Resumable: rerun after an interruption and finished steps are skipped.
reproduce: $(STAMP)
	$(BIN)/nmp-train all --config configs/full.toml

# The same pipeline at CI size (seconds), into out/train-tiny/.
reproduce-tiny: $(STAMP)
	$(BIN)/nmp-train all --config configs/tiny.toml

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf out .nmp
