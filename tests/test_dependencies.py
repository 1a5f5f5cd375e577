"""The dependency rules of the brief, checked on the source: one-way imports and a light
``import samv3d`` / ``samv3d --help``."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

MODEL_CODE = ("torch", "samv3d.models", "samv3d.segment.prompted", "samv3d.segment.every_object",
              "samv3d.segment.samv_backend", "samv3d.segment.proposals")


def _imports(path: Path) -> list[str]:
    """Every module a file imports (top level or inside functions), absolute names."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against the file's package
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append(mod)
            out += [f"{mod}.{a.name}" for a in node.names]
    return out


def _hits(files, banned) -> list[str]:
    return [f"{f.relative_to(REPO)}: {m}" for f in files for m in _imports(f)
            if any(m == b or m.startswith(b + ".") for b in banned)]


def _py(*folders: str) -> list[Path]:
    return sorted(p for d in folders for p in (REPO / d).rglob("*.py"))


def test_mapping_and_viz_never_import_model_code():
    assert _hits(_py("mapping", "viz"), MODEL_CODE + ("samv3d.cli", "samv3d.pipeline")) == []


# The ground floor: the data model, errors, config helpers, atomic IO, the numba switch and the
# worker threads. It imports nothing of samv3d above it, and it is all of samv3d that mapping/
# and viz/ may import.
GROUND_FLOOR = ("samv3d.scene", "samv3d.camera", "samv3d.errors", "samv3d.config", "samv3d.atomic", "samv3d.bundle",
                "samv3d._version", "samv3d.jit", "samv3d.threads")


def _project_imports(path: Path) -> set[str]:
    """The samv3d/mapping/viz modules ``path`` imports (module names, not imported symbols)."""
    mods = set()
    for m in _imports(path):
        parts = m.split(".")
        if parts[0] not in ("samv3d", "mapping", "viz"):
            continue
        # "samv3d.scene.Cameras" -> "samv3d.scene": keep the longest prefix that is a module file
        for k in range(len(parts), 0, -1):
            cand = REPO.joinpath(*parts[:k])
            if cand.with_suffix(".py").exists() or (cand / "__init__.py").exists():
                mods.add(".".join(parts[:k]))
                break
    return mods


def test_ground_floor_imports_only_itself():
    files = [REPO / (m.replace(".", "/") + ".py") for m in GROUND_FLOOR]
    bad = [f"{f.relative_to(REPO)}: {m}" for f in files for m in sorted(_project_imports(f))
           if m not in GROUND_FLOOR and m != "samv3d"]
    assert bad == []


def test_mapping_and_viz_import_only_the_ground_floor_of_samv3d():
    bad = [f"{f.relative_to(REPO)}: {m}" for f in _py("mapping", "viz") for m in sorted(_project_imports(f))
           if m.split(".")[0] == "samv3d" and m not in GROUND_FLOOR and m != "samv3d"]
    assert bad == []


def test_models_know_nothing_of_mapping_viz_or_file_io():
    files = _py("samv3d/models")
    # the golden-case runner (python -m samv3d.models.parity) writes its outputs atomically: the
    # one file IO models may do besides reading checkpoints
    allowed = {"samv3d/models/parity.py": ("samv3d.atomic",)}
    banned = ("mapping", "viz", "samv3d.io", "samv3d.cli", "samv3d.pipeline", "samv3d.segment", "cv2", "PIL", "open3d")
    hits = [h for h in _hits(files, banned)
            if not any(h.startswith(f + ": " + a) for f, al in allowed.items() for a in al)]
    assert hits == []


#: modules above the pipeline (they run it), which only the CLI sits on: map-batch's scheduler
ABOVE_PIPELINE = ("samv3d/batch.py",)


def test_nothing_imports_cli_or_pipeline():
    files = [f for f in _py("samv3d", "mapping", "viz") if "cli" not in f.relative_to(REPO).parts[:2]
             and f.name != "__main__.py"]
    below = [f for f in files if str(f.relative_to(REPO)) not in ABOVE_PIPELINE]
    assert _hits(below, ("samv3d.cli", "samv3d.pipeline")) == []
    assert _hits([REPO / f for f in ABOVE_PIPELINE], ("samv3d.cli",)) == []


