"""The Taichi world: rest, push and spring-back, contact, batch independence, determinism,
get/set round trip, blow-up flags and their reasons, bad input, and agreement with the numpy
reference."""

import dataclasses

import numpy as np
import pytest

from qgmg import config
from qgmg.sim.state import State
from qgmg.sim.tree import make_tree

# A piece of branch may end a step this far inside the capsule: the contact solve is linearised
# within a substep (measured: <= 0.31 mm over random max-speed pushes).
PIECE_TOL = 1e-3
# A particle may end a step this far inside the capsule (measured: 0 on the same pushes).
PARTICLE_TOL = 1e-5


@pytest.fixture(scope="module")
def tiny(taichi):
    from qgmg.sim.world import World

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    return World(tree, cfg.sim, batch=2)


@pytest.fixture(scope="module")
def local(taichi):
    from qgmg.sim.world import World

    cfg = config.preset("local")
    return World(make_tree(cfg.tree), cfg.sim, batch=1)


def _tip(tree, name="branch0.tip") -> int:
    idx = np.flatnonzero(tree.segment == tree.segment_names.index(name))
    return int(idx[np.argmax(tree.reach[idx])])


def _push_setup(world, name="branch0.tip"):
    """Capsules beside a branch tip in every env, and the per-step push action."""
    from qgmg.sim.world import approach

    tip = _tip(world.tree, name)
    start, d = approach(world.tree, world.cfg, tip)
    world.reset(np.tile(start, (world.batch, 1)))
    return tip, d * world.cfg.max_action


def _particle_depth(world, state: State) -> np.ndarray:
    """(B,) deepest penetration of a free particle into its env's capsule (metres, >= 0)."""
    from qgmg.sim.capsule import axis_vector, capsule_distance

    u = axis_vector(world.cfg.capsule_axis)
    free = ~world.tree.pinned
    out = []
    for b in range(len(state)):
        d = capsule_distance(state.pos[b][free], state.ee_pos[b], u, world.cfg.capsule_half_length)
        out.append(max(world.cfg.capsule_radius - d.min(), 0.0))
    return np.array(out)


def _piece_depth(world, state: State) -> np.ndarray:
    """(B,) deepest overlap of a body's piece of branch (its cylinder) with the capsule: the
    distance to the capsule's axis below capsule radius + the piece's contact radius."""
    from qgmg.sim.numpy_ref import NumpyWorld

    ref = NumpyWorld(world.tree, world.cfg, len(state))
    ref.set_state(state)
    u, q, _, _ = ref.fit()
    gap = ref._gaps(u, q, ref.ee)[0]
    return np.maximum(-gap.min(axis=1), 0.0)


def test_rest_is_an_exact_equilibrium(tiny):
    tiny.reset()
    for _ in range(50):
        flags = tiny.step(np.zeros((2, 3)))
    s = tiny.get_state()
    # gravity is balanced by the rest pose's prestress, in displacements from rest: bit for bit
    assert np.array_equal(s.pos, np.broadcast_to(tiny.tree.rest, s.pos.shape))
    assert not np.abs(s.vel).any() and not np.abs(s.vel_hist).any() and not flags.any()


@pytest.mark.parametrize("which", ["tiny", "local"])
def test_push_bends_branch_and_it_springs_back(which, request):
    world = request.getfixturevalue(which)
    tree = world.tree
    tip, push = _push_setup(world)
    b = world.batch
    branch = np.isin(tree.segment, [i for i, n in enumerate(tree.segment_names) if "branch0" in n])
    trunk = tree.branch == 0
    worst_particle = worst_piece = 0.0
    for _ in range(10):
        world.step(np.tile(push, (b, 1)))
        s = world.get_state()
        worst_particle = max(worst_particle, _particle_depth(world, s).max())
        worst_piece = max(worst_piece, _piece_depth(world, s).max())
    s = world.get_state()
    disp = np.linalg.norm(s.pos[0] - tree.rest, axis=-1)
    assert disp[branch].max() > 0.05, "the pushed branch must move more than 5 cm"
    assert disp[tip] > 0.05
    assert np.array_equal(s.pos[0][tree.pinned], tree.rest[tree.pinned]), "pinned base moved"
    assert disp[trunk].max() < 0.5 * disp[branch].max(), "the trunk is stiffer than the branch"
    assert worst_particle < PARTICLE_TOL, f"a particle ended a step {worst_particle:.2e} m inside"
    assert worst_piece < PIECE_TOL, f"a branch ended a step {worst_piece:.2e} m inside"
    for _ in range(10):  # pull the capsule back out, then let go
        world.step(np.tile(-push, (b, 1)))
    for _ in range(100):
        flags = world.step(np.zeros((b, 3)))
    s = world.get_state()
    back = np.linalg.norm(s.pos[0] - tree.rest, axis=-1)
    assert back.max() < 0.01, f"after release the tree is still {back.max():.3f} m from rest"
    assert not flags.any()


