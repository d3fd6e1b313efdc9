"""The core's import direction (README, repository layout): geometry at the bottom, the CLI on
top, and no rclpy anywhere, so every layer can be tested and reused without ROS."""

import ast
from pathlib import Path

import recon_core

PACKAGE = Path(recon_core.__file__).parent

# Each layer may import itself, the shared leaves and the layers listed for it.
LEAVES = {"errors", "metrics", "machine", "data", "bags", "atomic_files"}
ALLOWED = {
    "geometry": set(),
    "photogrammetry": {"geometry"},
    "prediction": {"geometry"},
    "planning": {"geometry", "prediction"},
    "flight": {"geometry", "prediction", "planning"},
    "sim": {"geometry", "photogrammetry", "prediction", "planning", "flight"},
    "learning": {"geometry", "prediction", "sim"},
}


def imported_modules(path: Path, root: Path = PACKAGE) -> set[str]:
    """Absolute names of what the file at ``path`` (inside the package at ``root``) imports:
    relative imports resolved, and ``from recon_core import planning`` as recon_core.planning."""
    package = ["recon_core", *path.parent.relative_to(root).parts]
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)  # may be modules
    return names


def test_relative_and_package_imports_are_resolved(tmp_path):
    (tmp_path / "geometry").mkdir()
    source = tmp_path / "geometry" / "example.py"
    source.write_text("from ..planning import tour\nfrom recon_core import flight\n"
                      "from . import camera\nimport numpy\n")
    names = imported_modules(source, root=tmp_path)
    assert {"recon_core.planning", "recon_core.flight", "recon_core.geometry.camera", "numpy"} <= names


def test_no_module_of_the_core_imports_rclpy():
    offenders = [str(path.relative_to(PACKAGE)) for path in PACKAGE.rglob("*.py")
                 if any(name.split(".")[0] == "rclpy" for name in imported_modules(path))]
    assert offenders == []


def test_layers_import_only_downwards():
    violations = []
    for layer, allowed in ALLOWED.items():
        for path in (PACKAGE / layer).rglob("*.py"):
            for name in imported_modules(path):
                parts = name.split(".")
                if parts[0] != "recon_core" or len(parts) < 2:
                    continue
                target = parts[1]
                if target not in allowed | LEAVES | {layer}:
                    violations.append(f"{path.relative_to(PACKAGE)} imports {name}")
    assert violations == []
