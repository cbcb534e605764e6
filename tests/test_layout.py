"""The packages' imports point one way (issue 18): core -> chain -> plant_sim beside monitor (neither
imports the other) -> training -> propvent; each import names the package as pyproject.toml installs
it (under the propvent namespace where it maps the folders there); and between the mapped folders the
imports are relative (`from ..core import wire`), so they also name the checkout's paths (the root's
__init__.py)."""
import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLOOR = {"core": 0, "chain": 1, "plant_sim": 2, "monitor": 2, "training": 3, "propvent": 4}
NAMESPACED = "propvent.core" in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]


def _imports(path: Path):
    """(the module's installed name, relative?) of each import of this file."""
    here = path.relative_to(ROOT).parent.parts           # monitor/thruster.py: ("monitor",)
    package = list(here) if here[0] == "propvent" else ["propvent", *here] if NAMESPACED else list(here)
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from ((a.name, False) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module, False
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1]
            yield ".".join(base + ([node.module] if node.module else [])), True


def _package(name: str):
    """(folder, whether named under propvent.) of an import of this project's, else (None, None)."""
    parts = name.split(".")
    if parts[0] == "propvent" and len(parts) > 1 and parts[1] in FLOOR:
        return parts[1], True
    return (parts[0], False) if parts[0] in FLOOR else (None, None)


def test_imports_point_one_way():
    wrong = []
    for pkg in FLOOR:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            for name, rel in _imports(f):
                target, namespaced = _package(name)
                if target is None:
                    continue
                where = f"{f.relative_to(ROOT)} imports {name}"
                if target != "propvent" and namespaced != NAMESPACED:
                    wrong.append(f"{where}: installed as {'propvent.' if NAMESPACED else ''}{target}")
                if NAMESPACED and pkg != "propvent" and target != "propvent" and not rel:
                    wrong.append(f"{where}: import it relatively (from ..{target} import ...)")
                if target != pkg and FLOOR[target] >= FLOOR[pkg]:
                    wrong.append(f"{where}: {target} is not below {pkg}")
    assert not wrong, "\n".join(wrong)
