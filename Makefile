# Two commands do everything on a fresh machine: `make demo` (the main job) and `make test`.
VENV   := .venv
PY     := $(VENV)/bin/python
# OpenMPI refuses to run as root unless told; CI runs as root.
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
MPIEXEC := mpiexec --oversubscribe -n 2

.PHONY: setup demo summary test test-serial test-mpi bench clean

setup:
	@bash scripts/setup.sh

# The main job: the seed's multilevel study of a composite bar with a crack, from its scene file.
demo: setup
	$(VENV)/bin/peri-cg run data/scenes/composite_bar_crack.toml

# Per-operator summary of the default body (nodes, bonds, nonzeros, symmetry, rigid-body residual).
summary: setup
	$(PY) benchmarks/operator_summary.py

test: setup test-serial test-mpi

test-serial:
	$(PY) -m pytest -q --color=no tests

# The distributed checks, each rank running the same tests (DOLFINx style).
test-mpi:
	$(MPIEXEC) $(PY) -m pytest -q --color=no -p no:cacheprovider -m mpi tests

bench: setup
	$(PY) benchmarks/bench_assembly.py
	$(PY) benchmarks/bench_coarsen.py

clean:
	rm -rf $(VENV) out .pytest_cache
