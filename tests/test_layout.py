"""The import graph is the README's Layout: the library's layers import only the layers above them, nothing in
rpl_jax imports the drivers (experiments/) or the benchmarks, and in experiments/ no command-line module imports
another (the shared pieces live in modules that are not commands), with no import cycle among its modules."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "rpl_jax"
LAYERS = (  # README, "Layout"
    ("_blas", "kitchen_model", "engine", "kitchen_rules", "env_mjx", "kitchen_c", "gym_env", "brax_env"),
    ("scripted", "scripted_mjx", "play_data", "play_generation", "files"),
    ("networks", "relabel", "ril", "rollout", "c_rollout", "pg", "rrf", "rrf_store", "distill"),
    ("baselines",),
    ("train",),
)
LAYER_OF = {m: i for i, layer in enumerate(LAYERS) for m in layer}


def _imports(path: Path) -> set[str]:
    """Top-level packages / rpl_jax modules a file imports."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            parts = node.module.split(".")
            if parts[0] == "rpl_jax" and len(parts) == 1:
                out |= {f"rpl_jax.{a.name}" for a in node.names}
            else:
                out.add(".".join(parts[:2]) if parts[0] == "rpl_jax" else parts[0])
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                out.add(".".join(parts[:2]) if parts[0] == "rpl_jax" else parts[0])
    return out


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        name = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        if name != "__init__":
            yield name, path


def test_every_library_module_has_a_layer():
    assert {name for name, _ in _modules()} == set(LAYER_OF)


def test_layers_import_only_layers_above():
    upward = []
    for name, path in _modules():
        for dep in _imports(path):
            if dep.startswith("rpl_jax."):
                target = dep.split(".")[1]
                if target in LAYER_OF and LAYER_OF[target] > LAYER_OF[name]:
                    upward.append(f"{path.relative_to(ROOT.parent)} imports rpl_jax.{target}")
    assert not upward, upward


def test_library_imports_no_driver_or_benchmark():
    bad = [f"{path.relative_to(ROOT.parent)}: {dep}" for _, path in _modules() for dep in _imports(path)
           if dep in ("experiments", "benchmarks", "tests")]
    assert not bad, bad


def test_the_import_parser_sees_imports():
    """Guards the checks above against a parser that finds nothing."""
    assert {"rpl_jax.env_mjx", "rpl_jax.kitchen_rules", "gymnasium", "jax"} <= _imports(ROOT / "gym_env.py")
    assert "rpl_jax.pg" in _imports(ROOT / "rrf.py")


EXPERIMENTS = ROOT.parent / "experiments"
# Entry points run as `python -m experiments.X`; video is the render child that experiments.video.save_video starts.
COMMANDS = {"compare", "distill", "evaluate", "goal_policies", "imitation", "make_play_data", "plot_runs", "render_play",
            "rpl", "rpl_all", "transfer"}
CHILD_ENTRIES = {"video"}


