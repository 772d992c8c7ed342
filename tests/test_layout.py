"""The import graph is the README's Layout: the library's layers import only the layers above them, nothing in
rpl_jax imports the drivers (experiments/) or the benchmarks, and in experiments/ no command-line module imports
another (the shared pieces live in modules that are not commands), with no import cycle among its modules."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "rpl_jax"
LAYERS = (  # README, "Layout"
    ("_blas", "goals", "kitchen_model", "engine", "kitchen_rules", "env_mjx", "kitchen_c", "gym_env", "brax_env"),
    ("scripted", "scripted_mjx", "play_data", "play_generation", "files"),
    ("networks", "relabel", "ril", "rollout", "c_rollout", "npg", "value", "pg", "rrf", "multigoal", "distill"),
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
    assert {"rpl_jax.env_mjx", "rpl_jax.goals", "gymnasium", "jax"} <= _imports(ROOT / "gym_env.py")
    assert "rpl_jax.pg" in _imports(ROOT / "rrf.py")


EXPERIMENTS = ROOT.parent / "experiments"
# Entry points run as `python -m experiments.X`; video is the render child that experiments.video.save_video starts.
COMMANDS = {"compare", "evaluate", "imitation", "make_play_data", "plot_runs", "render_play", "rpl", "rpl_all"}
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