def test_capsule_never_ends_a_step_inside_the_tree(taichi):
    """Random max-speed pushes into random particles (trunk, branches, twigs), in and out."""
    from qgmg.sim.world import World, approach

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    rng = np.random.default_rng(3)
    picks = rng.choice(np.flatnonzero(~tree.pinned), size=6, replace=False)
    starts = [approach(tree, cfg.sim, int(p)) for p in picks]
    world = World(tree, cfg.sim, batch=len(picks))
    world.reset(np.stack([s for s, _ in starts]))
    dirs = np.stack([d for _, d in starts]) * cfg.sim.max_action
    for k in range(12):
        world.step(dirs * (1 if k < 8 else -1))
        s = world.get_state()
        assert _particle_depth(world, s).max() < PARTICLE_TOL
        assert _piece_depth(world, s).max() < PIECE_TOL
    assert not world.unstable().any()


def test_capsule_only_pushes(tiny):
    """A capsule resting against a branch and pulled away does not drag it along."""
    tip, push = _push_setup(tiny)
    for _ in range(5):
        tiny.step(np.tile(push, (2, 1)))
    before = tiny.get_state().pos[0, tip]
    tiny.step(np.tile(-push, (2, 1)))
    after = tiny.get_state().pos[0, tip]
    # moving away, the tip is not pulled along -push (it may only spring back toward rest)
    toward_rest = tiny.tree.rest[tip] - before
    moved = after - before
    assert np.dot(moved, toward_rest) >= -1e-6
    assert np.linalg.norm(moved - np.dot(moved, push) / np.dot(push, push) * push) < 0.05


def test_contact_force_pushes_along_the_push(tiny):
    _, push = _push_setup(tiny)
    tiny.step(np.zeros((2, 3)))
    assert np.abs(tiny.contact_force()).max() == 0.0  # not touching yet
    for _ in range(4):
        tiny.step(np.tile(push, (2, 1)))
    f = tiny.contact_force()[0]
    assert np.linalg.norm(f) > 0.1 and f @ push > 0.9 * np.linalg.norm(f) * np.linalg.norm(push)


def test_batch_independence(tiny):
    _, push = _push_setup(tiny)
    runs = []
    for pushed in (True, False):
        tiny.reset(np.tile(tiny.get_state().ee_pos[0], (2, 1)))
        traj = []
        for k in range(12):
            act = np.zeros((2, 3), np.float32)
            act[0] = push * (1 if k < 6 else -1)
            if pushed:
                act[1] = [0.02, -0.02, 0.01]
            tiny.step(act)
            traj.append(tiny.get_state().pos[0].copy())
        runs.append(np.array(traj))
    assert np.array_equal(runs[0], runs[1])


def test_determinism_and_get_set_round_trip(tiny):
    _, push = _push_setup(tiny)
    acts = [np.stack([push, -0.5 * push]) * (1 if k < 5 else -1) for k in range(10)]
    start = tiny.get_state()
    for a in acts[:4]:
        tiny.step(a)
    mid = tiny.get_state()
    for a in acts[4:]:
        tiny.step(a)
    end = tiny.get_state()
    # same inputs again from the start: identical
    tiny.set_state(start)
    for a in acts:
        tiny.step(a)
    again = tiny.get_state()
    # resume from the saved middle: identical to stepping on (no solver state outlives a step)
    tiny.set_state(mid)
    for a in acts[4:]:
        tiny.step(a)
    resumed = tiny.get_state()
    for name in ("pos", "vel", "ee_pos", "ee_hist", "vel_hist"):
        assert np.array_equal(getattr(again, name), getattr(end, name)), name
        assert np.array_equal(getattr(resumed, name), getattr(end, name)), name


