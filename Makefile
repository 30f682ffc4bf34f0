# Two commands for a fresh machine with only Python 3.11+: `make demo` runs the main job, `make test` the tests.
# Each creates (or refreshes) the virtual environment .venv, installs what FASM needs into it and compiles the
# kernels into their cache (`fasm precompile`).
PYTHON ?= python3
# Bytecode caches on, whatever the environment says (some images set PYTHONDONTWRITEBYTECODE): without them every
# service process and test worker compiles FASM's sources, and pytest rewrites every test module, anew at each start.
unexport PYTHONDONTWRITEBYTECODE
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test venv bench reproduce safety clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[stack,reference,solvers,cluster,test,ros2-test]"
	$(BIN)/fasm precompile
	touch $(STAMP)

venv: $(STAMP)

# The main job: the distributed stack (router, observer, controller, MuJoCo sim, recorder as processes) on the
# paper's fast large obstacle; recording, metrics and figures in out/demo/.
demo: $(STAMP)
	$(BIN)/fasm up exp1-large-fast --out out/demo

# Two phases: the in-process tests on two workers, then the wall_clock ones (real-time processes, rates) alone.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not wall_clock" --durations=25
	$(BIN)/python -m pytest -q -m wall_clock --durations=40

# Speed targets of docs/BENCHMARKS.md.
bench: $(STAMP)
	$(BIN)/fasm bench controller --horizon 1
	$(BIN)/fasm bench controller --horizon 10
	$(BIN)/fasm bench stack --duration-s 60

# Every table of docs/RESULTS.md.
reproduce: $(STAMP)
	$(BIN)/fasm reproduce --out out/paper

# docs/SAFETY.md: the Monte-Carlo sweeps (safety about an hour on 2 cores, slow and reference), the escape oracle on
# the escapable runs where a controller collided (`--collided-in LABEL` reads them from the sweep's runs.csv) and the
# reference benchmark.
safety: $(STAMP)
	$(BIN)/fasm sweep safety
	$(BIN)/fasm sweep slow
	$(BIN)/fasm sweep slow-remedies
	$(BIN)/fasm sweep slow-remedies-n10
	$(BIN)/fasm sweep safety-remedies
	$(BIN)/fasm escape slow --collided-in fasm-N5-P1000 --collided-in fasm-N1-P2000 --no-commands
	$(BIN)/fasm escape slow-remedies --collided-in fasm-N5-P1000-options --collided-in fasm-N1-P2000-options
	$(BIN)/fasm escape slow-remedies --collided-in fasm-N5-P1000-options --collided-in fasm-N1-P2000-options --hold-until-seen
	$(BIN)/fasm sweep reference
	$(BIN)/fasm bench reference

clean:
	rm -rf $(VENV) out .pytest_cache
