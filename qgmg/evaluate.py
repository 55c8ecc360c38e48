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
from qgmg.records import episode_method
from qgmg.store import Run

# The paper's four; `generator+contact`, the paper's generator's sample plus the segment the
# capsule starts nearest (so its omega always contains `contact`'s); and `contact`, a hand rule
# (only that segment at full resolution) that shows how much of the generator's job the contact
# point alone does.
METHODS = ("full", "minimal", "mode", "generator", "generator+contact", "contact")
# The methods that choose omega per query (the others plan every query at one omega).
GENERATORS = ("generator", "generator+contact")
PER_QUERY = (*GENERATORS, "contact")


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
    values: np.ndarray,
    stat,
    n: int,
    seed: int,
    level: float = 0.95,
    groups: np.ndarray | None = None,
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over the rows of ``values`` (paired resampling).

    With ``groups`` (one label per row) whole groups are resampled, all of a group's rows
    together: the queries of one trajectory share s1 and the push, so they are not independent.
    """
    rng = np.random.default_rng(seed)
    m = len(values)
    if m == 0:
        return (math.nan, math.nan)
    if groups is None:
        idx = rng.integers(0, m, size=(n, m))
        stats = np.array([stat(values[i]) for i in idx])
    else:
        labels = np.asarray(groups)
        if labels.shape != (m,):
            raise ValueError(f"bootstrap_ci: {labels.shape} group labels for {m} rows")
        members = [np.flatnonzero(labels == g) for g in np.unique(labels)]
        picks = rng.integers(0, len(members), size=(n, len(members)))
        stats = np.array([stat(values[np.concatenate([members[j] for j in p])]) for p in picks])
    lo, hi = np.quantile(stats, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def trajectories(query_ids: list[str]) -> np.ndarray:
    """The trajectory of each query id: the bootstrap's groups."""
    from qgmg.queries import trajectory_of

    return np.asarray([trajectory_of(q) for q in query_ids])


def shared_episodes(eval_rows: list[dict]) -> dict[str, str]:
    """``{method: twin}`` for methods whose every row points at the twin's episode (the
    evaluation runs one episode for methods with the same fixed ω). Rows name their episode
    (``episode``, '<query>--<method>'); rows of schema v1 runs name it by ``traj_shard``."""
    shard: dict[str, dict[str, str | None]] = {}
    for r in eval_rows:
        shard.setdefault(r["method"], {})[r["query_id"]] = r.get("episode") or r["traj_shard"]
    out = {}
    for m, mine in shard.items():
        if all(sid and episode_method(sid) != m for sid in mine.values()):
            twins = {episode_method(sid) for sid in mine.values() if sid}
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


def difference(
    cost: dict, a: str, b: str, n: int, seed: int, among: list[str] | None = None
) -> tuple[float, tuple[float, float], int]:
    """Mean of cost(a) − cost(b) over the queries both have (of ``among``, if given), its paired
    bootstrap 95% interval resampling trajectories, and the number of queries."""
    q = sorted(set(cost[a]) & set(cost[b]) & (set(among) if among is not None else set(cost[a])))
    d = np.array([cost[a][k] - cost[b][k] for k in q])
    ci = bootstrap_ci(d, np.mean, n, seed, groups=trajectories(q))
    return (float(d.mean()) if len(q) else math.nan), ci, len(q)


