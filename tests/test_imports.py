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
        "bad = [m for m in sys.modules if m.startswith(('open_liv.envs', 'open_liv.cli', 'open_liv.quickstart'))]\n"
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




# The core: models, weights, data, objectives, training, rewards and their metrics. The jobs: the
# commands' folder-writing work built on top of it.
CORE = ("open_liv.model", "open_liv.weights", "open_liv.backends", "open_liv.cpu", "open_liv.transforms",
        "open_liv.objectives", "open_liv.metrics", "open_liv.reward", "open_liv.tasks", "open_liv.modelspec",
        "open_liv.readoptions", "open_liv.data", "open_liv.training", "open_liv.jobs")
JOBS = ("open_liv.quickstart", "open_liv.planning", "open_liv.relabelling", "open_liv.report", "open_liv.policy",
        "open_liv.envs.demos", "open_liv.cli")


def test_the_core_imports_no_job_and_the_jobs_layer_imports_nothing_of_the_package():
    """Not even inside a function: the core never reaches up into a job, and `jobs` (atomic writes,
    settings records, the pool) is a leaf every layer may use."""
    within = lambda name, roots: any(name == r or name.startswith(r + ".") for r in roots)  # noqa: E731
    for name, path in _modules().items():
        imported = _imports(path, name, nested=True)
        if within(name, CORE):
            assert not [m for m in imported if within(m, JOBS)], (name, imported)
        if name == "open_liv.jobs":
            assert not imported, imported


def test_no_module_keeps_its_own_atomic_write_or_settings_record():
    """Temp-file-then-rename and the settings comparison live in `jobs` only."""
    for name, path in _modules().items():
        if name == "open_liv.jobs":
            continue
        text = path.read_text()
        assert "os.replace(" not in text and ".replace(path" not in text and "mkstemp(" not in text, name
        assert "other settings ({" not in text, name  # the refusal is worded in one place: jobs.mismatch_message
