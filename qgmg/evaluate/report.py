"""The evaluation report: cost and planning time per method, the headline, Fig. 3 and Fig. 4.

Everything is computed from the stored ``eval`` table (and, for the resolution distributions,
``stage2`` and the trained generator), so the report can be rebuilt from a run at any time.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from qgmg import config
from qgmg.errors import QgmgError
from qgmg.evaluate.compare import (
    class_frequencies,
    headline,
    method_table,
    nothing_costs,
    paired,
    shared_episodes,
    trajectories,
)
from qgmg.evaluate.plan import GENERATORS, METHODS
from qgmg.records import labels_view
from qgmg.store import Run


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _generator_frequencies(run: Run, cfg: config.Config) -> tuple[dict, dict[str, int]]:
    """Generator samples on (a subset of) the test queries, per class (Fig. 3's generator bars:
    on queries the generator was not fitted to), and the test queries per class."""
    from qgmg.models.checkpoint import GENERATOR_CKPT
    from qgmg.models.generator import ModelGenerator
    from qgmg.trainers import query_clouds

    table = run.read_table("queries", filters="split = 'test'")
    if run.stamp(GENERATOR_CKPT) is None or table.num_rows == 0:
        return {}, {}
    with run.local_file(GENERATOR_CKPT) as path:  # the file itself, or a copy from S3
        gen = ModelGenerator.load(path)
    rows = sorted(table.to_pylist(), key=lambda r: (r["trajectory_id"], r["t_window"]))
    s1, sg, ee1, eeg = query_clouds(run, rows)
    labels = [r["query_class_label"] for r in rows]
    rng = np.random.default_rng(cfg.seed)
    pick = rng.permutation(len(rows))[: cfg.eval.class_queries]
    omegas, labs = [], []
    for c0 in range(0, len(pick), 16):  # 16 queries' samples denoised as one flat batch
        chunk = pick[c0 : c0 + 16]
        positions = gen.layout.query_positions(s1[chunk], sg[chunk], ee1[chunk], eeg[chunk])
        samples = gen.sample_positions(
            positions, cfg.eval.class_samples, cfg.seed + c0, cfg.generator.sample_steps
        )
        for i, smp in zip(chunk, samples, strict=True):
            omegas.extend(smp.tolist())
            labs.extend([labels[i]] * len(smp))
    counts = {lab: labels.count(lab) for lab in set(labels)}
    return class_frequencies(omegas, labs), counts


def _box_plots(cost: dict, time_: dict, path: Path) -> Path:
    plt = _plt()
    ms = [m for m in METHODS if m in cost]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
    axes[0].boxplot([list(cost[m].values()) for m in ms], tick_labels=ms)
    axes[0].set_ylabel("final task cost (m)")
    axes[0].set_title("task cost (eq. 2)")
    axes[1].boxplot([list(time_[m].values()) for m in ms], tick_labels=ms)
    axes[1].set_ylabel("planning time per episode (s)")
    axes[1].set_title("planning time")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.tick_params(axis="x", labelrotation=25)  # "generator+contact" is long
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _class_plot(
    target: dict,
    learned: dict,
    counts: dict,
    test_counts: dict,
    k: int,
    path: Path,
    top: int = 4,
) -> Path:
    plt = _plt()
    classes = sorted(target, key=lambda c: (-counts[c], c))[:top]
    cols = max(1, len(classes))
    fig, axes = plt.subplots(1, cols, figsize=(3.6 * cols, 3.2), squeeze=False)
    x = np.arange(k)
    for ax, lab in zip(axes[0], classes, strict=False):
        ax.bar(x - 0.2, target[lab], 0.4, label="ω* (training labels)")
        if lab in learned:
            ax.bar(x + 0.2, learned[lab], 0.4, label="generator (test queries)")
        title = f"moved most: {lab}\n{counts[lab]} labels, {test_counts.get(lab, 0)} test queries"
        ax.set_title(title, fontsize=9)
        ax.set_xticks(x)
        ax.set_ylim(0, 1)
        ax.set_xlabel("segment")
    axes[0][0].set_ylabel("fraction at full resolution")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _generator_lines(title: str, method: str, v: dict[str, Any]) -> list[str]:
    """The report's lines for one generator method against full and contact."""
    out = []
    if "speedup" in v:
        out += [
            f"**{title} (`{method}`):** speedup = planning time(full) / planning time({method}) "
            f"= **{v['speedup']:.2f}×** (95% CI {_fmt_ci(v['speedup_ci'])}, {v['n_alone']} "
            f"queries planned alone); cost gap = cost({method}) − cost(full) = "
            f"**{v['cost_gap']:+.4f} m** (95% CI {_fmt_ci(v['cost_gap_ci'])}, {v['n_cost']} "
            "queries).",
            "",
        ]
    if "generator_minus_contact" in v:
        out += [
            f"**`{method}` against the contact rule:** cost({method}) − cost(contact) = "
            f"{v['generator_minus_contact']:+.4f} m "
            f"(95% CI {_fmt_ci(v['generator_minus_contact_ci'])}), paired over the same queries.",
            "",
        ]
    return out


