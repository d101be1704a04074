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


def test_no_module_is_much_over_400_lines():
    long = []
    for folder in FOLDERS:
        for path in (ROOT / folder).rglob("*.py"):
            n = len(path.read_text().splitlines())
            if n > 450:
                long.append(f"{path.relative_to(ROOT)}: {n} lines")
    assert not long, long
