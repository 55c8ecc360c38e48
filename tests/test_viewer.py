"""The episode viewer: a stored evaluation episode replays exactly, and its Rerun recording and
GIF hold what they should (read back, not just written)."""

import numpy as np
import pytest

from qgmg import config

PLAN = ["plan.episode_steps=6", "plan.replan_every=2", "plan.horizon=3", "plan.samples=6"]


@pytest.fixture(scope="module")
def stored(taichi, tmp_path_factory):
    """A tiny run holding one test query and its full-resolution evaluation episode (planned
    with the oracle dynamics), stored as the evaluation stores one."""
    from qgmg import records
    from qgmg.graph import make_resolution
    from qgmg.planning.episode import run_episode
    from qgmg.planning.oracle import OracleDynamics
    from qgmg.planning.push_query import sample_push_query
    from qgmg.queries import Query
    from qgmg.sim.tree import make_tree
    from qgmg.sim.world import World
    from qgmg.store import Run

    cfg = config.preset("tiny", PLAN)
    tree = make_tree(cfg.tree)
    world = World(tree, cfg.sim, batch=1)
    res = make_resolution(tree, cfg.graph)
    pq = sample_push_query(world, cfg, seed=5)
    qid = f"test-0-{len(pq.actions)}"
    query = Query(
        qid, 0, len(pq.actions), pq.s1, pq.goal, pq.actions, (0,), "0", pq.target, 0, "test"
    )
    run = Run.create(str(tmp_path_factory.mktemp("view") / "run"), config.to_dict(cfg), cfg.seed)
    rows, arrays = records.query_shard([query], "q-test-00000", 0, cfg.plan.delta, pq.s1)
    run.write_arrays("queries", "q-test-00000", arrays)
    run.write_rows("queries", "q-test-00000", rows)
    oracle = OracleDynamics(tree, cfg.sim, res, cfg.plan.samples)
    omega = np.ones(tree.n_segments, np.int8)
    ep = run_episode(world, oracle, pq.s1, pq.goal, omega, cfg.plan, seed=11)
    sid = records.episode_id(qid, "full")
    run.write_arrays("trajectories", sid, records.episode_arrays([ep]))
    row = records.eval_row(qid, "full", omega, ep, res.n_vertices(omega), sid, sid, True)
    run.write_rows("eval", sid, [row])
    return cfg, tree, run, qid, ep


def test_a_stored_episode_replays_to_its_stored_final_cost(stored):
    """The stored actions from s1 give back every stored state and the eval row's final cost,
    and each stored plan begins with the actions executed after it."""
    from qgmg.planning.cost import moved_mask, task_cost
    from qgmg.records import state_from
    from qgmg.sim.world import World

    cfg, tree, run, qid, ep = stored
    row = run.read_table("eval").to_pylist()[0]
    arrays = run.read_arrays("trajectories", row["traj_shard"])
    n = int(arrays["length"][0])
    assert n == cfg.plan.episode_steps and int(arrays["n_plans"][0]) == ep.n_replans == 3
    query = run.load_query(qid)
    world = World(tree, cfg.sim, batch=1)
    world.set_state(state_from(query, "s1"))
    for t in range(n):
        world.step(arrays["actions"][0, t][None])
        assert np.array_equal(world.get_state().pos[0], arrays["pos"][0, t + 1])
    mask = moved_mask(query["s1_pos"], query["sg_pos"], cfg.plan.delta)
    final = task_cost(world.get_state().pos[0], query["sg_pos"], mask)
    assert final == row["final_cost"] == ep.final_cost
    every = cfg.plan.replan_every
    assert arrays["plan_step"][0].tolist() == list(range(0, n, every))
    for r, step in enumerate(arrays["plan_step"][0]):
        assert np.array_equal(
            arrays["plans"][0, r, :every], arrays["actions"][0, step : step + every]
        )
    assert (arrays["plan_omega"][0] == 1).all()


def _chunks(path):
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _column(batches, suffix):
    values = []
    for rb in batches:
        name = next(n for n in rb.schema.names if n.endswith(suffix))
        values += rb.column(name).to_pylist()
    return values


