"""The package's layers: no module imports from a layer above its own, and no modules import each other in a loop.

LAYERS names topicfm_jax's top-level modules and subpackages, lowest first. A module may import its own
layer and the ones below. The package root (`topicfm_jax/__init__.py`, which lazily exports names from
everywhere) is the top: it may import anything, and `from topicfm_jax import Matcher` elsewhere is an
upward import (`from topicfm_jax import geometry` is an import of the module `topicfm_jax.geometry`).
Every import counts: module level, inside functions, relative, and `importlib.import_module("...")`
with a literal name.
"""

from __future__ import annotations

import ast
from pathlib import Path

import topicfm_jax

PACKAGE = Path(topicfm_jax.__file__).parent

LAYERS = (
    {"utils", "config", "precision"},                           # import nothing else of the package
    {"geometry", "models", "supervision", "parallel", "viz"},   # the network, ground truth, devices, drawing
    {"variable_shapes", "checkpoint", "losses", "data"},        # built on the network / ground truth / devices
    {"inference"},                                              # Matcher, match, export
    {"reference"},                                              # converter and parity route (runs the network)
    {"sfm"},
    {"evaluation"},
    {"training"},                                               # its validation scores with evaluation.metrics
    {"cli"},
)

# inside topicfm_jax.sfm, the steps of the pipeline in their order (lowest first), with the same rule
SFM_LAYERS = (
    {"errors"},                                 # imports nothing else of sfm
    {"io", "pairs", "protocols"},               # the files, which pairs, named settings
    {"matching", "keypoints", "retrieval"},     # steps 1-2: raw matches, the merge and its tracks; which pairs
    {"mapping"},                                # step 4: COLMAP (large models in blocks over the streamed merge)
    {"refinement"},                             # step 3, around the mapping: before it and on its model
    {"localization"},                           # queries against a model (refined as the model's tracks)
    {"summary"},                                # what reconstruct reports
    {"pipeline"},                               # the pipeline: every step in order
)


