"""The evaluation report: cost and planning time per method, the headline, Fig. 3 and Fig. 4.

Everything is computed from the stored ``eval`` table (and, for the resolution distributions,
``stage2`` and the trained generator), so the report can be rebuilt from a run at any time.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from qgmg import config as C
from qgmg.errors import QgmgError
from qgmg.store import Run

# The paper's four, then `contact`: a hand rule (only the segment the capsule starts nearest at
# full resolution) that shows how much of the generator's job the contact point alone does.
METHODS = ("full", "minimal", "mode", "generator", "contact")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def paired(eval_rows: list[dict], column: str) -> dict[str, dict[str, float]]:
    """``{method: {query_id: value}}`` of one eval column (rows without a value left out: the
    planning time of an episode planned in lockstep is not measured)."""
    out: dict[str, dict[str, float]] = {}
    for r in eval_rows:
        if r.get(column) is not None:
            out.setdefault(r["method"], {})[r["query_id"]] = float(r[column])
    return out


def bootstrap_ci(
    values: np.ndarray, stat, n: int, seed: int, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over the rows of ``values`` (paired resampling)."""
    rng = np.random.default_rng(seed)
    m = len(values)
    if m == 0:
        return (math.nan, math.nan)
    idx = rng.integers(0, m, size=(n, m))
    stats = np.array([stat(values[i]) for i in idx])
    lo, hi = np.quantile(stats, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def shared_episodes(eval_rows: list[dict]) -> dict[str, str]:
    """``{method: twin}`` for methods whose every row points at the twin's episode (the
    evaluation runs one episode for methods with the same fixed ω). Rows name their episode
    (``episode``, '<query>--<method>'); rows of schema v1 runs name it by ``traj_shard``."""
    shard: dict[str, dict[str, str | None]] = {}
    for r in eval_rows:
        shard.setdefault(r["method"], {})[r["query_id"]] = r.get("episode") or r["traj_shard"]
    out = {}
    for m, mine in shard.items():
        if all(sid and not sid.endswith(f"--{m}") for sid in mine.values()):
            twins = {sid.rsplit("--", 1)[1] for sid in mine.values() if sid}
            if len(twins) == 1:
                out[m] = twins.pop()
    return out


def method_table(cost: dict, time_: dict) -> list[dict[str, Any]]:
    """Mean (std) final cost and mean planning time per method, in METHODS order."""
    rows = []
    for m in METHODS:
        if m not in cost:
            continue
        c, t = np.array(list(cost[m].values())), np.array(list(time_.get(m, {}).values()))
        rows.append(
            {
                "method": m,
                "n": len(c),
                "n_timed": len(t),
                "cost_mean": float(c.mean()),
                "cost_std": float(c.std(ddof=1)) if len(c) > 1 else 0.0,
                "planning_s_mean": float(t.mean()) if len(t) else math.nan,
                "planning_s_std": float(t.std(ddof=1)) if len(t) > 1 else 0.0,
            }
        )
    return rows


def headline(cost: dict, time_: dict, cfg: C.Config) -> dict[str, Any]:
    """Speedup full/generator and cost gap generator-full with paired bootstrap 95% intervals,
    and whether resolution matters at all (minimal vs full)."""
    out: dict[str, Any] = {}
    n, seed = cfg.eval.bootstrap, cfg.seed
    if "full" in cost and "generator" in cost:
        # Planning times only where both episodes were planned alone; costs on every query.
        timed = sorted(set(time_.get("full", {})) & set(time_.get("generator", {})))
        if timed:
            tf = np.array([time_["full"][k] for k in timed])
            tg = np.array([time_["generator"][k] for k in timed])
            pair_t = np.stack([tf, tg], axis=1)
            out["speedup"] = float(tf.mean() / tg.mean())
            out["speedup_ci"] = bootstrap_ci(
                pair_t, lambda v: v[:, 0].mean() / v[:, 1].mean(), n, seed
            )
            out["n_timed"] = len(timed)
        q = sorted(set(cost["full"]) & set(cost["generator"]))
        cf = np.array([cost["full"][k] for k in q])
        cg = np.array([cost["generator"][k] for k in q])
        out["cost_gap"] = float((cg - cf).mean())
        out["cost_gap_ci"] = bootstrap_ci(cg - cf, np.mean, n, seed + 1)
        out["n_cost"] = len(q)
    if "generator" in cost and "contact" in cost:
        q = sorted(set(cost["generator"]) & set(cost["contact"]))
        d = np.array([cost["generator"][k] - cost["contact"][k] for k in q])
        out["generator_minus_contact"] = float(d.mean())
        out["generator_minus_contact_ci"] = bootstrap_ci(d, np.mean, n, seed + 3)
    if "full" in cost and "minimal" in cost:
        q = sorted(set(cost["full"]) & set(cost["minimal"]))
        cf = np.array([cost["full"][k] for k in q])
        cm = np.array([cost["minimal"][k] for k in q])
        ratio = float(cm.mean() / cf.mean()) if cf.mean() > 0 else math.inf
        ci = bootstrap_ci(cm - cf, np.mean, n, seed + 2)
        out["minimal_over_full_cost"] = ratio
        out["minimal_minus_full_ci"] = ci
        out["resolution_matters"] = bool(ratio >= cfg.eval.matters_ratio and ci[0] > 0)
    return out


def mode_baseline(omega_star: np.ndarray) -> np.ndarray:
    """The most frequent row of ω* (N, K) as (K,) int8; ties go to the fewest full segments, then
    the lexicographically smallest ω (the cheaper model first, and always the same answer)."""
    arr = np.asarray(omega_star)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"omega_star must be a non-empty (N, K) array, got shape {arr.shape}")
    if not np.isin(arr, (0, 1)).all():
        raise ValueError("omega_star must hold only 0/1 values")
    rows, counts = np.unique(arr.astype(np.int8), axis=0, return_counts=True)
    # np.unique sorts rows lexicographically; lexsort keys: last is primary.
    order = np.lexsort((np.arange(len(rows)), rows.sum(1), -counts))
    return rows[order[0]].astype(np.int8)


