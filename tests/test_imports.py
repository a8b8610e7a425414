"""The import rules: one-way layers, no cycles, the core free of jobs and of the optional extras."""

import ast
from pathlib import Path

import open_liv

from .test_cli import run_python

ROOT = Path(open_liv.__file__).parent


def _imports(path: Path, name: str, *, nested: bool) -> set[str]:
    """The open_liv modules a file imports (module level only, or also inside functions)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text())
    nodes = ast.walk(tree) if nested else tree.body
    edges = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
            target = f"{base}.{node.module}" if node.module else base
            edges |= {target} if node.module else {f"{base}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            edges |= {a.name for a in node.names if a.name.startswith("open_liv")}
    return edges


def _modules() -> dict[str, Path]:
    return {".".join(p.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__"): p
            for p in ROOT.rglob("*.py")}


def test_the_core_imports_neither_the_model_from_data_nor_the_optional_parts():
    result = run_python(
        "import open_liv.data, open_liv.data.sampler, open_liv.tasks\n"
        "assert 'open_liv.model' not in sys.modules and 'open_clip' not in sys.modules, 'data imports the model'\n"
        "import open_liv.training, open_liv.evaluation, open_liv.reward, open_liv.metrics, open_liv.plots\n"
        "import open_liv.runs\n"
        "jobs = ('open_liv.envs', 'open_liv.cli', 'open_liv.quickstart', 'open_liv.scoring', 'open_liv.policy',\n"
        "        'open_liv.planning', 'open_liv.rl')\n"
        "bad = [m for m in sys.modules if m.startswith(jobs)]\n"
        "assert not bad, bad\n")
    assert result.returncode == 0, result.stderr


def test_no_import_cycles_between_modules():
    """Module-level imports of the package form no cycle (imports inside functions hid two before)."""
    graph = {name: _imports(path, name, nested=True) - {name} for name, path in _modules().items()}
    graph = {m: {e for e in es if e in graph} for m, es in graph.items()}

    def cycle_from(start, node, seen):
        for nxt in graph[node]:
            if nxt == start:
                return [node, nxt]
            if nxt not in seen:
                seen.add(nxt)
                found = cycle_from(start, nxt, seen)
                if found:
                    return [node, *found]
        return None

    for module in graph:
        assert cycle_from(module, module, {module}) is None, f"import cycle: {cycle_from(module, module, {module})}"




# Every module of the package sits in one layer and imports only from its own layer or those below
# (not even inside a function): `jobs` (atomic writes, settings records, folder claims, the pool) is a
# leaf; the core (models, data, objectives, training, rewards, their metrics and evaluation, the run
# scaffold) below the simulators (envs), those below the jobs (the commands' folder-writing work), and
# the CLI on top. The package's root (`open_liv`, lazy re-exports) and `__main__` belong to the top.
LAYERS = {
    "leaf": ("open_liv.jobs",),
    "core": ("open_liv.model", "open_liv.weights", "open_liv.backends", "open_liv.cpu", "open_liv.transforms",
             "open_liv.objectives", "open_liv.metrics", "open_liv.reward", "open_liv.tasks", "open_liv.modelspec",
             "open_liv.readoptions", "open_liv.flags", "open_liv.data", "open_liv.training", "open_liv.evaluation",
             "open_liv.runs", "open_liv.plots"),
    "envs": ("open_liv.envs.metaworld", "open_liv.envs.placements", "open_liv.envs.wrappers", "open_liv.envs",
             "open_liv.rl.vector", "open_liv.rl.sb3"),
    "jobs": ("open_liv.scoring", "open_liv.relabelling", "open_liv.relabel_ray", "open_liv.report", "open_liv.policy",
             "open_liv.planning",
             "open_liv.envs.demos", "open_liv.quickstart", "open_liv.rl"),
    "top": ("open_liv.cli", "open_liv.__main__", "open_liv"),
}
ORDER = list(LAYERS)


def _layer(module: str) -> str | None:
    """The layer of `module`: the one naming it or, failing that, its nearest package (longest name)."""
    best = None
    for layer, roots in LAYERS.items():
        for root in roots:
            if (module == root or module.startswith(root + ".")) and (best is None or len(root) > len(best[1])):
                best = (layer, root)
    if best is not None and best[1] == "open_liv" and module != "open_liv":
        return None  # the root names only itself: every other module must be placed
    return best and best[0]


def test_every_module_is_in_a_layer_and_imports_nothing_above_it():
    """Not even inside a function: the core never reaches up into a simulator, a job or the CLI."""
    modules = _modules()
    unplaced = sorted(m for m in modules if _layer(m) is None)
    assert not unplaced, f"modules in no layer of tests/test_imports.py: {unplaced}"
    bad = []
    for name, path in modules.items():
        mine = ORDER.index(_layer(name))
        for imported in _imports(path, name, nested=True):
            if imported in modules or any(m.startswith(imported + ".") for m in modules):
                layer = _layer(imported)
                if layer is not None and ORDER.index(layer) > mine:
                    bad.append(f"{name} ({_layer(name)}) imports {imported} ({layer})")
    assert not bad, "\n".join(bad)
    assert not _imports(modules["open_liv.jobs"], "open_liv.jobs", nested=True)  # the leaf imports nothing of ours


def test_the_layer_rule_catches_an_import_from_above(tmp_path):
    """The rule is not vacuous: a core module that imported a job would be named."""
    path = tmp_path / "evaluation.py"
    path.write_text("def f():\n    from .scoring import save_evaluation\n")
    imported = _imports(path, "open_liv.evaluation", nested=True)
    assert imported == {"open_liv.scoring"}
    assert ORDER.index(_layer("open_liv.scoring")) > ORDER.index(_layer("open_liv.evaluation"))
    assert _layer("open_liv.training.loop") == "core" and _layer("open_liv.envs.demos") == "jobs"
    assert _layer("open_liv.nosuch") is None


def test_training_sits_below_every_job():
    """The import graph: nothing training reaches (transitively, module level or inside functions) is a job."""
    modules = _modules()
    graph = {name: {e for e in _imports(path, name, nested=True) if e in modules} for name, path in modules.items()}
    reached, todo = set(), [m for m in modules if m.startswith("open_liv.training")]
    while todo:
        m = todo.pop()
        for nxt in graph.get(m, ()):
            if nxt not in reached:
                reached.add(nxt)
                todo.append(nxt)
    jobs = sorted(m for m in reached if _layer(m) in ("jobs", "top", "envs"))
    assert not jobs, jobs


def test_no_module_keeps_its_own_atomic_write_or_settings_record():
    """Temp-file-then-rename and the settings comparison live in `jobs` only."""
    for name, path in _modules().items():
        if name == "open_liv.jobs":
            continue
        text = path.read_text()
        assert "os.replace(" not in text and ".replace(path" not in text and "mkstemp(" not in text, name
        assert "other settings ({" not in text, name  # the refusal is worded in one place: jobs.mismatch_message


def test_jobs_reach_a_simulator_only_through_the_suite_interface():
    """No job imports a suite's own module (MetaWorld's or the kitchen's), not even inside a function: demos,
    plan, bc eval, RL and the quickstart go through `envs.suite`, so a suite is one module and one registry line."""
    modules = _modules()
    suites = {"open_liv.envs.metaworld", "open_liv.envs.kitchen", "open_liv.envs.kitchen_expert"}
    bad = [f"{name} imports {imported}" for name, path in modules.items() if _layer(name) in ("jobs", "top")
           for imported in _imports(path, name, nested=True) if imported in suites]
    assert not bad, "\n".join(bad)
