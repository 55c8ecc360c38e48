"""The package's imports point one way: no module imports from a layer above its own.

The order of docs/DESIGN.md ("The layers"), lowest first: config <- sim <- graph <- models <-
planning <- optimize <- workers <- pipeline <- jobs/cli, with store and orchestrate as generic
layers low in the house.
Every import counts, also those inside functions and under ``TYPE_CHECKING``: a lazy import is
still a dependency (hiding one behind a function is how a loop goes unnoticed). The walk is
static (``ast``), so nothing is imported to check it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "qgmg"

# Lowest first. A module belongs to the layer of the longest prefix that names it.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    # no qgmg imports at all: the package root, error base class, seeds, test fault hooks, ...
    ("base", ("qgmg", "qgmg.errors", "qgmg.seeds", "qgmg.faults", "qgmg.union_find")),
    ("config", ("qgmg.config",)),
    ("store", ("qgmg.store",)),  # generic: tables and arrays, knows nothing of trees or Ray
    ("orchestrate", ("qgmg.orchestrate",)),  # generic: Ray start-up and fan-out
    ("sim", ("qgmg.sim",)),
    ("graph", ("qgmg.graph",)),
    ("models", ("qgmg.models",)),
    ("planning", ("qgmg.planning", "qgmg.queries")),  # a planning query is planning's input
    ("optimize", ("qgmg.optimize",)),
    ("data", ("qgmg.interactions", "qgmg.records")),  # what the workers compute and store
    ("datasets", ("qgmg.data",)),  # the torch datasets and statistics over a stored run
    ("trainers", ("qgmg.trainers",)),
    # the viewer draws evaluation episodes; ``use`` plans them for a query of the user's
    ("evaluate", ("qgmg.evaluate", "qgmg.viewer", "qgmg.use")),
    ("workers", ("qgmg.workers",)),
    ("pipeline", ("qgmg.pipeline", "qgmg.resume", "qgmg.card")),  # the card names the stages
    # ``qgmg info`` renders the card and ``qgmg view`` the viewer: store.commands is an entry.
    ("entry", ("qgmg.commands", "qgmg.cli", "qgmg.store.commands")),
]


def module_name(path: Path) -> str:
    """``qgmg/models/gnn.py`` -> ``qgmg.models.gnn``; a package's ``__init__`` is the package."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer_of(module: str) -> int | None:
    """Index in LAYERS of the longest prefix naming ``module``; None if no layer names it."""
    best, best_len = None, -1
    for i, (_name, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = i, len(prefix)
    return best


def qgmg_imports(path: Path) -> set[str]:
    """The qgmg modules ``path`` imports anywhere in it (``from qgmg import x`` is qgmg.x)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "qgmg"}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "qgmg":
                continue
            for a in node.names:  # a submodule imported by name is a dependency on it
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in MODULES else node.module)
    return out


def upward_imports() -> list[str]:
    """Every import from a higher layer, as 'module (layer) -> imported (layer)'."""
    bad = []
    for mod, path in MODULES.items():
        mine = layer_of(mod)
        for dep in sorted(qgmg_imports(path)):
            theirs = layer_of(dep)
            if mine is not None and theirs is not None and theirs > mine:
                bad.append(f"{mod} ({LAYERS[mine][0]}) -> {dep} ({LAYERS[theirs][0]})")
    return bad


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if layer_of(m) is None]
    assert not missing, f"modules with no layer in tests/test_layers.py LAYERS: {missing}"


def test_no_module_imports_from_a_layer_above_its_own():
    bad = upward_imports()
    assert not bad, "imports against the layer order:\n  " + "\n  ".join(bad)


def test_the_walk_sees_lazy_and_type_checking_imports(tmp_path):
    # The check is only as good as the walk: an import inside a function or under
    # TYPE_CHECKING, and a submodule imported by name, must all be seen.
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "from qgmg import config\n"
        "if TYPE_CHECKING:\n"
        "    from qgmg.planning.episode import EpisodeResult\n"
        "def f():\n"
        "    import qgmg.workers\n"
        "    from qgmg.models.dynamics import step\n"
    )
    assert qgmg_imports(src) == {
        "qgmg.config",
        "qgmg.planning.episode",
        "qgmg.workers",
        "qgmg.models.dynamics",
    }
    assert layer_of("qgmg.models.dynamics") < layer_of("qgmg.planning.episode")
    assert layer_of("qgmg.sim.world") == layer_of("qgmg.sim")
    assert layer_of("qgmgx") is None


@pytest.mark.parametrize(
    ("low", "high"),
    [
        ("qgmg.config", "qgmg.sim"),
        ("qgmg.sim", "qgmg.graph"),
        ("qgmg.graph", "qgmg.models"),
        ("qgmg.models", "qgmg.planning"),
        ("qgmg.planning", "qgmg.optimize"),
        ("qgmg.optimize", "qgmg.workers"),
        ("qgmg.workers", "qgmg.pipeline"),
        ("qgmg.pipeline", "qgmg.cli"),
        ("qgmg.store", "qgmg.sim"),
        ("qgmg.orchestrate", "qgmg.sim"),
    ],
)
def test_the_layers_are_designs_order(low, high):
    assert layer_of(low) < layer_of(high)


# Modules allowed past MAX_LINES, each with the reason it is one piece (none today).
LONG_MODULES: dict[str, str] = {}
MAX_LINES = 500  # a module longer than this does more than one job (count; chosen)
ROOTS = ("qgmg", "benchmarks", "jobs")


def test_no_module_is_longer_than_the_limit_unless_it_says_why():
    repo = PACKAGE.parent
    long = {}
    for root in ROOTS:
        for path in sorted((repo / root).rglob("*.py")):
            rel = path.relative_to(repo).as_posix()
            n = len(path.read_text(encoding="utf-8").splitlines())
            if n > MAX_LINES and rel not in LONG_MODULES:
                long[rel] = n
    assert not long, f"over {MAX_LINES} lines: {long} (split them, or say why in LONG_MODULES)"
    stale = [m for m in LONG_MODULES if not (repo / m).exists()]
    assert not stale, f"LONG_MODULES names modules that are gone: {stale}"
    assert all(why.strip() for why in LONG_MODULES.values()), "each exemption states its reason"
