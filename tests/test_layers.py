"""The layering, read from the import graph of every module (lazy imports inside functions included).

core/ is the bottom floor; runtime/ and hlm/ stand on core/ alone; training/, export/ and sil/ may
use the floors below them but never each other; no package is reached from below, and no
package-level cycle exists. Third-party imports are held to each layer's list, so the robot install
never needs a training, simulation or solver stack. Ray is imported by one module of training/, the
executor backend it plugs into core's seam; sil/ reaches Ray through that seam alone.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import sysconfig
import tomllib
from importlib.metadata import entry_points
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("core", "runtime", "hlm", "training", "export", "sil")

MAY_IMPORT = {
    "core": {"core"},
    "runtime": {"core", "runtime"},
    "hlm": {"core", "hlm"},
    "training": {"core", "runtime", "hlm", "training"},
    "export": {"core", "runtime", "export"},
    "sil": {"core", "runtime", "sil"},
}
HEAVY = {"torch", "stable_baselines3", "gymnasium", "pybullet", "pybullet_data", "pybullet_utils", "cvxpy", "ray",
         "matplotlib", "rosbags", "onnx"}
THIRD_PARTY_ALLOWED = {
    # tqdm: imported only by core/progress.py when it draws a bar (the train and sil extras install it).
    "core": {"numpy", "yaml", "tqdm"},
    "hlm": {"numpy", "scipy", "cvxpy"},
}
"""Only these third-party tops; the other layers are held to HEAVY below."""
FORBIDDEN_HEAVY = {
    "runtime": HEAVY - {"rosbags"},  # the flight record may use rosbags
}
RAY_BACKEND = "training/executor_ray.py"
"""The executor seam's Ray backend, the one module that may import Ray (lazily, inside its functions)."""
STDLIB = set(sys.stdlib_module_names)


def _imports(path: Path) -> list[tuple[int, str, bool]]:
    """(line, imported module, at module level) for every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    top_level = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name, id(node) in top_level) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module, id(node) in top_level))
    return found


def _graph() -> dict[str, list[tuple[str, int, str, bool]]]:
    """Module file -> (its package, line, import, top-level) for each import."""
    graph = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            graph[str(path.relative_to(ROOT))] = [(package, *entry) for entry in _imports(path)]
    return graph


def test_every_package_is_scanned() -> None:
    graph = _graph()
    for package in PACKAGES:
        assert any(name.startswith(f"{package}/") for name in graph), f"no modules found in {package}/"


def test_imports_point_down_only() -> None:
    bad = []
    for module, imports in _graph().items():
        for package, line, name, _ in imports:
            parts = name.split(".")
            if parts[0] in PACKAGES:
                bad.append(f"{module}:{line}: import {name} outside the vcrl namespace (write vcrl.{name})")
            elif parts[0] == "vcrl" and len(parts) > 1 and parts[1] in PACKAGES and parts[1] not in MAY_IMPORT[package]:
                bad.append(f"{module}:{line}: {package}/ may not import {name}")
    assert bad == [], "\n".join(bad)


def test_no_cycles_between_packages() -> None:
    edges: dict[str, set[str]] = {p: set() for p in PACKAGES}
    for imports in _graph().values():
        for package, _, name, _ in imports:
            parts = name.split(".")
            if parts[0] == "vcrl" and len(parts) > 1 and parts[1] in PACKAGES and parts[1] != package:
                edges[package].add(parts[1])
    seen: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        if seen.get(node) == 1:
            pytest.fail(f"package cycle: {' -> '.join([*trail, node])}")
        if seen.get(node) == 2:
            return
        seen[node] = 1
        for nxt in sorted(edges[node]):
            visit(nxt, [*trail, node])
        seen[node] = 2

    for package in PACKAGES:
        visit(package, [])


def test_no_import_cycles_between_modules_at_import_time() -> None:
    """Lazy imports inside functions may go both ways within a package; module-level ones may not."""
    graph = _graph()
    module_of = {f"vcrl.{name[:-3].replace('/', '.')}".removesuffix(".__init__"): name for name in graph}
    edges = {
        name: {module_of[i] for _, _, i, top in imports if top and i in module_of and module_of[i] != name}
        for name, imports in graph.items()
    }
    state: dict[str, int] = {}

    def visit(node: str, trail: list[str]) -> None:
        if state.get(node) == 1:
            pytest.fail(f"import cycle: {' -> '.join([*trail, node])}")
        if state.get(node) == 2:
            return
        state[node] = 1
        for nxt in sorted(edges[node]):
            visit(nxt, [*trail, node])
        state[node] = 2

    for name in sorted(graph):
        visit(name, [])


def test_third_party_imports_stay_in_their_layer() -> None:
    bad = []
    for module, imports in _graph().items():
        for package, line, name, _ in imports:
            top = name.split(".")[0]
            if top in STDLIB or top in ("vcrl", "__future__"):
                continue
            allowed = THIRD_PARTY_ALLOWED.get(package)
            if allowed is not None and top not in allowed:
                bad.append(f"{module}:{line}: {package}/ may not import {name} (only {sorted(allowed)})")
            if top in FORBIDDEN_HEAVY.get(package, set()):
                bad.append(f"{module}:{line}: the daemon may not import {name}")
    assert bad == [], "\n".join(bad)


def test_nothing_generic_is_importable_at_the_top_level(tmp_path: Path) -> None:
    """The installed distribution adds `vcrl` only: no top-level `runtime`, `export`, ..."""
    code = (
        "import importlib.util, json\n"
        f"print(json.dumps({{n: importlib.util.find_spec(n) is not None for n in {list(PACKAGES)!r}}}))\n"
        "import vcrl.runtime, vcrl.core\n"
    )
    out = subprocess.run([sys.executable, "-I", "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    importable = [name for name, found in __import__("json").loads(out.stdout).items() if found]
    assert importable == [], f"top-level modules installed: {importable} (site-packages {sysconfig.get_path('purelib')})"


def test_ray_is_imported_by_its_executor_backend_alone_and_only_lazily() -> None:
    bad = []
    for module, imports in _graph().items():
        for _, line, name, top_level in imports:
            if name.split(".")[0] != "ray":
                continue
            if module != RAY_BACKEND:
                bad.append(f"{module}:{line}: import {name} (only {RAY_BACKEND} may import ray)")
            elif top_level:
                bad.append(f"{module}:{line}: import {name} at module level (import it where it is used)")
    assert bad == [], "\n".join(bad)


def test_core_never_imports_ray() -> None:
    """Not even lazily: the seam loads a backend by its kind, from the package that registers it."""
    bad = [f"{module}:{line}: import {name}" for module, imports in _graph().items() if module.startswith("core/")
           for _, line, name, _ in imports if name.split(".")[0] == "ray"]
    assert bad == [], "\n".join(bad)


def _file_of(target: str) -> str:
    """The module file of an entry point's `module:attribute`."""
    module = target.partition(":")[0]
    assert module.startswith("vcrl."), target
    return module.removeprefix("vcrl.").replace(".", "/") + ".py"