def test_state_select_repeat_concat(tiny):
    tiny.reset()
    tiny.step(np.array([[0.01, 0, 0], [0, 0.01, 0]]))
    s = tiny.get_state()
    one = s.select(1)
    assert len(one) == 1 and np.array_equal(one.ee_pos[0], s.ee_pos[1])
    both = State.concat([s.select(0), one])
    assert np.array_equal(both.pos, s.pos) and np.array_equal(both.vel_hist, s.vel_hist)
    rep = one.repeat(2)
    assert len(rep) == 2 and np.array_equal(rep.pos[0], rep.pos[1])
    tiny.set_state(rep)
    tiny.step(np.zeros((2, 3)))
    r = tiny.get_state()
    assert np.array_equal(r.pos[0], r.pos[1])
    with pytest.raises(ValueError, match="batch of 1"):
        s.repeat(3)


def test_actions_clipped_and_histories_newest_first(tiny):
    cfg = tiny.cfg
    tiny.reset()
    e0 = tiny.get_state().ee_pos
    tiny.step(np.array([[1.0, -1.0, 0.001], [0, 0, 0]]))
    tiny.step(np.array([[0.0, 0.0, 0.002], [0, 0, 0]]))
    s = tiny.get_state()
    m = cfg.max_action
    np.testing.assert_allclose(s.ee_pos[0] - e0[0], [m, -m, 0.003], atol=1e-6)
    np.testing.assert_allclose(s.ee_hist[0, 0], [0, 0, 0.002 / cfg.dt], rtol=1e-5)
    np.testing.assert_allclose(s.ee_hist[0, 1], [m / cfg.dt, -m / cfg.dt, 0.02], rtol=1e-5)
    assert np.abs(s.ee_hist[0, 2:]).max() == 0 and np.abs(s.ee_hist[1]).max() == 0
    assert s.vel_hist.shape == (2, tiny.n_particles, cfg.velocity_history, 3)


def test_velocity_history_is_per_step_displacement(tiny):
    tip, push = _push_setup(tiny)
    before = tiny.get_state()
    tiny.step(np.tile(push, (2, 1)))
    tiny.step(np.tile(push, (2, 1)))
    after = tiny.get_state()
    mid_step = after.vel_hist[:, :, 1] * tiny.cfg.dt + before.pos
    np.testing.assert_allclose(
        after.vel_hist[:, :, 0] * tiny.cfg.dt + mid_step, after.pos, atol=2e-6
    )


def test_nonfinite_state_is_flagged_and_flags_are_sticky(tiny):
    from qgmg.sim.world import UNSTABLE_REASONS

    tiny.reset()
    s = tiny.get_state()
    s.vel[0, np.flatnonzero(~tiny.tree.pinned)[0]] = np.nan
    tiny.set_state(s)
    assert tiny.unstable().tolist() == [True, False]
    assert UNSTABLE_REASONS[tiny.unstable_reason()[0]] == "nonfinite"
    for _ in range(3):
        flags = tiny.step(np.zeros((2, 3)))
    assert flags.tolist() == [True, False], "the flag stays; the other env is unaffected"
    tiny.reset()
    assert not tiny.unstable().any() and (tiny.unstable_reason() == 0).all()


def test_genuine_blow_ups_are_flagged_with_their_reason(taichi):
    """An absurd time step (1 s control steps of 5 substeps: 40x the documented minimum) makes
    the solve diverge; ramming a branch at 10 m/s whips it past any plausible speed."""
    from qgmg.sim.world import UNSTABLE_REASONS, World, approach

    base = config.preset("tiny")
    tree = make_tree(base.tree)
    tip = _tip(tree)
    cases = {
        "absurd time step": dataclasses.replace(base.sim, dt=1.0, substeps=5),
        "ramming": dataclasses.replace(base.sim, dt=1.0, substeps=5, max_action=0.5),
    }
    for name, sim in cases.items():
        world = World(tree, sim, batch=1)
        start, d = approach(tree, sim, tip)
        world.reset(start[None])
        for _ in range(4):
            world.step((d * sim.max_action)[None])
        reason = UNSTABLE_REASONS[world.unstable_reason()[0]]
        assert reason in ("energy", "speed", "nonfinite"), (name, reason)


