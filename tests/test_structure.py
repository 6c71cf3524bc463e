"""The package's layout, measured from its own imports (the README's Layout section says the same in words)."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "mvstta"

#: Each unit (a top-level module or folder of the package) may import units of lower layers only, besides its
#: own modules. Listed from the bottom up.
LAYERS = [
    {"runtime"},
    {"_checks", "_nested", "_progress", "_checkpoint", "config", "onednn_conv3d"},
    {"geometry"},
    {"data", "metrics"},
    {"fusion", "colmap"},
    {"losses"},
    {"adapters"},
    {"adaptation", "models"},
    {"tta", "meta"},
    {"cli"},
    {"__main__"},  # python -m mvstta: the command line
]
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}
MAX_LINES = 400


def _modules() -> dict[str, Path]:
    return {".".join(p.relative_to(SRC.parent).with_suffix("").parts).removesuffix(".__init__"): p
            for p in sorted(SRC.rglob("*.py"))}


def _imports(name: str, path: Path, top_level_only: bool) -> set[str]:
    """The mvstta modules ``name`` imports (``from . import x`` resolved to ``pkg.x`` where that is a module)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    modules = _modules()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("mvstta"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("mvstta"):
                continue
            found.add(target)
            found.update(f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules)
    # a module's ancestor packages are imported before it anyway: not a dependency of its own
    return {m for m in found if m in modules and not name.startswith(m + ".")}


def _unit(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_unit_has_a_layer():
    units = {_unit(m) for m in _modules()} - {None, "checkpoints"}
    assert units == set(RANK), f"units without a layer: {units - set(RANK)}; stale: {set(RANK) - units}"


def test_no_module_imports_one_above_it_or_a_sibling_unit():
    bad = []
    for name, path in _modules().items():
        unit = _unit(name)
        if unit is None:  # the package's __init__ re-exports the public API
            continue
        for target in _imports(name, path, top_level_only=False):
            other = _unit(target)
            if other is not None and other != unit and RANK[other] >= RANK[unit]:
                bad.append(f"{name} imports {target}")
    assert not bad, "\n".join(bad)


def test_data_is_below_adapters_and_losses():
    for name, path in _modules().items():
        if _unit(name) == "data":
            assert not {_unit(t) for t in _imports(name, path, False)} & {"adapters", "losses", "models"}, name


def test_no_import_loops():
    graph = {name: _imports(name, path, top_level_only=True) for name, path in _modules().items()}
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in graph.get(node, ()):
            if nxt.startswith(node + "."):  # a package importing its own submodules is how packages work
                continue
            if state.get(nxt) == 1:
                pytest.fail("import loop: " + " -> ".join([*stack, node, nxt]))
            if nxt not in state:
                visit(nxt, [*stack, node])
        state[node] = 2

    for node in graph:
        if node not in state:
            visit(node, [])


@pytest.mark.parametrize("path", sorted(SRC.rglob("*.py")), ids=lambda p: str(p.relative_to(SRC)))
def test_no_source_file_is_too_long(path):
    assert len(path.read_text().splitlines()) <= MAX_LINES


def test_the_house_drawn_from_the_imports_has_at_most_ten_floors():
    """Each unit's floor is one above the highest unit it imports (the ground floor imports none): the longest
    chain of imports between units, whatever LAYERS says."""
    modules = _modules()
    needs: dict[str, set[str]] = {}
    for name, path in modules.items():
        unit = _unit(name)
        if unit is not None:
            needs.setdefault(unit, set()).update(
                u for u in (_unit(t) for t in _imports(name, path, False)) if u not in (None, unit))
    floors: dict[str, int] = {}

    def floor(unit: str) -> int:
        if unit not in floors:
            floors[unit] = 1 + max((floor(u) for u in needs.get(unit, ())), default=0)
        return floors[unit]

    assert max(map(floor, needs)) <= 10, floors


def test_one_inner_loop_and_a_short_forward():
    tta, meta, call = ((SRC / f).read_text() for f in ("tta.py", "meta.py", "adaptation/call.py"))
    for text in (tta, meta, call):
        assert "autograd.grad" not in text and "functional_call" not in text  # all go through the steps loop
    cls = next(n for n in ast.parse(tta).body if isinstance(n, ast.ClassDef) and n.name == "TTAWrapper")
    forward = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "forward")
    assert forward.end_lineno - forward.lineno + 1 <= 40


def test_one_arrow_from_the_wrappers_to_the_loop_and_from_the_loop_to_the_loss():
    """The wrapper, the trainer and the adapting call reach the steps, the guard and the loss only through the
    steps loop; the guard is a policy the loop applies (it imports no loop); the loop reaches the loss through its
    objective."""
    modules = _modules()
    for name in ("mvstta.tta", "mvstta.meta", "mvstta.adaptation.vectorized", "mvstta.adaptation.call"):
        reached = _imports(name, modules[name], top_level_only=False)
        assert "mvstta.adaptation.steps" in reached, name
        assert not {m for m in reached if m == "mvstta.adaptation.guard" or m.startswith("mvstta.losses")}, name
    guard = _imports("mvstta.adaptation.guard", modules["mvstta.adaptation.guard"], top_level_only=False)
    assert "mvstta.adaptation.steps" not in guard
    loop = _imports("mvstta.adaptation.steps", modules["mvstta.adaptation.steps"], top_level_only=False)
    assert {"mvstta.adaptation.guard", "mvstta.adaptation.objective"} <= loop
    assert not {m for m in loop if m.startswith("mvstta.losses")}
    objective = "mvstta.adaptation.objective"
    assert "mvstta.losses.photometric" in _imports(objective, modules[objective], False)


def test_one_steps_loop():
    """Only InnerLoop.run (and run_masked, its branch-free form for vmap) takes steps: no other module of the
    adaptation calls a loop's gradient, evaluation, backward pass or update."""
    primitives = {"gradient", "evaluate", "backward", "update", "step"}
    for name in ("tta.py", "meta.py", "adaptation/vectorized.py", "adaptation/guard.py", "adaptation/call.py"):
        calls = [(node.func.value.id, node.func.attr) for node in ast.walk(ast.parse((SRC / name).read_text()))
                 if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                 and isinstance(node.func.value, ast.Name) and "loop" in node.func.value.id.lower()]
        assert not [c for c in calls if c[1] in primitives], (name, calls)
    loop = next(n for n in ast.parse((SRC / "adaptation" / "steps.py").read_text()).body
                if isinstance(n, ast.ClassDef) and n.name == "InnerLoop")
    assert {"run", "run_masked"} <= {n.name for n in loop.body if isinstance(n, ast.FunctionDef)}


def test_no_module_outside_the_losses_reaches_into_a_loss():
    """The losses' private methods and attributes are theirs: the adaptation uses the loss's public protocol
    (fixed_parts, evaluate_parts, parts_protocol)."""
    private = set()
    for path in (SRC / "losses").glob("*.py"):
        for cls in (n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef)):
            for node in cls.body:
                names = [node.name] if isinstance(node, ast.FunctionDef) else [
                    t.id for t in getattr(node, "targets", [getattr(node, "target", None)]) if isinstance(t, ast.Name)]
                private |= {n for n in names if n.startswith("_") and not n.startswith("__")}
    assert private, "expected the losses to have private members"
    outside = [p for p in SRC.rglob("*.py") if "losses" not in p.relative_to(SRC).parts]
    reached = {(str(p.relative_to(SRC)), node.attr) for p in outside for node in ast.walk(ast.parse(p.read_text()))
               if isinstance(node, ast.Attribute) and node.attr in private}
    assert not reached


def test_the_adapting_calls_functions_are_short():
    """No function of the wrapper, the trainer or the adaptation's modules is over 60 lines."""
    for path in [SRC / "tta.py", SRC / "meta.py", *sorted((SRC / "adaptation").rglob("*.py"))]:
        tree = ast.parse(path.read_text())
        for fn in (n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)):
            assert fn.end_lineno - fn.lineno + 1 <= 60, f"{path.name}:{fn.name} has {fn.end_lineno - fn.lineno + 1}"


@pytest.mark.parametrize("folder", ["benchmarks", "examples"])
def test_benchmarks_and_examples_use_only_public_modules(folder):
    """A benchmark or example imports mvstta's public modules only (no path part starting with ``_``): what they
    need is the library's API, or stays in the script."""
    private = []
    for path in sorted((SRC.parents[1] / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            private += [f"{path.name}: {n}" for n in names if n.split(".")[0] == "mvstta"
                        and any(p.startswith("_") and not p.startswith("__") for p in n.split("."))]
    assert not private, private