def test_the_ray_backend_is_plugged_into_the_seam_by_its_package() -> None:
    """pyproject.toml registers training/'s backend as the kind `ray`, and the installed metadata agrees."""
    from vcrl.core.executor import BACKEND_GROUP

    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    declared = pyproject["project"]["entry-points"][BACKEND_GROUP]
    assert {kind: _file_of(target) for kind, target in declared.items()} == {"ray": RAY_BACKEND}
    installed = {ep.name: ep.value for ep in entry_points(group=BACKEND_GROUP)}
    assert installed == declared, "the installed entry points are stale: pip install -e . again"


def _executor_kinds_asked(path: Path) -> set[str]:
    """The kinds a module names literally in its `make_executor(KIND, ...)` calls."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return {
        node.args[0].value for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "make_executor"
        and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
    }


def test_sil_reaches_ray_only_through_the_executor_seam() -> None:
    """Everything sil/ imports, even lazily, stays clear of training/ and Ray; it asks core's seam for `ray`."""
    reached = _closure([name for name in _graph() if name.startswith("sil/")])
    assert "sil/harness.py" in reached and "core/executor.py" in reached  # the walk does follow imports
    assert not any(name.startswith("training/") for name in reached), sorted(reached)
    asked = {name: _executor_kinds_asked(ROOT / name) for name in reached if name.startswith("sil/")}
    assert {name for name, kinds in asked.items() if "ray" in kinds} == {"sil/sil_cli.py"}


def _targets(path: Path) -> set[str]:
    """The modules a file's imports may load: `from a.b import c` may be the module a.b.c."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def _closure(start: list[str]) -> set[str]:
    """Every vcrl module file reachable from `start` through imports, lazy ones included."""
    files = {str(path.relative_to(ROOT)) for package in PACKAGES for path in (ROOT / package).rglob("*.py")}
    module_of = {f"vcrl.{name[:-3].replace('/', '.')}".removesuffix(".__init__"): name for name in files}
    seen: set[str] = set()
    todo = list(start)
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo += [module_of[t] for t in _targets(ROOT / name) if t in module_of]
    return seen


def test_the_daemon_never_reaches_the_executor_seam() -> None:
    """Nothing the daemon imports (runtime/ and what it pulls from core/), even lazily, leads to the executor or Ray."""
    reached = _closure([name for name in _graph() if name.startswith("runtime/")])
    assert "runtime/daemon.py" in reached and "core/errors.py" in reached  # the walk does follow imports
    assert not {"core/executor.py", RAY_BACKEND} & reached, sorted(reached)
