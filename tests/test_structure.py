"""The package's shape: imports point down only and never circle, and the pieces a deploy loop or an
evaluation needs load without the simulator or the environment class."""

import ast
import os
import subprocess
import sys

import mujica

ROOT = os.path.dirname(mujica.__file__)


def _module_name(path: str) -> str:
    rel = os.path.relpath(path, os.path.dirname(ROOT))[:-3].replace(os.sep, ".")
    return rel.removesuffix(".__init__")


def _modules() -> dict[str, str]:
    found = {}
    for folder, _, files in os.walk(ROOT):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                found[_module_name(path)] = path
    return found


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def runtime_imports(path: str, modules: dict[str, str]) -> set[str]:
    """mujica modules a file imports when it runs (module level or inside functions), imports under
    `if TYPE_CHECKING:` aside; `from pkg import name` counts as pkg.name when that is a module."""
    tree = ast.parse(open(path).read())
    skipped = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and _is_type_checking(node)
               for n in ast.walk(node)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "mujica"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "mujica":
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                out.add(sub if sub in modules else node.module)
    return {m for m in out if m in modules}


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: runtime_imports(path, modules) - {name} for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_runtime_import_graph_has_no_circles():
    assert find_cycle(import_graph()) is None, " -> ".join(find_cycle(import_graph()))


def test_the_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}
    assert find_cycle(graph) == ["a", "b", "c", "a"]


def test_imports_point_down_only():
    graph = import_graph()
    rules = {"mujica.sim": ("mujica.env", "mujica.learn", "mujica.train", "mujica.bench", "mujica.cli", "mujica.presets"),
             "mujica.env": ("mujica.learn", "mujica.train", "mujica.bench", "mujica.cli", "mujica.presets"),
             "mujica.learn": ("mujica.train", "mujica.bench", "mujica.cli", "mujica.presets")}
    bad = [(m, dep) for m, deps in graph.items() for layer, banned in rules.items()
           if m == layer or m.startswith(layer + ".") for dep in deps if dep.startswith(banned)]
    assert not bad, bad


def test_observations_and_policies_load_without_simulator_or_environment():
    code = ("import sys; import mujica.env.observations, mujica.learn.policy, mujica.presets; "
            "bad = [m for m in sys.modules if m.startswith(('mujica.sim', 'mujica.env.env', 'mujoco'))]; "
            "print(bad); sys.exit(1 if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
