"""The layout the design card asks for: folders that stack as their imports do, and no
module so long that it mixes concerns."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ["racetrack_jax", "agents", "dsmc", "experiments"]  # each may import only those before it


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_every_import_arrow_between_folders_points_down():
    wrong = []
    for rank, folder in enumerate(FOLDERS):
        for path in sorted((ROOT / folder).rglob("*.py")):
            above = _imports(path) & set(FOLDERS[rank + 1 :])
            wrong += [f"{path.relative_to(ROOT)} imports {name}" for name in sorted(above)]
    assert not wrong, wrong


def test_the_sweep_imports_nothing_of_experiments_above_it():
    """Inside ``experiments`` the sweep package sits below the tools that read its folders
    (report, figures, verdicts, watch, ...): it imports only itself and ``evaluate`` (its
    final evaluation); its entry point ``__main__`` joins it with the report."""
    wrong = []
    for path in sorted((ROOT / "experiments" / "sweep").rglob("*.py")):
        if path.name == "__main__.py":
            continue
        for name in sorted(_dotted_imports(path)):
            inside = name.startswith("experiments.sweep") or name == "experiments.evaluate"
            if name.startswith("experiments") and not inside:
                wrong.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not wrong, wrong


def _dotted_imports(path: Path) -> set[str]:
    """Every module ``path`` imports, by its full name (``from experiments import sweep`` is
    ``experiments.sweep``), in function bodies too."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= (
                {node.module}
                if node.module != "experiments"
                else {f"experiments.{a.name}" for a in node.names}
            )
    return names


def test_no_module_is_much_over_400_lines():
    long = []
    for folder in FOLDERS:
        for path in (ROOT / folder).rglob("*.py"):
            n = len(path.read_text().splitlines())
            if n > 450:
                long.append(f"{path.relative_to(ROOT)}: {n} lines")
    assert not long, long


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _top_level_imports(path: Path, modules: set[str]) -> set[str]:
    """The project modules a module imports at its top level (not in function bodies;
    ``if TYPE_CHECKING:`` blocks included); ``from a import b`` names the module ``a.b``
    where that is one, else ``a``."""
    found = set()

    def visit(statements):
        for node in statements:
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names if alias.name in modules)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for alias in node.names:
                    inner = f"{node.module}.{alias.name}"
                    found.add(inner if inner in modules else node.module)
            elif isinstance(node, ast.If):  # TYPE_CHECKING blocks too: a circle of types is one
                visit(node.body + node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body + node.orelse + node.finalbody)

    visit(ast.parse(path.read_text()).body)
    return found & modules


def test_no_module_imports_itself_round_a_circle():
    paths = {_module_name(p): p for folder in FOLDERS for p in (ROOT / folder).rglob("*.py")}
    graph = {name: _top_level_imports(path, set(paths)) - {name} for name, path in paths.items()}
    circles, done = [], set()

    def walk(name, trail):
        if name in trail:
            circles.append(" -> ".join(trail[trail.index(name) :] + [name]))
            return
        if name in done:
            return
        for nxt in sorted(graph[name]):
            walk(nxt, trail + [name])
        done.add(name)

    for name in sorted(graph):
        walk(name, [])
    assert not circles, circles
