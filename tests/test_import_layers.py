"""No module imports a package above its own in the layer order (read from the source, so an
import inside a function counts as much as one at the top of a module)."""

import ast
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "diffpour"

# Lowest first; a package may import its own layer and any below it. The last layer's packages
# may import each other.
LAYERS = (
    ("common",),
    ("model",),
    ("sim",),
    ("force",),
    ("safety",),
    ("dataset",),
    ("policy",),
    ("env_runner", "real_world", "analysis", "workspace"),
)
LAYER_OF = {package: rank for rank, packages in enumerate(LAYERS) for package in packages}


def package_of(path: Path) -> str | None:
    """The subpackage of diffpour/ a file belongs to (None for diffpour/__init__.py)."""
    parts = path.relative_to(PACKAGE_DIR).parts
    return parts[0] if len(parts) > 1 else None


def is_import_module_call(node: ast.AST) -> bool:
    """``importlib.import_module("diffpour...")`` with the name written out."""
    return (isinstance(node, ast.Call) and node.args
            and isinstance(node.func, ast.Attribute | ast.Name)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str))


def imported_packages(source: str, module: str, is_package: bool = False):
    """Yield ``(line, package)`` for every ``diffpour.<package>`` the source of ``module``
    (dotted name) imports."""
    module_parts = module.split(".")
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                # A relative import: resolve it against the module's own package.
                keep = len(module_parts) - node.level + int(is_package)
                base = ".".join(module_parts[:keep])
                target = f"{base}.{node.module}" if node.module else base
            else:
                target = node.module or ""
            # "from diffpour import sim" imports the package named after it.
            names = ([f"{target}.{alias.name}" for alias in node.names]
                     if target == "diffpour" else [target])
        elif is_import_module_call(node):
            names = [node.args[0].value]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "diffpour" and len(parts) > 1:
                yield node.lineno, parts[1]


def upward_imports(path: Path) -> list[str]:
    """One line per import in ``path`` of a package above the file's own."""
    own = package_of(path)
    if own is None:
        return []
    relative = path.relative_to(PACKAGE_DIR.parent)
    module = ".".join(relative.with_suffix("").parts)
    return [
        f"{relative}:{line}: {own} imports {target}, a layer above it"
        for line, target in imported_packages(path.read_text(), module,
                                              path.name == "__init__.py")
        if target in LAYER_OF and LAYER_OF[target] > LAYER_OF[own]
    ]


def modules() -> list[Path]:
    return sorted(PACKAGE_DIR.rglob("*.py"))


def test_every_package_has_a_layer():
    packages = {package_of(path) for path in modules()} - {None}
    assert packages <= LAYER_OF.keys(), f"packages without a layer: {packages - LAYER_OF.keys()}"


def test_every_import_form_is_seen():
    source = """
import diffpour.sim.scene
from diffpour.force.gravity import default_model
from diffpour import policy

def lazy():
    from diffpour.workspace import config_util

from ..dataset import synthetic
from . import schema
collect = importlib.import_module("diffpour.env_runner.offline_eval")
"""
    found = sorted(imported_packages(source, "diffpour.common.example"))
    assert found == [(2, "sim"), (3, "force"), (4, "policy"), (7, "workspace"), (9, "dataset"),
                     (10, "common"), (11, "env_runner")]


def test_no_import_runs_up_the_layers():
    upward = [line for path in modules() for line in upward_imports(path)]
    assert not upward, "imports up the layer order:\n" + "\n".join(upward)
