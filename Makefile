# All targets do their own set-up: `make demo` and `make test` work on a fresh machine.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
ORACLE  := $(VENV)/.oracle
# Installs go through uv (pinned in constraints.txt, itself installed with the venv's pip): it fetches and unpacks
# wheels in parallel and compiles their bytecode on every core, half of pip's set-up time here. Like pip, it looks
# in PIP_FIND_LINKS' folders (where a machine keeps its CPU torch wheel), and keeps no cache (--no-cache).
UV      := $(BIN)/python -m uv pip install --python $(BIN)/python --quiet --no-cache --compile-bytecode \
           $(foreach d,$(PIP_FIND_LINKS),--find-links $(d))
DEMO    ?= demo-out
# dtdata's own modules byte-compiled before a run: uv compiles what it installs but not an editable install's
# source, and where PYTHONDONTWRITEBYTECODE is set (as on this project's machines) every process compiled them
# again, about 0.4 CPU s for each command that imports the simulator and torch. Only stale files are redone.
COMPILE := $(BIN)/python -m compileall -q -j 0 dtdata tests benchmarks scripts

.PHONY: install test demo lint bench clean check-lerobot check-minari check-viewer reproduce mutate docs

install: $(STAMP)

# Re-runs only when the dependency files change; otherwise a no-op.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c constraints.txt uv
	$(UV) -c constraints.txt -e '.[dev,ray]'
	touch $(STAMP)

# robomimic's own scripts, the tests' oracle. --no-deps: its metadata asks for torchvision and transformers<5,
# which do not install beside the pinned CPU torch; the few packages its data scripts import are listed here and
# torchvision/diffusers/matplotlib are import-only stubs (tests/robomimic_oracle.py).
$(ORACLE): $(STAMP)
	$(UV) -c constraints.txt psutil imageio pillow tensorboardX termcolor tqdm huggingface_hub
	$(UV) --no-deps -c constraints.txt praxis-robomimic
	touch $(ORACLE)

# Every core (pytest-xdist; one module's tests stay on one worker, so its fixtures are built once; modules handed
# out in collection order, the longest first: tests/conftest.py LONGEST_FIRST), the 15 slowest tests listed at the end.
test: install $(ORACLE)
	$(COMPILE)
	$(BIN)/python -m pytest -q -n auto --dist loadscope --no-loadscope-reorder --durations=15

# Mutation testing of the pure modules against the fast tests (pyproject.toml [tool.mutmut]); the score and
# every survivor, with why it is harmless, are in TESTING.md (scripts/mutation_report.py checks the list).
# Results are kept in mutants/: a later run redoes only what changed (rm -rf mutants to start over).
mutate: install
	$(UV) -c constraints.txt mutmut
	$(BIN)/mutmut run --max-children 2
	$(BIN)/python scripts/mutation_report.py

# The documentation site (mkdocs, material theme) in strict mode: a broken link, a missing page or a warning fails
# it. The CLI reference is generated from the CLI's own --help (docs/hooks.py); the guide's tested blocks run in
# tests/test_docs.py.
docs: install
	$(UV) -c constraints.txt -e '.[docs]'
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

lint: install
	$(BIN)/ruff check dtdata tests benchmarks

demo: install
	$(COMPILE)
	DEMO=$(DEMO) bash scripts/demo.sh

# The seed's result table on generated Lift-All and Can-All -> RESULTS.md (hours on 2 cores: RESULTS.md says how
# many; resumable, finished runs kept in results/). QUICK=1: one seed, 20 episodes, a quarter of the budget (65 min).
reproduce: install
	$(UV) -c constraints.txt -e '.[results]'
	$(COMPILE)
	$(BIN)/python scripts/reproduce.py $(if $(QUICK),--quick)

bench: install $(ORACLE)
	$(UV) -c constraints.txt -e '.[dev,bench]'
	$(COMPILE)
	$(BIN)/python -m benchmarks.run

# LeRobot's own loader on exports of a generated store, an image store and a video store (--video), from a venv of
# its own (LeRobot needs numpy>=2 and rerun-sdk>=0.24); its video decoder, torchcodec, needs the system's FFmpeg
# libraries (Debian's ffmpeg, installed with apt-get where missing). Everything --no-deps from pinned lists over the CPU torch on disk;
# torchvision's wheel is built against CUDA torch, so its C-op registrations are emptied (the check uses none).
LRVENV  := .venv-lerobot
LRSTAMP := $(LRVENV)/.installed
CHECK   ?= check-lerobot-out

$(LRSTAMP): scripts/lerobot-requirements.txt
	test -x $(LRVENV)/bin/python || $(PY) -m venv $(LRVENV)
	$(LRVENV)/bin/python -m pip install --quiet torch==2.13.0
	$(LRVENV)/bin/python -m pip install --quiet --no-deps torchvision==0.28.0 -r scripts/lerobot-requirements.txt
	TV=$$($(LRVENV)/bin/python -c "import importlib.util, os; print(os.path.dirname(importlib.util.find_spec('torchvision').origin))") && \
	  rm -f $$TV/_C.so && for m in _meta_registrations _autograd_registrations; do echo '# emptied by make check-lerobot' > $$TV/$$m.py; done
	touch $(LRSTAMP)

check-lerobot: install $(LRSTAMP)
	command -v ffmpeg >/dev/null || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends ffmpeg)
	CHECK=$(CHECK) DT=$(BIN)/dtdata PY=$(BIN)/python LRPY=$(LRVENV)/bin/python bash scripts/check_lerobot.sh

# Minari's own loader, sampling and filtering, and d3rlpy's offline training (IQL, CQL) on Minari exports of a
# generated store and of an image store, from a venv of its own (Minari 0.5.4 needs numpy>=2, dtdata numpy<2).
MVENV   := .venv-minari
MSTAMP  := $(MVENV)/.installed
MCHECK  ?= check-minari-out

$(MSTAMP): scripts/minari-requirements.txt
	test -x $(MVENV)/bin/python || $(PY) -m venv $(MVENV)
	$(MVENV)/bin/python -m pip install --quiet torch==2.13.0
	$(MVENV)/bin/python -m pip install --quiet -r scripts/minari-requirements.txt
	touch $(MSTAMP)

check-minari: install $(MSTAMP)
	CHECK=$(MCHECK) DT=$(BIN)/dtdata PY=$(BIN)/python MPY=$(MVENV)/bin/python bash scripts/check_minari.sh

# The web viewer in a real browser: `dtdata inspect STORE --serve` in Debian's Chromium under Xvfb, judged on
# screenshots by their share of drawn and coloured pixels (a blank, error or welcome-only page fails). Installs
# chromium and xvfb with apt-get where they are missing.
VCHECK  ?= check-viewer-out

check-viewer: install
	command -v chromium >/dev/null && command -v Xvfb >/dev/null || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium xvfb)
	CHECK=$(VCHECK) DT=$(BIN)/dtdata PY=$(BIN)/python bash scripts/check_viewer.sh

clean:
	rm -rf $(DEMO) $(CHECK) $(MCHECK) $(VCHECK) reproduce-out .pytest_cache
