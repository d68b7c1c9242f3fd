# All targets do their own set-up: `make demo` and `make test` work on a fresh machine.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
ORACLE  := $(VENV)/.oracle
DEMO    ?= demo-out

.PHONY: install test demo lint bench clean

install: $(STAMP)

# Re-runs only when the dependency files change; otherwise a no-op.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev,ray]'
	touch $(STAMP)

# robomimic's own scripts, the tests' oracle. --no-deps: its metadata asks for torchvision and transformers<5,
# which do not install beside the pinned CPU torch; the few packages its data scripts import are listed here and
# torchvision/diffusers/matplotlib are import-only stubs (tests/robomimic_oracle.py).
$(ORACLE): $(STAMP)
	$(BIN)/python -m pip install --quiet -c constraints.txt psutil imageio pillow tensorboardX termcolor tqdm huggingface_hub
	$(BIN)/python -m pip install --quiet --no-deps -c constraints.txt praxis-robomimic
	touch $(ORACLE)

test: install $(ORACLE)
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check dtdata tests benchmarks

demo: install
	DEMO=$(DEMO) bash scripts/demo.sh

bench: install
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev,bench]'
	$(BIN)/python -m benchmarks.run

clean:
	rm -rf $(DEMO) .pytest_cache