@pytest.mark.parametrize("code", [
    "import samv3d",
    "from samv3d.cli import build_parser; build_parser().format_help()",
])
def test_light_imports(code):
    probe = f"{code}\nimport sys\nprint(sorted(m for m in ('torch', 'open3d', 'trimesh', 'cv2', 'scipy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]", out.stdout


def test_every_torch_load_is_weights_only():
    bad = []
    for f in _py("samv3d", "mapping", "viz", "benchmarks"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "torch.load":
                kw = {k.arg: k.value for k in node.keywords}
                if not (isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True):
                    bad.append(f"{f.relative_to(REPO)}:{node.lineno}")
    assert bad == []


# ------------------------------------------------------------------------------------------------
# the import graph: floors, no upward arrow, no circle
# ------------------------------------------------------------------------------------------------

#: every package / module of the repository, lowest floor first; a module may import its own
#: floor and the floors below, never one above
FLOORS = (
    ("ground", GROUND_FLOOR),
    ("libraries", ("mapping", "viz", "samv3d.io", "samv3d.weights", "samv3d.models", "samv3d.synth", "samv3d.eval",
                   "samv3d.device", "samv3d.cluster", "samv3d.download")),
    ("backends", ("samv3d.geometry", "samv3d.segment", "samv3d.baselines", "samv3d.export")),
    ("pipeline", ("samv3d.pipeline", "samv3d.batch", "samv3d.comparison", "samv3d.viewer")),
    ("entry points", ("samv3d.cli", "samv3d.__main__", "samv3d")),
)


def _module_files() -> dict[str, Path]:
    out = {}
    for f in _py("samv3d", "mapping", "viz"):
        parts = f.relative_to(REPO).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the repository modules it imports (top level or inside functions).

    ``from P import name`` is an arrow to ``P.name`` when that is a module, else to ``P``; a
    package's ``__init__`` is reached only by importing it by name (the implicit import of a
    parent package is not an arrow)."""
    mods = _module_files()

    def longest(name: str) -> str | None:
        parts = name.split(".")
        for k in range(len(parts), 0, -1):
            if ".".join(parts[:k]) in mods:
                return ".".join(parts[:k])
        return None

    graph = {}
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rpartition(".")[0]
        out = set()
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                out |= {longest(a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([node.module] if node.module else []))
                out |= {f"{base}.{a.name}" if f"{base}.{a.name}" in mods else longest(base) for a in node.names}
        graph[m] = out - {None, m}
    return graph


def floor_of(module: str) -> int:
    """Index in :data:`FLOORS` of the longest entry that is ``module`` or a package above it."""
    best = None
    for i, (_, members) in enumerate(FLOORS):
        for p in members:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > len(best[1])):
                best = (i, p)
    if best is None:
        raise KeyError(f"{module} is on no floor: add it to FLOORS in tests/test_dependencies.py")
    return best[0]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_import_graph_has_no_upward_arrow():
    graph = import_graph()
    up = [f"{m} ({FLOORS[floor_of(m)][0]}) -> {x} ({FLOORS[floor_of(x)][0]})"
          for m in sorted(graph) for x in sorted(graph[m]) if floor_of(x) > floor_of(m)]
    assert up == []


def test_import_graph_has_no_circle():
    assert _cycles(import_graph()) == []


def test_the_graph_checks_see_a_circle_and_an_upward_arrow():
    graph = import_graph()
    assert "samv3d.scene" in graph["mapping.instance_map"] and "viz.colors" in graph["viz.render"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert floor_of("samv3d.scene") == 0 and floor_of("samv3d.segment.backends") == 2 and floor_of("samv3d") == 4
    assert floor_of("samv3d.cli.map") == 4 and floor_of("viz.render") == 1