def package_modules(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file under the package folder `root`."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = (package, *f.relative_to(root).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def imports(name: str, path: Path, known: dict[str, Path]) -> list[tuple[int, str]]:
    """(line, module) for every import in the module `name` (file `path`) of a module of its package."""
    here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else []))
            for a in node.names:  # `from pkg import mod` imports the module pkg.mod, `from pkg import name` pkg
                found.append((node.lineno, f"{base}.{a.name}" if f"{base}.{a.name}" in known else base))
        elif (isinstance(node, ast.Call) and ast.unparse(node.func) in ("importlib.import_module", "import_module")
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    top = name.split(".")[0]
    return [(line, m) for line, m in dict.fromkeys(found) if m == top or m.startswith(top + ".")]


def layer_of(module: str, layers, package: str | None = None) -> int | None:
    """Index in `layers` of a module's first name below `package` (default: the module's top-level package);
    the package itself is above them all."""
    depth = 1 if package is None else len(package.split("."))
    parts = module.split(".")
    if len(parts) == depth:
        return len(layers)
    return next((i for i, names in enumerate(layers) if parts[depth] in names), None)


def _describe(module: str, i: int | None, layers, package: str | None = None) -> str:
    depth = 1 if package is None else len(package.split("."))
    if i is None:
        return f"{module} (in no layer: add it to LAYERS)"
    return f"{module.split('.')[depth]} (layer {i})" if i < len(layers) else "the package root (top)"


def upward_imports(root: Path, package: str, layers) -> list[str]:
    """'file:line: A (layer i) imports M, B (layer j)' for every import of a higher (or unknown) layer. `package`
    may be a sub-package (`root` its folder): then only imports of its own modules count."""
    known = package_modules(root, package)
    problems = []
    for name, path in known.items():
        mine = layer_of(name, layers, package)
        for line, target in imports(name, path, known):
            if not (target == package or target.startswith(package + ".")):
                continue
            theirs = layer_of(target, layers, package)
            if mine is None or theirs is None or theirs > mine:
                problems.append(f"{path.relative_to(root.parent)}:{line}: {_describe(name, mine, layers, package)} "
                                f"imports {target}, {_describe(target, theirs, layers, package)}")
    return problems


def import_cycle(root: Path, package: str) -> list[str] | None:
    """One loop of modules importing each other (lazy imports too), as [a, b, ..., a]; None if there is none."""
    known = package_modules(root, package)
    graph = {n: sorted({m for _, m in imports(n, p, known) if m in known and m != n}) for n, p in known.items()}
    done, path = set(), []

    def visit(n):
        path.append(n)
        for m in graph[n]:
            if m in path:
                return path[path.index(m):] + [m]
            if m not in done and (loop := visit(m)):
                return loop
        path.pop()
        done.add(n)
        return None

    for n in graph:
        if n not in done and (loop := visit(n)):
            return loop
    return None


def test_no_upward_imports():
    problems = upward_imports(PACKAGE, "topicfm_jax", LAYERS)
    assert not problems, "imports from a higher layer (see LAYERS in tests/test_layers.py):\n" + "\n".join(problems)


def test_sfm_steps_import_only_earlier_steps():
    """The sub-packages of topicfm_jax.sfm in pipeline order (SFM_LAYERS), and every one of them in a layer."""
    sfm = PACKAGE / "sfm"
    present = {p.stem if p.is_file() else p.name for p in sfm.iterdir()
               if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()}
    assert present == set().union(*SFM_LAYERS), f"sfm/ holds {sorted(present)}; SFM_LAYERS names " \
        f"{sorted(set().union(*SFM_LAYERS))}"
    top_modules = sorted(p.stem for p in sfm.glob("*.py") if p.stem != "__init__")
    assert len(top_modules) <= 6, f"sfm/'s top level holds {len(top_modules)} modules: {top_modules}"
    problems = upward_imports(sfm, "topicfm_jax.sfm", SFM_LAYERS)
    assert not problems, "sfm imports from a later step (SFM_LAYERS in tests/test_layers.py):\n" + "\n".join(problems)


def test_no_import_cycle():
    loop = import_cycle(PACKAGE, "topicfm_jax")
    assert loop is None, "modules import each other in a loop: " + " -> ".join(loop)


def test_checker_finds_upward_imports_and_loops(tmp_path):
    """A fake package with an upward import of each kind (lazy, relative, import_module) and a loop."""
    pkg = tmp_path / "fake"
    (pkg / "mid").mkdir(parents=True)
    files = {
        "__init__.py": "from fake.top import run\n",                        # the root may import anything
        "base.py": "import os\n\n\ndef f():\n    from fake.top import run\n",  # lazy, upward
        "top.py": "from . import base\n\n\ndef run():\n    pass\n",
        "mid/__init__.py": "",
        "mid/a.py": "import importlib\n\nfrom .. import base\n\nTOP = importlib.import_module('fake.top')\n",
        "mid/b.py": "from .. import run\nfrom fake.extra import x\n",           # the root's re-export; unknown layer
    }
    for rel, text in files.items():
        (pkg / rel).write_text(text)
    layers = ({"base"}, {"mid"}, {"top"})

    problems = upward_imports(pkg, "fake", layers)
    assert problems == [
        "fake/base.py:5: base (layer 0) imports fake.top, top (layer 2)",
        "fake/mid/a.py:5: mid (layer 1) imports fake.top, top (layer 2)",
        "fake/mid/b.py:1: mid (layer 1) imports fake, the package root (top)",
        "fake/mid/b.py:2: mid (layer 1) imports fake.extra, fake.extra (in no layer: add it to LAYERS)",
    ], problems
    assert import_cycle(pkg, "fake") == ["fake.top", "fake.base", "fake.top"]

    (pkg / "base.py").write_text("import os\n")  # no upward edge from base: the loop is gone
    assert import_cycle(pkg, "fake") is None

    (pkg / "mid" / "c.py").write_text("from fake.mid import b\nfrom fake.mid.a import TOP\nfrom fake import base\n")
    sub = ({"c"}, {"a"}, {"b"})  # inside fake.mid: c lowest; imports outside fake.mid are not its rule
    assert upward_imports(pkg / "mid", "fake.mid", sub) == [
        "mid/c.py:1: c (layer 0) imports fake.mid.b, b (layer 2)",
        "mid/c.py:2: c (layer 0) imports fake.mid.a, a (layer 1)",
    ]
