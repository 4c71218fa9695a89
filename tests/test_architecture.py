"""Layering: no import cycles between toolkit modules, vapdata never imports vapmodel or torch.

Imports are read with ``ast`` from every module of both packages, at any level (inside
functions too), relative imports resolved. ``from pkg import name`` counts as an import
of ``pkg.name`` when that is a module, else of ``pkg``. Importing a submodule runs its
parent package's ``__init__`` too; that implicit edge is not counted (every submodule
would otherwise form a cycle with its package).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("vapdata", "vapmodel")


def module_files() -> dict[str, Path]:
    """Dotted module name → file, for every module of the toolkit's packages."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def imported_names(module: str, path: Path) -> set[str]:
    """Absolute dotted names a module imports (``from a import b`` gives ``a`` and ``a.b``)."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = resolve_relative(package, node.module, node.level)
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def resolve_relative(package: str, module: str | None, level: int) -> str:
    """The absolute name of ``from <level dots><module> import ...`` inside ``package``."""
    if level == 0:
        return module or ""
    parts = package.split(".")
    base = parts[: len(parts) - (level - 1)]
    return ".".join([*base, module] if module else base)


def import_graph() -> dict[str, set[str]]:
    """Module → the toolkit modules it imports (the longest known prefix of each name)."""
    files = module_files()
    graph = {}
    for module, path in files.items():
        targets = set()
        for name in imported_names(module, path):
            target = longest_known_prefix(name, files)
            if target and target != module:
                targets.add(target)
        graph[module] = targets
    return graph


def longest_known_prefix(name: str, known: dict[str, Path]) -> str | None:
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in known:
            return candidate
    return None


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return cycles


def describe_cycle(component: list[str], graph: dict[str, set[str]]) -> str:
    """The edges inside one cycle, e.g. ``a -> b, b -> a``."""
    members = set(component)
    edges = [f"{m} -> {t}" for m in component for t in sorted(graph[m] & members)]
    return ", ".join(edges)


def test_the_graph_sees_function_level_and_relative_imports(tmp_path: Path) -> None:
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("def f():\n    from . import b\n    from .b import g\n")
    assert imported_names("pkg.a", package / "a.py") == {"pkg", "pkg.b", "pkg.b.g"}
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles_between_toolkit_modules() -> None:
    graph = import_graph()
    cycles = find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(describe_cycle(c, graph) for c in cycles)


def test_vapdata_never_imports_vapmodel() -> None:
    graph = import_graph()
    wrong = sorted(f"{m} -> {t}" for m, targets in graph.items() if m.startswith("vapdata")
                   for t in targets if t.startswith("vapmodel"))  # fmt: skip
    assert not wrong, "vapdata imports vapmodel: " + ", ".join(wrong)


def test_dataset_tools_do_not_load_torch() -> None:
    """Importing every vapdata module (commands included) leaves torch unloaded."""
    modules = sorted(m for m in module_files() if m.startswith("vapdata"))
    script = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print(sorted(m for m in ('torch', 'lightning', 'vapmodel') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]", f"vapdata modules load {result.stdout.strip()}"


MODEL_STACK = ("torch", "lightning", "transformers", "peft", "torchmetrics", "safetensors", "onnx",
               "onnxruntime", "websockets", "webdataset", "pyarrow", "vapmodel")  # fmt: skip


def test_vapdata_program_runs_without_the_model_stack(tmp_path: Path) -> None:
    """The `vapdata` entry point works where only the data side is installed (`pip install -e .`):
    every command's --help and a build's --print-config run with the model stack unimportable."""
    from vapdata.cli import COMMANDS

    script = (
        "import importlib.abc, sys\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.split('.')[0] in {MODEL_STACK!r}:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r} (blocked)')\n"
        "sys.meta_path.insert(0, Block())\n"
        "from vapdata.cli import main\n"
        "for command in sys.argv[2:]:\n"
        "    try:\n"
        "        main([command, '--help'])\n"
        "    except SystemExit as stop:\n"
        "        assert stop.code == 0, (command, stop.code)\n"
        "sys.exit(main(['build', 'noxi', '--root', sys.argv[1], '--print-config']))\n"
    )
    names = [command.name for command in COMMANDS]
    result = subprocess.run([sys.executable, "-c", script, str(tmp_path), *names], cwd=REPO,
                            capture_output=True, text=True)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert "chunk_s: 60.0" in result.stdout


def test_data_side_install_leaves_out_the_model_stack() -> None:
    """pyproject: the runtime dependencies are vapdata's; the model stack is the `model` extra,
    which `dev` (the tests' install) includes."""
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = {dep.split(">")[0].split("=")[0].split("<")[0].strip().lower() for dep in project["dependencies"]}
    assert not names & set(MODEL_STACK), f"model stack in the data-side install: {names & set(MODEL_STACK)}"
    extras = project["optional-dependencies"]
    assert any(dep.startswith("torch") for dep in extras["model"])
    assert "mmvap[model]" in extras["dev"]


def test_every_error_class_belongs_to_the_family() -> None:
    """Each error class the toolkit defines derives from vapdata.errors.VapError, so that both
    programs report it as one line with its kind's exit code (2, 3 or 1). Read from the
    source (class names and their bases' names), so nothing heavy is imported."""
    bases: dict[str, set[str]] = {}
    for path in [*module_files().values(), *sorted((REPO / "tools").glob("*.py"))]:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef) and node.name.endswith("Error"):
                names = {ast.unparse(base).rpartition(".")[2] for base in node.bases}
                bases[node.name] = bases.get(node.name, set()) | names
    family = {"VapError"}
    while grown := {name for name, parents in bases.items() if parents & family} - family:
        family |= grown
    assert not set(bases) - family, f"not derived from vapdata.errors.VapError: {sorted(set(bases) - family)}"