def _fmt_ci(ci) -> str:
    return f"[{ci[0]:.3g}, {ci[1]:.3g}]"


def write_report(run: Run, cfg: config.Config, *, echo: bool = True) -> dict[str, Any]:
    """Write ``eval/report.md`` and ``eval/plots/*.png``; print a summary; return the figures."""
    from qgmg.sim.tree import make_tree
    from qgmg.sim.viz import plot_tree

    rows = run.read_table("eval").to_pylist()
    if not rows:
        raise QgmgError(f"{run.uri}: the eval table is empty; run the evaluate stage first")
    cost, time_ = paired(rows, "final_cost"), paired(rows, "planning_s")
    table = method_table(cost, time_)
    nothing = nothing_costs(rows)
    head = headline(cost, time_, cfg, nothing)
    view = labels_view(run).to_pylist()  # the feasible labels
    n_infeasible = run.rows("stage2") - len(view)
    labels = [r["query_class_label"] for r in view]
    target = class_frequencies([r["omega_star"] for r in view], labels)
    learned, test_counts = _generator_frequencies(run, cfg)
    counts = {lab: labels.count(lab) for lab in target}
    with run.local_dir("eval/plots") as plots:  # the run's folder, or a copy synced back
        _box_plots(cost, time_, plots / "cost_time.png")
        plot_tree(make_tree(cfg.tree), plots / "tree.png", title="segments")
        _class_plot(
            target,
            learned,
            counts,
            test_counts,
            cfg.tree.n_segments,
            plots / "resolution_by_class.png",
        )

    g = cfg.generator
    how = "one sample" if g.votes == 1 else f"the per-segment majority of {g.votes} samples"
    if 0 < g.sample_steps < g.diffusion_steps:
        how += f" of {g.sample_steps} respaced reverse steps of the {g.diffusion_steps} trained"
    else:
        how += f" of all {g.diffusion_steps} reverse steps"
    n_traj = len(set(trajectories(sorted({r["query_id"] for r in rows}))))
    lines = [
        f"# qgmg evaluation report — preset `{cfg.preset}`, seed {cfg.seed}",
        "",
        f"{len({r['query_id'] for r in rows})} test queries of {n_traj} trajectories of the test "
        "stream (drawn from seeds of their own, read by nothing but this evaluation), "
        "closed-loop MPC with each method (paper Fig. 4). Planning time counts all of MPPI, "
        f"graph encoding and, for the generators, sampling ω ({how}). `generator` is the "
        "paper's: its sample alone. `generator+contact` (not in the paper) is that same sample "
        "with the segment nearest the capsule at s1 added, so its ω always contains "
        "`contact`'s; `contact` (not in the paper) keeps only that segment at full resolution.",
        "",
        "| method | episodes | final cost, mean (std) m | planned alone "
        "| planning time, mean (std) s |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in table:
        lines.append(
            f"| {r['method']} | {r['n']} | {r['cost_mean']:.4f} ({r['cost_std']:.4f}) | "
            f"{r['n_alone']} | {r['planning_s_mean']:.3f} ({r['planning_s_std']:.3f}) |"
        )
    n_alone = sum(1 for r in rows if r.get("planned_alone", True))
    lines += [
        "",
        f"Costs come from every episode; planning times from the {n_alone} rows whose episode was "
        "planned alone (the first `eval.n_alone` test queries, every method: the paper's "
        "planning time). The other episodes ran in lockstep, side by side in one worker, which "
        "changes no cost but shares the planning time.",
        "",
    ]
    for method, twin in shared_episodes(rows).items():
        note = f"`{method}` plans with `{twin}`'s ω here, so its rows are `{twin}`'s episodes."
        lines += [note, ""]
    matters = head.get("resolution_matters")
    if matters is not None:
        verdict = (
            "resolution matters in this run"
            if matters
            else "resolution does NOT matter in this run: this setup cannot show the method, "
            "and the speedup below means nothing"
        )
        lines += [
            f"**Sanity:** cost(minimal) / cost(full) = {head['minimal_over_full_cost']:.2f} "
            f"(minimal − full, 95% CI {_fmt_ci(head['minimal_minus_full_ci'])} m): {verdict}.",
            "",
        ]
    scale = float(np.median(list(nothing.values()))) if nothing else math.nan
    lines += _generator_lines("Headline", "generator", head)
    lines += [
        f"Paper: 2.1× at +0.006 m, on its own tree and task scale; a test query here starts a "
        f"median {scale:.4f} m from its goal (its do-nothing cost), so the gaps compare in kind, "
        "not in size.",
        "",
    ]
    if "hybrid" in head:
        lines += _generator_lines("Hybrid", "generator+contact", head["hybrid"])
    hard = head.get("hard")
    if hard and any(m in hard for m in GENERATORS):
        parts = [
            f"`{m}` − `full` {hard[m]['cost_gap']:+.4f} m "
            f"(95% CI {_fmt_ci(hard[m]['cost_gap_ci'])})"
            for m in GENERATORS
            if m in hard
        ]
        lines += [
            f"**Harder queries** ({hard['n']} whose do-nothing cost exceeds {hard['threshold']:.4f}"
            f" m, the {cfg.eval.hard_quantile:.0%} quantile): " + "; ".join(parts) + ".",
            "",
        ]
    lines += [
        "Intervals: paired bootstrap over trajectories (the queries of one trajectory share s1 "
        "and the push, so they are resampled together), one generator training seed "
        "(`benchmarks.generator_seeds` gives the spread over seeds).",
        "",
    ]
    lines += [
        "![cost and planning time per method](plots/cost_time.png)",
        "",
        "## Resolution by query class (paper Fig. 3)",
        "",
        "How often each segment is at full resolution in the training labels' ω* (stage 2) and "
        "in the generator's samples on test queries of the same class (queries it was not "
        "fitted to), for the query classes (segments that move most) with the most labels. "
        "Every label's stage-1 prior holds the segment nearest the capsule when "
        f"`stage1.keep_contact` is on (here: {'on' if cfg.stage1.keep_contact else 'off'}), so "
        "a label drops it only in stage 2.",
        "",
        f"Labels: {len(view)} training queries with a feasible ω*"
        + (
            f" ({n_infeasible} infeasible: MPC at the prior did not beat doing nothing)."
            if n_infeasible
            else "."
        ),
        "",
        "![resolution by class](plots/resolution_by_class.png) ![segments](plots/tree.png)",
        "",
    ]
    for lab in sorted(target, key=lambda c: (-counts[c], c))[:8]:
        t = " ".join(f"{v:.2f}" for v in target[lab])
        g = " ".join(f"{v:.2f}" for v in learned[lab]) if lab in learned else "—"
        lines.append(
            f"- class `{lab}` ({counts[lab]} labels, {test_counts.get(lab, 0)} test queries): "
            f"ω* {t} · generator {g}"
        )
    text = "\n".join(lines) + "\n"
    run.write_bytes("eval/report.md", text.encode())
    summary = {"methods": table, **{k: v for k, v in head.items()}}
    if echo:  # the table, the sanity line and the headline
        print("\n".join(x for x in lines[4:] if x.startswith(("|", "**"))))
    return summary