def versus(cost: dict, time_: dict, method: str, n: int, seed: int) -> dict[str, Any]:
    """One generator method against ``full`` and ``contact``: speedup full/method, cost gap
    method − full and method − contact, each with a paired bootstrap 95% interval that
    resamples trajectories."""
    out: dict[str, Any] = {}
    if "full" not in cost or method not in cost:
        return out
    # Planning times only where both episodes were planned alone; costs on every query.
    timed = sorted(set(time_.get("full", {})) & set(time_.get(method, {})))
    if timed:
        tf = np.array([time_["full"][k] for k in timed])
        tg = np.array([time_[method][k] for k in timed])
        out["speedup"] = float(tf.mean() / tg.mean())
        out["speedup_ci"] = bootstrap_ci(
            np.stack([tf, tg], axis=1),
            lambda v: v[:, 0].mean() / v[:, 1].mean(),
            n,
            seed,
            groups=trajectories(timed),
        )
        out["n_timed"] = len(timed)
    out["cost_gap"], out["cost_gap_ci"], out["n_cost"] = difference(
        cost, method, "full", n, seed + 1
    )
    out["gap_ci_high"] = out["cost_gap_ci"][1]
    if "contact" in cost:
        mean, ci, _n = difference(cost, method, "contact", n, seed + 3)
        out["generator_minus_contact"], out["generator_minus_contact_ci"] = mean, ci
    return out


def hard_queries(nothing: dict[str, float], quantile: float) -> tuple[float, list[str]]:
    """The do-nothing cost at ``quantile`` of the queries' and the queries above it (the harder
    ones, chosen by a criterion that reads no method's outcome)."""
    if not nothing:
        return math.nan, []
    threshold = float(np.quantile(np.array(list(nothing.values())), quantile))
    return threshold, sorted(q for q, c in nothing.items() if c > threshold)


def headline(
    cost: dict, time_: dict, cfg: C.Config, nothing: dict[str, float] | None = None
) -> dict[str, Any]:
    """The paper's generator against full and contact (top level), the hybrid
    ``generator+contact`` the same way (``hybrid``), the gaps over the harder queries (``hard``:
    do-nothing cost above ``eval.hard_quantile`` of the queries'), and whether resolution matters
    at all (minimal vs full); paired bootstrap 95% intervals over trajectories."""
    n, seed = cfg.eval.bootstrap, cfg.seed
    out: dict[str, Any] = versus(cost, time_, "generator", n, seed)
    hybrid = versus(cost, time_, "generator+contact", n, seed)
    if hybrid:
        out["hybrid"] = hybrid
    if nothing:
        threshold, hard = hard_queries(nothing, cfg.eval.hard_quantile)
        gaps: dict[str, Any] = {"threshold": threshold, "n": len(hard)}
        for m in GENERATORS:
            if "full" in cost and m in cost:
                mean, ci, n_q = difference(cost, m, "full", n, seed + 4, among=hard)
                if n_q:
                    gaps[m] = {"cost_gap": mean, "cost_gap_ci": ci, "n": n_q}
        out["hard"] = gaps
    if "full" in cost and "minimal" in cost:
        q = sorted(set(cost["full"]) & set(cost["minimal"]))
        cf = np.mean([cost["full"][k] for k in q])
        ratio = float(np.mean([cost["minimal"][k] for k in q]) / cf) if cf > 0 else math.inf
        _mean, ci, _n = difference(cost, "minimal", "full", n, seed + 2)
        out["minimal_over_full_cost"] = ratio
        out["minimal_minus_full_ci"] = ci
        out["resolution_matters"] = bool(ratio >= cfg.eval.matters_ratio and ci[0] > 0)
    return out


def nothing_costs(eval_rows: list[dict]) -> dict[str, float]:
    """``{query_id: do-nothing cost}`` (the same for every method of a query)."""
    return {
        r["query_id"]: float(r["nothing_cost"])
        for r in eval_rows
        if r.get("nothing_cost") is not None
    }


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


def _generator_frequencies(run: Run, cfg: C.Config) -> tuple[dict, dict[str, int]]:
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
            f"= **{v['speedup']:.2f}×** (95% CI {_fmt_ci(v['speedup_ci'])}, {v['n_timed']} "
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


def write_report(run: Run, cfg: C.Config, *, echo: bool = True) -> dict[str, Any]:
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
    view = run.training_view().to_pylist()  # the feasible labels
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
