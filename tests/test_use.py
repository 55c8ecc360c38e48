"""The trained models' public face (``qgmg.use``): README.md's "Use the models" runs as written,
on a tiny run holding (untrained) checkpoints where the pipeline keeps its trained models."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from qgmg import config

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ROOT = Path(__file__).resolve().parents[1]
CFG = config.preset("tiny")


def readme_block(heading: str) -> str:
    """The first fenced ``python`` block under ``heading`` in README.md."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index(f"\n{heading}\n") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, taichi):
    """A folder holding ``runs/demo``: a tiny run with a dynamics model and a generator of
    random weights saved as the trainers save theirs."""
    import torch

    from qgmg.models.checkpoint import DYNAMICS_CKPT, GENERATOR_CKPT
    from qgmg.models.dynamics import DynamicsModel, save_dynamics
    from qgmg.models.generator import ModelGenerator
    from qgmg.models.query_graph import QueryLayout, QueryScales
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import default_ee
    from qgmg.store import Run

    home = tmp_path_factory.mktemp("use")
    run = Run.create(str(home / "runs" / "demo"), config.to_dict(CFG), seed=CFG.seed)
    tree = make_tree(CFG.tree)
    torch.manual_seed(0)
    model = DynamicsModel(CFG.model, CFG.graph, tree.n_segments, CFG.sim.velocity_history)
    model.target_norm.set(np.zeros(3), np.full(3, 1e-4))  # untrained: 0.1 mm-scale moves
    save_dynamics(run.path(DYNAMICS_CKPT), model, CFG)
    layout = QueryLayout.from_tree(tree, CFG)
    rest, ee = tree.rest[None], default_ee(tree, CFG.sim)[None]
    positions = np.concatenate(
        [layout.query_positions(rest, rest + [[0.0, 0.02 * i, 0.0]], ee, ee) for i in (1, 2)]
    )
    generator = ModelGenerator.create(layout, QueryScales.fit(layout, positions), CFG, seed=0)
    generator.save(run.path(GENERATOR_CKPT))
    return home


def test_the_readmes_use_the_models_runs_as_written(runs, monkeypatch, capsys):
    monkeypatch.chdir(runs)  # the block's "runs/demo" is the fixture's run
    scope: dict = {}
    exec(compile(readme_block("## Use the models"), "README.md", "exec"), scope)
    omega, episode, query = scope["omega"], scope["episode"], scope["query"]
    assert omega.shape == (CFG.tree.n_segments,) and set(omega.tolist()) <= {0, 1}
    assert np.isfinite(episode.final_cost) and episode.n_replans >= 1
    assert episode.generator_s > 0  # the generator chose ω inside the episode
    assert query.split == "test" and query.seed == 1
    assert capsys.readouterr().out.strip()


def test_a_given_omega_plans_with_it_and_a_missing_model_is_named(runs, tmp_path):
    from qgmg import use
    from qgmg.store import Run

    models = use.load_models(str(runs / "runs" / "demo"))
    query = use.new_query(models, seed=1)
    full = np.ones(CFG.tree.n_segments, np.int8)
    episode = use.plan(models, query.s1, query.sg, full, seed=3)
    assert (episode.omegas == full).all() and episode.generator_s == 0
    again = use.plan(models, query.s1, query.sg, full, seed=3)
    assert again.final_cost == episode.final_cost  # one seed, one episode
    Run.create(str(tmp_path / "bare"), config.to_dict(CFG), seed=CFG.seed)
    with pytest.raises(FileNotFoundError, match="models/dynamics/best.pt is missing"):
        use.load_models(str(tmp_path / "bare"))
