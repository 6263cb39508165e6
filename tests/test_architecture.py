"""The layers of docs/architecture.md: each package imports only the packages below it, no module
imports a script, no import cycle between modules, and no module is over 400 lines."""
from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "peri_cg"
# What each layer may import (besides itself): the table of docs/architecture.md.
# "top" is peri_cg/__init__.py, the face of the model layer (and __version__); "main" is __main__.py.
BELOW_SOLVERS = {"coarsening", "model", "linalg", "errors", "top"}
ALLOWED = {
    "errors": set(),
    "linalg": {"errors"},
    "model": {"linalg", "errors"},
    "top": {"model", "errors"},
    "coarsening": {"model", "linalg", "errors", "top"},
    "solvers": BELOW_SOLVERS,
    "files": BELOW_SOLVERS,
    "dynamics": BELOW_SOLVERS | {"solvers"},
    "damage": BELOW_SOLVERS | {"solvers"},
    "examples": BELOW_SOLVERS | {"solvers", "dynamics"},
    "studies": BELOW_SOLVERS | {"solvers", "examples"},
    "app": BELOW_SOLVERS | {"solvers", "examples", "studies", "dynamics", "damage", "files"},
    "main": {"app"},
}


LAYERS = {path.stem if path.is_file() else path.name for path in ROOT.iterdir()} - {"__init__", "__main__"}


def modules():
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        yield ".".join(("peri_cg",) + parts).removesuffix(".__init__"), path


KNOWN = set()


def layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) > 1 and parts[1] == "__main__":
        return "main"
    if len(parts) == 1 or parts[1] not in LAYERS:
        return "top"
    return parts[1]


def imports(path: pathlib.Path, module: str) -> set[str]:
    found = set()
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            submodules = {f"{base}.{alias.name}" for alias in node.names} & KNOWN
            found |= submodules or {base}  # `from package import module` depends on the module alone
    return {name for name in found if name.startswith(("peri_cg", "scripts", "benchmarks"))}


KNOWN.update(name for name, _ in modules())


def test_layers_import_only_downwards():
    wrong = []
    for module, path in modules():
        here = layer(module)
        for target in imports(path, module):
            assert not target.startswith(("scripts", "benchmarks")), f"{module} imports {target}"
            there = layer(target)
            if there != here and there not in ALLOWED[here]:
                wrong.append(f"{module} ({here}) imports {target} ({there})")
    assert not wrong, "\n".join(wrong)


def test_no_import_cycles_between_modules():
    known = dict(modules())
    graph = {m: {t for t in imports(p, m) if t in known and t != m} for m, p in known.items()}
    state: dict[str, int] = {}

    def visit(m, trail):
        state[m] = 1
        for t in graph[m]:
            if state.get(t) == 1:
                pytest.fail("import cycle: " + " -> ".join(trail + [m, t]))
            if t not in state:
                visit(t, trail + [m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])


def test_no_module_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for _, p in modules() if (n := len(p.read_text().splitlines())) > 400}
    assert not long, long


def type_tests(path: pathlib.Path) -> list[str]:
    """The places in a module that ask which storage a matrix has: sp.issparse(...), isinstance
    against a level-operator class, or a comparison with an operator's `kind`."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            classes = ast.unparse(node.args[1]) if name == "isinstance" and len(node.args) == 2 else ""
            if name == "issparse" or "Operator" in classes:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
        elif isinstance(node, ast.Compare) and isinstance(node.left, ast.Attribute) and node.left.attr == "kind":
            found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
    return found


def test_only_linalg_asks_which_storage_an_operator_has():
    """docs/architecture.md: nothing outside linalg/ asks whether a matrix is sparse, dense or
    distributed; each backend of the operator interface (linalg/operator_base.py) answers."""
    found = [hit for module, path in modules() if layer(module) != "linalg" for hit in type_tests(path)]
    assert not found, "\n".join(found)


def test_the_galerkin_product_is_formed_in_linalg_only():
    """P^T K P of a level (the transposed product of a prolongation with K P) is the operator
    interface's `galerkin`; no module outside linalg/ forms it from PETSc's products."""
    names = ("ptap", "PtAP", "transposeMatMult", "matMult")
    found = [f"{path.relative_to(ROOT)}:{node.lineno}" for module, path in modules() if layer(module) != "linalg"
             for node in ast.walk(ast.parse(path.read_text()))
             if isinstance(node, ast.Attribute) and node.attr in names]
    assert not found, found