def _experiments_imports(path: Path) -> set[str]:
    """The experiments modules a file imports (`from experiments import x`, `from experiments.x import ...`)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "experiments":
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("experiments."):
            out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("experiments.")}
    return out


def _experiments_graph() -> dict[str, set[str]]:
    return {p.stem: _experiments_imports(p) for p in sorted(EXPERIMENTS.glob("*.py")) if p.stem != "__init__"}


def test_the_command_list_is_the_modules_with_a_main():
    mains = {p.stem for p in EXPERIMENTS.glob("*.py") if '__name__ == "__main__"' in p.read_text()}
    assert mains == COMMANDS | CHILD_ENTRIES


def test_no_command_imports_another_command():
    bad = [f"experiments/{m}.py imports experiments.{d}" for m, deps in _experiments_graph().items()
           for d in deps if d in COMMANDS and d != m]
    assert not bad, bad


def test_experiments_have_no_import_cycle():
    graph = _experiments_graph()
    cycles = []

    def visit(node, path):
        for dep in sorted(graph.get(node, ())):
            if dep in path:
                cycles.append(" -> ".join(path[path.index(dep):] + [dep]))
            elif dep in graph:
                visit(dep, path + [dep])

    for start in graph:
        visit(start, [start])
    assert not cycles, sorted(set(cycles))
    assert {"common", "datasets"} <= graph["rpl"]  # the parser sees the drivers' imports


# The library returns pure functions or takes already-jitted callables; the caller (a driver in experiments/ or
# benchmarks/, a test) owns the jit boundary and its caching. The only exceptions are adapter objects that
# third-party code builds and calls as they are, so there is no driver of ours to jit for them:
ALLOWED_JIT = {
    # gymnasium.make_vec builds the vector env; its batch is reset and stepped by one compiled program, shared by
    # every vector env of one configuration (lru_cached there).
    ("gym_env.py", "_programs"):
        "Gymnasium adapter: the vector env is built by gymnasium.make_vec and steps numpy batches itself",
    # Brax calls reset/step eagerly (one world, outside its own jit) as well as inside its jitted programs.
    ("brax_env.py", "KitchenBraxEnv.__init__"):
        "Brax adapter: eager reset/step (outside Brax's jit) run compiled copies, not op by op",
    ("brax_env.py", "KitchenBraxEnv._fixed_start"):
        "Brax adapter: the fixed start state is computed once, when Brax's code constructs the env",
}


def _jit_uses(path: Path) -> list[tuple[str, int]]:
    """(qualified name of the enclosing function or class, line) of every use of jax.jit in a file's code (not its
    docstrings or comments): `jax.jit(...)`, `@jax.jit`, `map(jax.jit, ...)`, `jit` imported from jax (under any
    alias), and jax itself imported under another name."""
    tree = ast.parse(path.read_text())
    jax_names, jit_names = {"jax"}, set()
    uses: list[tuple[str, int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            jax_names |= {a.asname for a in node.names if a.name == "jax" and a.asname}
        elif isinstance(node, ast.ImportFrom) and node.module == "jax":
            jit_names |= {a.asname or a.name for a in node.names if a.name == "jit"}

    def visit(node, scope: tuple[str, ...]):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            for d in getattr(node, "decorator_list", []):
                visit(d, scope)
            inner = scope + (node.name,)
            for child in ast.iter_child_nodes(node):
                if child not in getattr(node, "decorator_list", []):
                    visit(child, inner)
            return
        is_jit = (isinstance(node, ast.Attribute) and node.attr == "jit" and isinstance(node.value, ast.Name)
                  and node.value.id in jax_names)
        is_jit |= isinstance(node, ast.Name) and node.id in jit_names
        is_jit |= isinstance(node, ast.ImportFrom) and node.module == "jax" and any(a.name == "jit"
                                                                                   for a in node.names)
        if is_jit:
            uses.append((".".join(scope) or "<module>", node.lineno))
        for child in ast.iter_child_nodes(node):
            visit(child, scope)

    visit(tree, ())
    return uses


def test_library_does_not_jit():
    """rpl_jax/ never calls jax.jit outside the adapters of ALLOWED_JIT: its functions are pure and the caller
    jits them (once: a driver caches the jitted program per env where the library used to)."""
    found = {(str(path.relative_to(ROOT)), scope, line) for path in sorted(ROOT.rglob("*.py"))
             for scope, line in _jit_uses(path)}
    bad = sorted(f"rpl_jax/{f}:{line} in {scope}" for f, scope, line in found if (f, scope) not in ALLOWED_JIT)
    assert not bad, ("the library jits; return the pure function (or take the jitted callable as an argument) and "
                     f"jit it in the caller: {bad}")
    stale = sorted(set(ALLOWED_JIT) - {(f, scope) for f, scope, _ in found})
    assert not stale, f"ALLOWED_JIT lists places that no longer jit (remove them): {stale}"


def test_the_jit_finder_sees_every_form():
    """Guards the check above against a finder that misses a spelling."""
    import tempfile

    src = ('"""jax.jit(f) in a docstring is fine."""\nimport jax\nimport jax as jx\nfrom jax import jit\n'
           'from jax import jit as J\n# jax.jit(g) in a comment\n\n@jax.jit\ndef a(x):\n    return x\n\n'
           'def b(f):\n    "jax.jit(f)"\n    return jx.jit(f), list(map(jax.jit, [f])), jit(f), J(f)\n\n'
           'class C:\n    def m(self, f):\n        return jax.jit(f)\n')
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "m.py"
        path.write_text(src)
        uses = _jit_uses(path)
    assert sorted(uses) == [("<module>", 4), ("<module>", 5), ("<module>", 8), ("C.m", 18), ("b", 14),
                            ("b", 14), ("b", 14), ("b", 14)], uses
