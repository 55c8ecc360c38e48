"""Draw docs/modules.png: the package's layers as bands, lowest at the bottom, and its modules as
boxes in the band of their layer.

The layers are ``LAYERS`` of ``tests/test_layers.py`` (the test that enforces them), read by
parsing that file, so the picture and the rule cannot disagree; the modules are the files under
``qgmg/``. The module list is written into the PNG's metadata, so ``tests/test_docs.py`` can tell
when a module was added or moved without redrawing. Run from anywhere:

    .venv/bin/python docs/draw_modules.py [--out docs/modules.png]
"""

from __future__ import annotations

import argparse
import ast
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS_FILE = ROOT / "tests" / "test_layers.py"
PNG = ROOT / "docs" / "modules.png"
META_KEY = "qgmg-modules"  # the PNG text chunk holding "layer: module, module, ..." lines
PER_ROW = 7  # boxes per row in a band: the picture stays about 16 inches wide


def read_layers(path: Path = LAYERS_FILE) -> list[tuple[str, tuple[str, ...]]]:
    """``LAYERS`` of ``tests/test_layers.py`` (lowest first), by parsing, not importing, it."""
    for node in ast.parse(path.read_text(), str(path)).body:
        target = getattr(node, "target", None) or (getattr(node, "targets", None) or [None])[0]
        if isinstance(target, ast.Name) and target.id == "LAYERS" and node.value is not None:
            return [(name, tuple(prefixes)) for name, prefixes in ast.literal_eval(node.value)]
    raise ValueError(f"{path}: no LAYERS assignment found")


def modules(package: Path = ROOT / "qgmg") -> list[str]:
    """Every module of the package, dotted; a package's ``__init__`` is the package itself."""
    out = []
    for p in sorted(package.rglob("*.py")):
        parts = p.relative_to(package.parent).with_suffix("").parts
        out.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return sorted(out)


def layer_of(module: str, layers: list[tuple[str, tuple[str, ...]]]) -> str | None:
    """The layer whose longest prefix names ``module`` (the rule of tests/test_layers.py)."""
    best, best_len = None, -1
    for name, prefixes in layers:
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = name, len(prefix)
    return best


def by_layer(mods: list[str], layers: list[tuple[str, tuple[str, ...]]]) -> dict[str, list[str]]:
    """Layer name -> its modules (sorted), every layer present, lowest first; a module no layer
    names is an error, as in tests/test_layers.py."""
    out: dict[str, list[str]] = {name: [] for name, _ in layers}
    for m in mods:
        name = layer_of(m, layers)
        if name is None:
            raise ValueError(f"module {m} has no layer in tests/test_layers.py LAYERS")
        out[name].append(m)
    return {k: sorted(v) for k, v in out.items()}


def metadata_text(groups: dict[str, list[str]]) -> str:
    """The module list stored in the PNG: one 'layer: a, b, ...' line per layer, lowest first."""
    return "\n".join(f"{name}: {', '.join(mods)}" for name, mods in groups.items())


def draw(out: Path = PNG) -> Path:
    """Draw the bands and boxes of the current tree into ``out``; returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch, Rectangle

    groups = by_layer(modules(), read_layers())
    rows = {name: max(1, math.ceil(len(mods) / PER_ROW)) for name, mods in groups.items()}
    box_w, box_h, gap, label_w = 2.0, 0.42, 0.12, 1.7
    height = sum(r * (box_h + gap) + gap for r in rows.values())
    width = label_w + PER_ROW * (box_w + gap) + gap
    fig, ax = plt.subplots(figsize=(width * 0.92, height * 0.92 + 0.6))
    colours = plt.get_cmap("tab20")
    tops = sorted({m.split(".")[1] if "." in m else m for ms in groups.values() for m in ms})
    y = 0.0
    for i, (name, mods) in enumerate(groups.items()):  # lowest layer first, at the bottom
        band = rows[name] * (box_h + gap) + gap
        shade = "#f2f2f2" if i % 2 == 0 else "#e4e9f0"
        ax.add_patch(Rectangle((0, y), width, band, facecolor=shade, edgecolor="none"))
        ax.text(0.1, y + band / 2, name, va="center", ha="left", fontsize=10, weight="bold")
        for j, m in enumerate(mods):
            r, c = divmod(j, PER_ROW)
            x0 = label_w + gap + c * (box_w + gap)
            y0 = y + band - gap - (r + 1) * (box_h + gap) + gap
            top = m.split(".")[1] if "." in m else m
            ax.add_patch(
                FancyBboxPatch(
                    (x0, y0),
                    box_w,
                    box_h,
                    boxstyle="round,pad=0.0,rounding_size=0.06",
                    facecolor=colours(tops.index(top) % 20),
                    edgecolor="#333333",
                    linewidth=0.6,
                    alpha=0.85,
                )
            )
            label = m.removeprefix("qgmg.") if m != "qgmg" else "qgmg (root)"
            ax.text(x0 + box_w / 2, y0 + box_h / 2, label, ha="center", va="center", fontsize=7)
        y += band
    ax.set_xlim(0, width)
    ax.set_ylim(0, height)
    ax.axis("off")
    ax.set_title(
        "qgmg's modules by layer (lowest at the bottom): a module imports only from its own "
        "layer or those below (tests/test_layers.py)",
        fontsize=10,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, metadata={META_KEY: metadata_text(groups)})
    plt.close(fig)
    return out


def main() -> None:
    """``python docs/draw_modules.py [--out PATH]``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=PNG, help="the PNG to write")
    print(draw(parser.parse_args().out))


if __name__ == "__main__":
    main()