def class_frequencies(
    omegas: list[list[int]], labels: list[str], min_count: int = 1
) -> dict[str, np.ndarray]:
    """Per query class, how often each segment is at full resolution (K frequencies)."""
    by: dict[str, list[list[int]]] = {}
    for om, lab in zip(omegas, labels, strict=True):
        by.setdefault(lab, []).append(om)
    return {lab: np.asarray(v, float).mean(axis=0) for lab, v in by.items() if len(v) >= min_count}


def _generator_frequencies(run: Run, cfg: C.Config, labels: list[str]):
    """Generator samples for (a subset of) training queries, per class, as Fig. 3's bottom row.

    ``labels`` are the classes of the training view's rows, in its order.
    """
    from qgmg.models.checkpoint import GENERATOR_CKPT
    from qgmg.models.generator import ModelGenerator
    from qgmg.trainers import generator_data

    if run.stamp(GENERATOR_CKPT) is None:
        return {}
    with run.local_file(GENERATOR_CKPT) as path:  # the file itself, or a copy from S3
        gen = ModelGenerator.load(path)
    data = generator_data(run)  # the training view's clouds, each query shard read once
    rng = np.random.default_rng(cfg.seed)
    pick = rng.permutation(len(labels))[: cfg.eval.class_queries]
    omegas, labs = [], []
    for c0 in range(0, len(pick), 16):  # 16 queries' samples denoised as one flat batch
        chunk = pick[c0 : c0 + 16]
        positions = gen.layout.query_positions(
            data.s1[chunk], data.sg[chunk], data.ee1[chunk], data.eeg[chunk]
        )
        samples = gen.sample_positions(
            positions, cfg.eval.class_samples, cfg.seed + c0, cfg.generator.sample_steps
        )
        for i, smp in zip(chunk, samples, strict=True):
            omegas.extend(smp.tolist())
            labs.extend([labels[i]] * len(smp))
    return class_frequencies(omegas, labs)


def _box_plots(cost: dict, time_: dict, path: Path) -> Path:
    plt = _plt()
    ms = [m for m in METHODS if m in cost]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].boxplot([list(cost[m].values()) for m in ms], tick_labels=ms)
    axes[0].set_ylabel("final task cost (m)")
    axes[0].set_title("task cost (eq. 2)")
    axes[1].boxplot([list(time_[m].values()) for m in ms], tick_labels=ms)
    axes[1].set_ylabel("planning time per episode (s)")
    axes[1].set_title("planning time")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _class_plot(
    target: dict, learned: dict, counts: dict, k: int, path: Path, top: int = 4
) -> Path:
    plt = _plt()
    classes = sorted(target, key=lambda c: (-counts[c], c))[:top]
    cols = max(1, len(classes))
    fig, axes = plt.subplots(1, cols, figsize=(3.6 * cols, 3.2), squeeze=False)
    x = np.arange(k)
    for ax, lab in zip(axes[0], classes, strict=False):
        ax.bar(x - 0.2, target[lab], 0.4, label="ω* (stage 2)")
        if lab in learned:
            ax.bar(x + 0.2, learned[lab], 0.4, label="generator")
        ax.set_title(f"moved most: {lab} ({counts[lab]} queries)", fontsize=10)
        ax.set_xticks(x)
        ax.set_ylim(0, 1)
        ax.set_xlabel("segment")
    axes[0][0].set_ylabel("fraction at full resolution")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt_ci(ci) -> str:
    return f"[{ci[0]:.3g}, {ci[1]:.3g}]"


