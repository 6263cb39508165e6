# Two commands do everything on a fresh machine: `make demo` (the main job) and `make test`.
VENV   := .venv
PY     := $(VENV)/bin/python
# OpenMPI refuses to run as root unless told; CI runs as root.
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
MPIEXEC := mpiexec --oversubscribe -n 2

.PHONY: setup demo test test-serial test-mpi bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(PY) scripts/demo.py

test: setup test-serial test-mpi

test-serial:
	$(PY) -m pytest -q tests

# The distributed checks, each rank running the same tests (DOLFINx style).
test-mpi:
	$(MPIEXEC) $(PY) -m pytest -q -p no:cacheprovider -m mpi tests

bench: setup
	$(PY) scripts/bench_assembly.py

clean:
	rm -rf $(VENV) out .pytest_cache
