"""The evaluation: which episodes run (``plan``), the statistics over their rows (``compare``) and
the report with its figures (``report``). This package is the one public face of all three.
"""

from qgmg.evaluate.compare import (
    bootstrap_ci,
    class_frequencies,
    difference,
    hard_queries,
    headline,
    method_table,
    nothing_costs,
    paired,
    shared_episodes,
    trajectories,
    versus,
)
from qgmg.evaluate.plan import (
    GENERATORS,
    METHODS,
    PER_QUERY,
    episode_groups,
    eval_episodes,
    eval_plan,
    fixed_omegas,
    method_omegas,
    mode_baseline,
)
from qgmg.evaluate.report import write_report

__all__ = [
    "GENERATORS",
    "METHODS",
    "PER_QUERY",
    "bootstrap_ci",
    "class_frequencies",
    "difference",
    "episode_groups",
    "eval_episodes",
    "eval_plan",
    "fixed_omegas",
    "hard_queries",
    "headline",
    "method_omegas",
    "method_table",
    "mode_baseline",
    "nothing_costs",
    "paired",
    "shared_episodes",
    "trajectories",
    "versus",
    "write_report",
]
