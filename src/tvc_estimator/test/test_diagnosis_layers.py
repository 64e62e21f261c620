"""The diagnosis package's imports run one way: no cycle among its modules, and no
function-local import but matplotlib's (optional, inside the plotting functions)."""
import ast
from pathlib import Path

import tvc_estimator.diagnosis as diagnosis

ROOT = Path(diagnosis.__file__).parent
PACKAGE = "tvc_estimator.diagnosis"


def _modules():
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        out[".".join([PACKAGE] + parts)] = path
    return out


def _module_imports(tree, modules):
    """The package's modules ``tree`` imports, at module level or inside a function."""
    deps = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(PACKAGE):
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                deps.add(full if full in modules else node.module)
        elif isinstance(node, ast.Import):
            deps.update(a.name for a in node.names if a.name.startswith(PACKAGE))
    return deps


def test_no_import_cycle():
    modules = _modules()
    graph = {name: _module_imports(ast.parse(path.read_text()), modules) - {name}
             for name, path in modules.items()}
    state = {}

    def visit(name, stack):
        state[name] = "open"
        for dep in sorted(graph.get(name, ())):
            assert state.get(dep) != "open", " -> ".join(stack + [dep])
            if dep not in state:
                visit(dep, stack + [dep])
        state[name] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


def test_no_function_local_imports_but_matplotlib():
    found = []
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for sub in ast.walk(node):
                if isinstance(sub, ast.Import):
                    names = [a.name for a in sub.names]
                elif isinstance(sub, ast.ImportFrom):
                    names = [sub.module or ""]
                else:
                    continue
                if not all(n == "matplotlib" or n.startswith("matplotlib.") for n in names):
                    found.append(f"{path.name}:{sub.lineno} {ast.unparse(sub)}")
    assert not found, found
