"""The documentation stays true: README.md and docs/*.md link only to files and headings that
exist, name only repository paths, ``qgmg.`` names and config keys that exist, README stays a
front page (at most 200 lines), and docs/modules.png shows the modules and layers the package
has now."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))
import draw_modules  # noqa: E402  (docs/ is no package: the drawing script lives beside its PNG)

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")  # [text](target) and ![alt](target)
CODE_SPAN = re.compile(r"`([^`\n]+)`")
FENCE = re.compile(r"^```.*?^```", re.M | re.S)
PATH_ROOTS = ("qgmg/", "jobs/", "benchmarks/", "tests/", "docs/", "data_schema/")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"<[^>]+>", "", heading.strip().lower())  # inline HTML leaves no text
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors of a Markdown file (outside code fences): its headings' (repeats get -1, -2)
    and the ids of its HTML anchors (`<a id="x"></a>`)."""
    seen: dict[str, int] = {}
    text = FENCE.sub("", path.read_text())
    out = set(re.findall(r"<a\s+(?:id|name)=\"([^\"]+)\"", text))
    for line in text.splitlines():
        if m := re.match(r"#{1,6} (.+)", line):
            base = slug(m.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """Every relative link of ``path`` whose file is missing, lies outside ``root``, or whose
    ``#anchor`` names no heading of the Markdown file it points to."""
    bad = []
    for target in LINK.findall(FENCE.sub("", path.read_text())):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:: not ours
            continue
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        if not dest.is_relative_to(root.resolve()):
            bad.append(f"{path.name}: {target} (outside the repository)")
        elif not dest.exists():
            bad.append(f"{path.name}: {target} (no such file)")
        elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
            bad.append(f"{path.name}: {target} (no heading #{anchor} in {dest.name})")
    return bad


def stale_names(path: Path, root: Path = ROOT) -> list[str]:
    """Code spans naming a repository path that does not exist (`qgmg/sim/push.py`) or a
    ``qgmg.`` name whose module does not exist or does not mention it (`qgmg.sim.world.World`)."""
    bad = []
    for span in CODE_SPAN.findall(FENCE.sub("", path.read_text())):
        word = span.split()[0] if span.split() else ""
        if word.startswith(PATH_ROOTS) and "*" not in word and "<" not in word:
            clean = word.split("::")[0].rstrip(".,;:")
            if not (root / clean).exists():
                bad.append(f"{path.name}: `{span}` (no such path)")
        elif re.fullmatch(r"qgmg(\.\w+)+(\(.*\))?", word):
            if (why := _unknown(word.split("(")[0], root)) is not None:
                bad.append(f"{path.name}: `{span}` ({why})")
    return bad


def _unknown(dotted: str, root: Path) -> str | None:
    """Why ``qgmg.a.b.Name`` names nothing (None if it names something): the longest prefix
    that is a module must exist and mention the next part as a word."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        base = root.joinpath(*parts[:i])
        src = next((p for p in (base.with_suffix(".py"), base / "__init__.py") if p.exists()), None)
        if src is None:
            continue
        if i == len(parts):
            return None
        name = parts[i]
        if re.search(rf"\b{re.escape(name)}\b", src.read_text()):
            return None
        return f"{'.'.join(parts[:i])} has no {name}"
    return "no such module"


def config_keys() -> tuple[set[str], set[str]]:
    """Every dotted config key of today (``paper``'s tree) and of earlier layouts that
    ``qgmg.config`` still knows (renamed, moved, gone), and the section names."""
    from qgmg import config
    from qgmg.config import migrate

    def flat(d: dict, prefix: str = "") -> list[str]:
        out = []
        for k, v in d.items():
            out += flat(v, f"{prefix}{k}.") if isinstance(v, dict) else [prefix + k]
        return out

    tree = config.to_dict(config.preset("paper"))
    old = {*migrate.RENAMED, *migrate.MOVED, *migrate.GONE, *migrate.SPLIT_KEYS}
    return set(flat(tree)) | old, {k for k, v in tree.items() if isinstance(v, dict)}


def unknown_keys(path: Path, keys: set[str], sections: set[str]) -> list[str]:
    """Code spans such as `stage2.eps_tol`, `model.bf16=false` or `--set sim.substeps=30` that
    name a config section but no key of it (file names such as `stage2.py` are no keys)."""
    bad = []
    for span in CODE_SPAN.findall(FENCE.sub("", path.read_text())):
        m = re.fullmatch(r"([a-z]\w*)((?:\.\w+)+)(=\S*)?", span.removeprefix("--set ").strip())
        if m and m.group(1) in sections and not re.search(r"\.(py|md|json|png|yaml)$", span):
            if m.group(1) + m.group(2) not in keys:
                bad.append(f"{path.name}: `{span}` (no such config key)")
    return bad


def test_every_link_in_readme_and_docs_resolves():
    bad = [b for doc in DOCS for b in broken_links(doc)]
    assert not bad, "broken links:\n  " + "\n  ".join(bad)


def test_every_path_and_qgmg_name_the_docs_cite_exists():
    bad = [b for doc in DOCS for b in stale_names(doc)]
    assert not bad, "the docs name what the repository does not have:\n  " + "\n  ".join(bad)


def test_every_config_key_the_docs_name_exists():
    keys, sections = config_keys()
    assert {"stage2.repeats", "eval.n_alone", "eval.n_timed"} <= keys and "push" in sections
    bad = [b for doc in DOCS for b in unknown_keys(doc, keys, sections)]
    assert not bad, "the docs name config keys qgmg does not know:\n  " + "\n  ".join(bad)


def test_the_checks_catch_a_missing_file_a_wrong_anchor_and_a_stale_name(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "qgmg").mkdir()
    (tmp_path / "qgmg" / "mod.py").write_text("def there(): ...\n")
    (tmp_path / "docs" / "b.md").write_text(
        '# B page\n\n## The `x` part, in short\n\n### <a id="key-y"></a>key-y: why\n'
    )
    doc = tmp_path / "docs" / "a.md"
    doc.write_text(
        "# A\n\n## Here\n\n[ok](b.md#the-x-part-in-short) [self](#here) [id](b.md#key-y)"
        " [web](https://x.org/y) ![img](gone.png) [anchor](b.md#nowhere) [up](../../etc/passwd)\n"
        "```\n[in a fence](ignored.md)\n```\n"
        "`qgmg/mod.py` `qgmg/gone.py` `qgmg.mod.there` `qgmg.mod.gone` `qgmg.nothing.x`\n"
        "`plan.horizon` `--set plan.horizn=3` `plan.py` `run.json` `plan.x.y=1`\n"
    )
    assert broken_links(doc, tmp_path) == [
        "a.md: gone.png (no such file)",
        "a.md: b.md#nowhere (no heading #nowhere in b.md)",
        "a.md: ../../etc/passwd (outside the repository)",
    ]
    assert stale_names(doc, tmp_path) == [
        "a.md: `qgmg/gone.py` (no such path)",
        "a.md: `qgmg.mod.gone` (qgmg.mod has no gone)",
        "a.md: `qgmg.nothing.x` (no such module)",
    ]
    assert unknown_keys(doc, {"plan.horizon"}, {"plan"}) == [
        "a.md: `--set plan.horizn=3` (no such config key)",
        "a.md: `plan.x.y=1` (no such config key)",
    ]


def test_readme_is_a_front_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; move detail into docs/"
    for section in (
        "## Quick start",
        "## Use the data",
        "## Use the models",
        "## Run on a cluster",
    ):
        assert section in lines, section


def test_every_module_has_a_layer_in_the_picture():
    layers = draw_modules.read_layers()
    groups = draw_modules.by_layer(draw_modules.modules(), layers)
    assert list(groups) == [name for name, _ in layers]
    assert sorted(m for ms in groups.values() for m in ms) == draw_modules.modules()
    assert "qgmg.workers" in groups["workers"] and "qgmg.store.run" in groups["store"]
    with pytest.raises(ValueError, match="qgmgx has no layer"):
        draw_modules.by_layer(["qgmgx"], layers)


def test_designs_table_of_layers_is_layers():
    text = (ROOT / "docs" / "DESIGN.md").read_text()
    table = text[text.index("## The layers") :].split("\n\n")[2]  # heading, prose, table
    rows = [r.split(" | ") for r in table.splitlines()[2:]]
    got = [(r[0].strip("| "), tuple(re.findall(r"`([\w.]+)`", r[1]))) for r in rows]
    assert got == draw_modules.read_layers(), "docs/DESIGN.md's layers differ from LAYERS"


def test_modules_png_shows_the_package_as_it_is(tmp_path):
    from PIL import Image

    now = draw_modules.metadata_text(
        draw_modules.by_layer(draw_modules.modules(), draw_modules.read_layers())
    )
    drawn = Image.open(draw_modules.PNG).text.get(draw_modules.META_KEY)
    assert drawn == now, "docs/modules.png is stale: run .venv/bin/python docs/draw_modules.py"
    out = draw_modules.draw(tmp_path / "m.png")
    assert Image.open(out).text[draw_modules.META_KEY] == now and out.stat().st_size > 10_000
