"""A picture of one query's stage-2 search: what each candidate's paired episodes said.

Every stage-2 episode is stored (``stage2_episodes``), so a label can be looked at rather than
read: for each candidate stage 2 decided (the ``stage2`` row's history, in order), its paired
differences cost(candidate, seed r) − cost(reference, seed r) in mm, their mean, the one-sided
bound the evidence rule compared with ``eps_tol``, and whether it was accepted. The reference is
the prior, planned on the query's seeds 0, 1, ...; under the paper's rule the candidates plan on
those seeds too, so the same pairing shows how far each single-episode decision was from its
own noise.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from qgmg.errors import QgmgError

ACCEPT_RGB = "#2a9d5b"  # display choices, not settings of any computation
REJECT_RGB = "#d0412f"
FIG_SIZE_IN = (9.0, 4.2)


def candidate_diffs(
    episodes: list[dict[str, Any]], omega: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """(seed indices, cost(omega) − cost(reference)) over the seeds both were planned on."""
    ref = {e["seed_index"]: e["cost"] for e in episodes if e["reference"]}
    mine = [
        (e["seed_index"], e["cost"])
        for e in episodes
        if not e["reference"] and list(e["omega"]) == list(omega) and e["seed_index"] in ref
    ]
    idx = np.array([s for s, _c in mine], int)
    return idx, np.array([c - ref[s] for s, c in mine], float)


def removed(prior: list[int], omega: list[int]) -> list[int]:
    """The segments full in ``prior`` and collapsed in ``omega``."""
    return [k for k, (p, o) in enumerate(zip(prior, omega, strict=True)) if p and not o]


def search_figure(
    label: dict[str, Any], episodes: list[dict[str, Any]], eps_tol: float, path: str | Path
) -> Path:
    """Write the picture of one query's search (its ``stage2`` row and ``stage2_episodes``
    rows) to ``path`` (.png): one column per decided candidate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    if path.suffix != ".png":
        raise QgmgError(f"{path}: expected a file name ending in .png")
    if not episodes:
        raise QgmgError(
            f"{label['query_id']}: no stage-2 episodes stored (a run of schema version 4 or "
            "later keeps them)"
        )
    prior = next((list(e["omega"]) for e in episodes if e["reference"]), None)
    if prior is None:
        raise QgmgError(f"{label['query_id']}: its stage-2 episodes hold no reference episode")
    steps = [s for s in label["history"] if list(s["omega"]) != prior]
    fig, ax = plt.subplots(figsize=FIG_SIZE_IN)
    ax.axhline(1000 * eps_tol, color="0.4", ls="--", lw=1, label=f"eps_tol {1000 * eps_tol:g} mm")
    ax.axhline(0.0, color="0.8", lw=1)
    ticks = []
    for x, step in enumerate(steps):
        _idx, d = candidate_diffs(episodes, step["omega"])
        colour = ACCEPT_RGB if step["accepted"] else REJECT_RGB
        if len(d):
            ax.scatter(np.full(len(d), x), 1000 * d, s=14, color=colour, alpha=0.6)
            ax.plot([x - 0.25, x + 0.25], [1000 * d.mean()] * 2, color=colour, lw=2)
        upper = step.get("upper")
        if upper is not None and math.isfinite(upper):
            ax.plot(x, 1000 * upper, marker="v", color=colour, ms=8)
        ticks.append("−" + ",".join(str(k) for k in removed(prior, step["omega"])))
    ax.set_xticks(range(len(steps)), ticks, fontsize=8)
    ax.set_xlim(-0.7, max(len(steps), 1) - 0.3)
    ax.set_xlabel("candidate (segments removed from the prior), in the order decided")
    ax.set_ylabel("cost(candidate) − cost(prior), same seed (mm)")
    star = "".join(str(int(v)) for v in label["omega_star"])
    ax.set_title(
        f"{label['query_id']}: stage 2 stopped '{label['stop_reason']}' at ω* {star}, "
        f"{label['n_mpc']} episodes (green accepted, red rejected, ▼ the bound)",
        fontsize=9,
    )
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