def test_the_recording_of_an_episode_holds_particles_capsule_goal_and_plans(stored, tmp_path):
    from qgmg.viewer import view

    cfg, tree, run, qid, ep = stored
    out = view(run, qid, "full", out=tmp_path / "ep.rrd")["rrd"]
    chunks = _chunks(out)
    for entity in ("tree/by_segment", "tree/by_resolution", "tree/vertices", "capsule", "plan"):
        assert f"/{entity}" in chunks, sorted(chunks)
    assert "/goal" in chunks and "/cost" in chunks
    steps = _column(chunks["/tree/by_segment"], "step")
    assert sorted(steps) == list(range(cfg.plan.episode_steps + 1))
    pos = dict(zip(steps, _column(chunks["/tree/by_segment"], "Points3D:positions"), strict=True))
    first, last = np.asarray(pos[0]), np.asarray(pos[max(steps)])
    assert first.shape == (tree.n_particles, 3)
    np.testing.assert_allclose(last, ep.positions[-1], atol=1e-6)
    assert np.abs(last - first).max() > cfg.plan.delta  # the particles move
    # One plan per replan, each a capsule path of horizon + 1 points from where it was made.
    assert sorted(_column(chunks["/plan"], "step")) == [0, 2, 4]
    strips = _column(chunks["/plan"], "LineStrips3D:strips")
    assert all(len(s[0]) == cfg.plan.horizon + 1 for s in strips)
    np.testing.assert_allclose(strips[0][0][0], ep.ee_path[0], atol=1e-6)
    np.testing.assert_allclose(_column(chunks["/cost"], "Scalars:scalars")[-1], [ep.final_cost])
    # Full resolution: every particle in the full-resolution colour, every particle a vertex.
    colours = _column(chunks["/tree/by_resolution"], "Points3D:colors")
    assert len(set(colours[0])) == 1
    goal = np.asarray(_column(chunks["/goal"], "Points3D:positions")[0])
    np.testing.assert_allclose(goal, run.load_query(qid)["sg_pos"], atol=1e-6)


def test_the_gif_of_a_replayed_query_has_a_frame_per_state_that_move(stored, tmp_path):
    from PIL import Image

    from qgmg.viewer import view

    cfg, tree, run, qid, ep = stored
    gif = view(run, qid, gif=tmp_path / "q.gif")["gif"]
    with Image.open(gif) as im:
        frames = []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB"), np.int16))
    t_window = run.load_query(qid)["t_window"]
    assert len(frames) == t_window + 1
    assert np.abs(frames[-1] - frames[0]).sum() > 0


def test_a_view_of_what_is_not_there_says_so_in_one_line(stored, tmp_path):
    from qgmg.viewer import ViewError, view

    _cfg, _tree, run, qid, _ep = stored
    with pytest.raises(ViewError, match=r"no query 'test-9-9' in the queries table"):
        view(run, "test-9-9", "full", out=tmp_path / "x.rrd")
    with pytest.raises(ViewError, match=r"method 'generator' \(its methods: full"):
        view(run, qid, "generator", out=tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()


def test_a_shard_without_plans_still_views_and_a_corrupt_one_is_named_and_set_aside(
    stored, tmp_path
):
    from qgmg import records
    from qgmg.store.errors import StoreError
    from qgmg.viewer import load_episode

    _cfg, _tree, run, qid, ep = stored
    sid = records.episode_id(qid, "minimal")
    old = records.episode_arrays([ep])  # as a qgmg before the plan arrays stored it
    old = {k: v for k, v in old.items() if k not in ("n_plans", "plan_step", "plans", "plan_omega")}
    rec = run.write_arrays("trajectories", sid, old)
    omega = [0] * ep.omegas.shape[1]
    run.write_rows("eval", sid, [records.eval_row(qid, "minimal", omega, ep, 8, sid, sid, True)])
    view = load_episode(run, qid, "minimal")
    assert len(view.plans) == 0 and (view.omega_at == 0).all()  # the row's ω, no plans
    np.testing.assert_array_equal(view.positions, ep.positions)
    chunk = next(f for f in rec.files if f.startswith("pos/c"))
    with open(run.path(f"{rec.path}/{chunk}", mkdir=False), "r+b") as f:
        f.write(b"garbage")
    with pytest.raises(StoreError, match=rf"checksum mismatch.*trajectories/{sid} set aside"):
        load_episode(run, qid, "minimal")
    assert sid not in run.committed("trajectories")


def test_view_command_writes_a_recording_named_after_the_episode(stored, tmp_path, monkeypatch):
    from qgmg.cli import main

    _cfg, _tree, run, qid, _ep = stored
    monkeypatch.chdir(tmp_path)
    assert main(["view", run.uri, qid, "--method", "full"]) == 0
    assert (tmp_path / f"{qid}--full.rrd").stat().st_size > 0
    assert main(["view", run.uri, "test-9-9"]) == 2