def write_report(run: Run, cfg: C.Config, *, echo: bool = True) -> dict[str, Any]:
    """Write ``eval/report.md`` and ``eval/plots/*.png``; print a summary; return the figures."""
    from qgmg.sim.tree import make_tree
    from qgmg.sim.viz import plot_tree

    rows = run.read_table("eval").to_pylist()
    if not rows:
        raise QgmgError(f"{run.uri}: the eval table is empty; run the evaluate stage first")
    cost, time_ = paired(rows, "final_cost"), paired(rows, "planning_s")
    table = method_table(cost, time_)
    head = headline(cost, time_, cfg)
    view = run.training_view().to_pylist()  # the feasible labels
    n_infeasible = run.rows("stage2") - len(view)
    labels = [r["query_class_label"] for r in view]
    target = class_frequencies([r["omega_star"] for r in view], labels)
    learned = _generator_frequencies(run, cfg, labels)
    counts = {lab: labels.count(lab) for lab in target}
    with run.local_dir("eval/plots") as plots:  # the run's folder, or a copy synced back
        _box_plots(cost, time_, plots / "cost_time.png")
        plot_tree(make_tree(cfg.tree), plots / "tree.png", title="segments")
        _class_plot(target, learned, counts, cfg.tree.n_segments, plots / "resolution_by_class.png")

    g = cfg.generator
    how = "one sample" if g.votes == 1 else f"the per-segment majority of {g.votes} samples"
    if 0 < g.sample_steps < g.diffusion_steps:
        how += f" of {g.sample_steps} respaced reverse steps of the {g.diffusion_steps} trained"
    else:
        how += f" of all {g.diffusion_steps} reverse steps"
    how += ", with the segment nearest the capsule kept" if g.keep_contact else ""
    lines = [
        f"# qgmg evaluation report — preset `{cfg.preset}`, seed {cfg.seed}",
        "",
        f"{len({r['query_id'] for r in rows})} held-out test queries, closed-loop MPC with each "
        "method (paper Fig. 4). Planning time counts all of MPPI, graph encoding and, for "
        f"`generator`, sampling ω ({how}). `contact` (not in the paper) keeps only the segment "
        "nearest the capsule at s1 at full resolution.",
        "",
        "| method | episodes | final cost, mean (std) m | planned alone "
        "| planning time, mean (std) s |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in table:
        lines.append(
            f"| {r['method']} | {r['n']} | {r['cost_mean']:.4f} ({r['cost_std']:.4f}) | "
            f"{r['n_timed']} | {r['planning_s_mean']:.3f} ({r['planning_s_std']:.3f}) |"
        )
    n_alone = sum(1 for r in rows if r.get("planned_alone", True))
    lines += [
        "",
        f"Costs come from every episode; planning times from the {n_alone} rows whose episode was "
        "planned alone (the first `eval.n_timed` test queries, every method: the paper's "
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
    if "speedup" in head:
        lines += [
            f"**Headline:** speedup = planning time(full) / planning time(generator) = "
            f"**{head['speedup']:.2f}×** (95% CI {_fmt_ci(head['speedup_ci'])}); cost gap = "
            f"cost(generator) − cost(full) = **{head['cost_gap']:+.4f} m** "
            f"(95% CI {_fmt_ci(head['cost_gap_ci'])}). Paper: 2.1× at 0.006.",
            "",
        ]
    if "generator_minus_contact" in head:
        lines += [
            f"**Against the contact rule:** cost(generator) − cost(contact) = "
            f"{head['generator_minus_contact']:+.4f} m "
            f"(95% CI {_fmt_ci(head['generator_minus_contact_ci'])}), paired over the same "
            "queries.",
            "",
        ]
    lines += [
        "![cost and planning time per method](plots/cost_time.png)",
        "",
        "## Resolution by query class (paper Fig. 3)",
        "",
        "How often each segment is at full resolution in ω* (stage 2) and in generator samples, "
        "for the query classes (segments that move most) with the most training queries.",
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
        lines.append(f"- class `{lab}` ({counts[lab]} queries): ω* {t} · generator {g}")
    text = "\n".join(lines) + "\n"
    run.write_bytes("eval/report.md", text.encode())
    summary = {"methods": table, **{k: v for k, v in head.items()}}
    if echo:  # the table, the sanity line and the headline
        print("\n".join(x for x in lines[4:] if x.startswith(("|", "**"))))
    return summary
