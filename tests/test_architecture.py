"""The package's shape, checked statically: layers, cycles, private names, module size."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "dvvln"
LAYER = {"env": 0, "llm": 0, "agent": 1, "train": 2, "eval": 2, "world": 2, "cli": 3}
"""env and llm at the bottom, agent above them, train, eval and world above that, cli on top."""
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    modules = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    return modules


def _imports(path: Path, module: str) -> list[tuple[str, list[str], bool]]:
    """(imported module, names, at module level) for every dvvln import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = set(id(node) for node in tree.body)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("dvvln"):
            found.append((node.module, [a.name for a in node.names], id(node) in top))
        elif isinstance(node, ast.ImportFrom) and node.level:
            base = module.rsplit(".", node.level)[0]
            target = f"{base}.{node.module}" if node.module else base
            found.append((target, [a.name for a in node.names], id(node) in top))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("dvvln"):
                    found.append((alias.name, [], id(node) in top))
    return found


def _layer(module: str):
    parts = module.split(".")
    return LAYER.get(parts[1]) if len(parts) > 1 else None


def test_no_import_from_a_layer_above():
    bad = []
    for module, path in _modules().items():
        own = _layer(module)
        for target, _, _ in _imports(path, module):
            other = _layer(target)
            if own is not None and other is not None and other > own:
                bad.append(f"{module} imports {target}")
    assert not bad, "imports from a layer above:\n" + "\n".join(bad)


def test_the_two_bottom_packages_share_only_the_seeds():
    """llm stays independent of the navigation world: of env it imports env.seeds only,
    and env imports nothing of llm."""
    bad = []
    for module, path in _modules().items():
        package = module.split(".")[1] if "." in module else ""
        for target, _, _ in _imports(path, module):
            if (package == "llm" and target.startswith("dvvln.env") and target != "dvvln.env.seeds") or \
                    (package == "env" and target.startswith("dvvln.llm")):
                bad.append(f"{module} imports {target}")
    assert not bad, "env and llm coupled:\n" + "\n".join(bad)


def test_no_private_name_imported_across_modules():
    bad = []
    modules = _modules()
    for module, path in modules.items():
        for target, names, _ in _imports(path, module):
            for name in names:
                if name.startswith("_") and f"{target}.{name}" not in modules:
                    bad.append(f"{module} imports {target}.{name}")
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def test_no_import_cycle_at_module_level():
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        for target, names, top in _imports(path, module):
            if not top:
                continue
            for name in [f"{target}.{n}" for n in names] + [target]:
                if name in modules and name != module:
                    graph[module].add(name)
                    break
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt):] + [nxt]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module)


def test_adapters_and_embedded_loading_have_no_cycle_even_lazily():
    """The loader sits above the embedded model and the adapter methods: neither imports it."""
    modules = _modules()
    for module in ("dvvln.llm.embedded", "dvvln.llm.adapters", "dvvln.llm.normbias", "dvvln.llm.lora", "dvvln.llm.hub"):
        targets = {target for target, _, _ in _imports(modules[module], module)}
        assert "dvvln.llm.loading" not in targets, f"{module} imports dvvln.llm.loading"


def test_no_module_over_the_size_limit():
    sizes = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in _modules().items()}
    assert len(sizes) > 50
    big = {m: n for m, n in sizes.items() if n > MAX_LINES}
    assert not big, f"modules over {MAX_LINES} lines: {big}"
