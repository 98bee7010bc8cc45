"""The import graph of src/robodual follows docs/architecture.md: no cycles, no package importing
one above it, and the client package importing nothing of robodual."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "robodual"

#: package -> the robodual packages it may import (docs/architecture.md); "(root)" = records, atomic, paths
ALLOWED = {
    "(root)": set(),
    "common": set(),
    "data": {"(root)"},
    "envs": {"(root)", "data"},
    "specialist": {"(root)"},
    "generalist": {"(root)", "common", "specialist"},
    "policies": {"(root)", "common", "data", "specialist", "generalist", "runtime"},
    "runtime": {"(root)"},
    "training": {"(root)", "common", "data", "specialist", "generalist", "policies"},
    "evaluation": {"(root)", "common", "data", "envs", "specialist", "generalist", "policies", "runtime"},
    "server": {"(root)", "policies", "runtime", "client"},
    "experiment": {"(root)", "common", "data", "envs", "specialist", "generalist", "policies", "runtime", "training",
                   "evaluation"},
}


def _module(f: Path) -> str:
    parts = list(f.relative_to(SRC.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(f: Path, mod: str | None = None) -> set[str]:
    mod, out = mod or _module(f), set()
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".")
                base = base[: len(base) - node.level + (1 if f.name == "__init__.py" else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
                out.add(target)
                out.update(f"{target}.{a.name}" for a in node.names)
            elif node.module:
                out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {t for t in out if t.split(".")[0] in ("robodual", "robodual_client")}


def _package(mod: str) -> str:
    if mod.startswith("robodual_client"):
        return "client"
    parts = mod.split(".")
    if len(parts) == 2 and (SRC / f"{parts[1]}.py").is_file():
        return "(root)" if parts[1] in ("records", "atomic", "paths", "__init__") else parts[1]
    return parts[1] if len(parts) > 1 else "(root)"


def _graph() -> dict[str, set[str]]:
    files = {_module(f): f for f in SRC.rglob("*.py")}
    return {m: {t for t in _imports(f) if t in files} | {t for t in _imports(f) if t.startswith("robodual_client")}
            for m, f in files.items()}


def test_no_package_imports_one_above_it():
    bad = []
    for mod, targets in _graph().items():
        src = _package(mod)
        if src not in ALLOWED:
            continue  # cli/ and quickstart.py may import everything
        for t in targets:
            dst = _package(t)
            if dst != src and dst not in ALLOWED[src]:
                bad.append(f"{mod} -> {t}")
    assert not bad, "imports against docs/architecture.md:\n" + "\n".join(sorted(bad))


def test_there_is_no_import_cycle():
    g = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in sorted(g.get(m, ())):
            if t not in g:
                continue
            if state.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in state and (cycle := visit(t)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(g):
        if m not in state and (cycle := visit(m)):
            raise AssertionError("import cycle: " + " -> ".join(cycle))


def test_the_client_package_imports_nothing_of_robodual():
    client = ROOT / "packages" / "robodual-client"
    files = list(client.rglob("*.py"))
    assert files
    for f in files:
        assert not {t for t in _imports(f, "robodual_client.x") if t.split(".")[0] == "robodual"}, f


def test_no_source_file_is_over_600_lines():
    long = {str(f.relative_to(ROOT)): n for f in SRC.rglob("*.py") if (n := len(f.read_text().splitlines())) > 600}
    assert not long, long