def test_hard_pushes_are_not_instabilities(taichi):
    """Contact squeeze is not a blow-up: a capsule driven 10 cm into the trunk at full speed
    presses hard (kN) and the tree carries it, unflagged and at balanced energy."""
    from qgmg.sim.world import World, approach

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    trunk = np.flatnonzero(tree.branch == 0)
    mid = int(trunk[np.argmin(np.abs(tree.rest[trunk, 2] - 0.5 * tree.rest[:, 2].max()))])
    start, d = approach(tree, cfg.sim, mid)
    world = World(tree, cfg.sim, batch=1)
    world.reset(start[None])
    for _ in range(6):
        world.step((d * cfg.sim.max_action)[None])
        e0, e1, work = world.last_energy()[0]
        assert e1 - e0 <= work + 0.05 * (e0 + abs(work)) + 1e-3, "energy came from nowhere"
    assert np.linalg.norm(world.contact_force()[0]) > 100.0
    assert not world.unstable().any()


def test_bad_input_raises_value_error(tiny):
    from qgmg.sim.world import World

    tiny.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 3\)"):
        tiny.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 3\)"):
        tiny.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        tiny.step(np.array([[np.nan, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="ee_pos must have shape"):
        tiny.reset(np.zeros((3, 3)))
    s = tiny.get_state()
    with pytest.raises(ValueError, match="state.pos must have shape"):
        tiny.set_state(s.select(0))  # B=1 into a B=2 world
    short = State(s.pos[:, :-1], s.vel[:, :-1], s.ee_pos, s.ee_hist, s.vel_hist[:, :-1])
    with pytest.raises(ValueError, match=r"state.pos must have shape \(2, "):
        tiny.set_state(short)
    with pytest.raises(ValueError, match="expects a State"):
        tiny.set_state(s.pos)
    with pytest.raises(ValueError, match="State.vel has shape"):
        State(s.pos, s.vel[:, :3], s.ee_pos, s.ee_hist, s.vel_hist)
    with pytest.raises(ValueError, match="batch must be an integer >= 1"):
        World(tiny.tree, tiny.cfg, batch=0)


def test_numpy_reference_matches_taichi(tiny):
    from qgmg.sim.numpy_ref import NumpyWorld

    ref = NumpyWorld(tiny.tree, tiny.cfg, 2)
    _, push = _push_setup(tiny)
    ref.set_state(tiny.get_state())
    for k in range(6):
        a = np.stack([push, [0.01, -0.01, 0.0]]) * (1 if k < 4 else -1)
        tiny.step(a)
        ref.step(a)
        np.testing.assert_allclose(tiny.last_energy()[:, 1], ref.last_energy[1], rtol=1e-3)
    got, want = tiny.get_state(), ref.get_state()
    assert np.abs(got.pos - tiny.tree.rest).max() > 0.02  # the comparison saw real motion
    np.testing.assert_allclose(got.pos, want.pos, atol=1e-5)
    np.testing.assert_allclose(got.vel_hist, want.vel_hist, atol=1e-4)
    np.testing.assert_array_equal(got.ee_pos, want.ee_pos)


def test_the_tree_and_push_pictures_and_the_push_figures(tmp_path, taichi):
    # What `qgmg show-tree` and `qgmg show-push` draw.
    from qgmg.sim.viz import plot_push, plot_tree, run_push

    cfg = config.preset("tiny")
    tree = make_tree(cfg.tree)
    run = run_push(tree, cfg.sim)
    for path in (
        plot_tree(tree, tmp_path / "tree.png"),
        plot_push(tree, cfg.sim, run, tmp_path / "push.png"),
    ):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert run.max_disp > 0.05 and run.residual < 0.01 and not run.unstable


_THREADS_SCRIPT = """
import sys, numpy as np
from qgmg import config
from qgmg.sim.runtime import init_taichi
init_taichi("cpu", 2)
from qgmg.sim.tree import make_tree
from qgmg.sim.world import World
cfg = config.preset("tiny")
w = World(make_tree(cfg.tree), cfg.sim, 4)
rng = np.random.default_rng(0)
for _ in range(5):
    w.step(rng.uniform(-0.02, 0.02, (4, 3)))
np.save(sys.argv[1], w.get_state().pos)
"""


def test_same_result_on_two_threads(tmp_path, taichi):
    """Envs run serially inside one parallel loop: the thread count cannot change a bit."""
    import subprocess
    import sys

    from qgmg.sim.world import World

    out = tmp_path / "pos.npy"
    subprocess.run([sys.executable, "-c", _THREADS_SCRIPT, str(out)], check=True, timeout=600)
    cfg = config.preset("tiny")
    w = World(make_tree(cfg.tree), cfg.sim, 4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        w.step(rng.uniform(-0.02, 0.02, (4, 3)))
    assert np.array_equal(np.load(out), w.get_state().pos)
