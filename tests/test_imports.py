"""The import graph of the project's own modules: no cycle, and the layering of ARCHITECTURE.md.

Read from the source with `ast` (every `import` statement, also those inside functions, since a
lazy import that closes a loop is still a loop); the implicit import of a module's parent package
is not an edge.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("qttdm_jax", "envs", "experiments")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def imports(path: Path, known: set[str]) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from pkg import mod` names a module when pkg.mod is one
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known
                     else node.module for a in node.names]
        else:
            continue
        found.update(n for n in names if n in known)
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imports(p, known) - {m} for m, p in mods.items()}


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    """A cycle of `g` as [a, b, ..., a], or None (depth-first search)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(g.get(m, ())):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (c := visit(n)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(g):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_no_module_imports_one_that_imports_it_back():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    g = graph()
    assert len(g) > 30 and g["experiments.train"]  # the walk found the project
    assert find_cycle(g) is None, " -> ".join(find_cycle(g))


def test_layering():
    for m, deps in graph().items():
        top = m.split(".")[0]
        tops = {d.split(".")[0] for d in deps}
        if top == "qttdm_jax":
            assert "experiments" not in tops, (m, deps)
        if top == "envs":
            assert tops <= {"envs"}, (m, deps)
        if m == "qttdm_jax.gpt":
            assert deps <= {"qttdm_jax.checks"}, deps  # the transformer knows no RL
        if m == "qttdm_jax.planner":  # the models reach it only as the `Models` bundle
            assert deps <= {"qttdm_jax.checks", "qttdm_jax.bins", "qttdm_jax.config"}, deps
        if m in ("qttdm_jax.tdm", "qttdm_jax.qt", "qttdm_jax.planner"):
            assert not deps & {"qttdm_jax.update", "qttdm_jax.replay", "qttdm_jax.train",
                               "qttdm_jax.planner" if m != "qttdm_jax.planner" else ""}, (m, deps)


def test_the_library_neither_prints_nor_parses_arguments_nor_writes_files():
    """ARCHITECTURE.md: under qttdm_jax/ and envs/ only checkpoint.py writes files, and nothing
    prints or parses a command line (those belong to experiments/)."""
    banned_calls = {"print", "open", "input", "write_text", "write_bytes", "mkdir", "makedirs"}
    banned_modules = {"argparse", "sys", "logging"}
    seen = []
    for m, path in modules().items():
        if m.split(".")[0] not in ("qttdm_jax", "envs") or m == "qttdm_jax.checkpoint":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                f = node.func
                name = f.id if isinstance(f, ast.Name) else getattr(f, "attr", None)
                if name in banned_calls:
                    seen.append((m, node.lineno, name))
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [
                    node.module or ""]
                seen += [(m, node.lineno, n) for n in names if n.split(".")[0] in banned_modules]
    assert len(modules()) > 30 and not seen, seen
