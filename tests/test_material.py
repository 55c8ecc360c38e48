"""The material: a tree of wood behaves as its modulus, density and radii say, not as the solver's
knobs say. Beam theory on straight rods, r^4 bending stiffness, frequency invariance across
substeps, iterations and presets, damping as configured, spring-back, and the modes picture."""

import numpy as np
import pytest

from qgmg import config
from qgmg.sim.modes import fit_damped_sine, natural_frequencies, release, tip_stiffness
from qgmg.sim.tree import make_rod, make_tree


def _rod_cfg(**over):
    return config.preset("tiny", {"sim.gravity": 0.0, **{f"sim.{k}": v for k, v in over.items()}})


def _free_length(rod) -> float:
    """Cantilever length: from the last pinned slice (the rod is elastic down to its centre)
    to the top slice."""
    z = rod.slice_center[:, 2]
    return float(z.max() - z[int(np.unique(rod.slice_of[rod.pinned]).max())])


def test_fit_recovers_a_damped_sine():
    rng = np.random.default_rng(0)
    t = np.arange(0, 4, 0.05)
    f, zeta = 1.7, 0.12
    wd = 2 * np.pi * f
    sigma = zeta * wd / np.sqrt(1 - zeta**2)
    x = 0.08 * np.exp(-sigma * t) * np.cos(wd * t + 0.3) + 0.002
    fit = fit_damped_sine(t, x + rng.normal(0, 2e-4, t.shape))
    assert fit.freq_hz == pytest.approx(f, rel=0.01)
    assert fit.damping_ratio == pytest.approx(zeta, abs=0.01)
    assert fit.amplitude == pytest.approx(0.08, rel=0.05) and fit.rms < 5e-4
    np.testing.assert_allclose(fit(t), x, atol=2e-3)


def test_fit_refuses_what_does_not_oscillate():
    t = np.arange(0, 2, 0.05)
    with pytest.raises(ValueError, match="does not oscillate"):
        fit_damped_sine(t, np.exp(-t))
    with pytest.raises(ValueError, match="NaN"):
        fit_damped_sine(t, np.where(t > 1, np.nan, np.cos(t)))


def test_rod_is_a_beam(taichi):
    """A straight rod's tip stiffness is 3 E I / L^3 and its first mode 0.56 sqrt(EI / rho A)
    / L^2 (Euler-Bernoulli), to the discretisation's few percent."""
    cfg = _rod_cfg()
    r = 0.012
    rod = make_rod(cfg.tree, 0.6, r, 0.03)
    length = _free_length(rod)
    e, rho = cfg.sim.youngs_modulus, cfg.sim.density
    beam_k = 3 * e * np.pi * r**4 / 4 / length**3
    assert tip_stiffness(rod, cfg.sim, hold_s=2.5) == pytest.approx(beam_k, rel=0.05)
    beam_f = 1.875**2 / (2 * np.pi) * np.sqrt(e * r**2 / 4 / rho) / length**2
    assert natural_frequencies(rod, cfg.sim, 1)[0] == pytest.approx(beam_f, rel=0.03)


def test_bending_stiffness_goes_with_the_fourth_power_of_the_radius(taichi):
    cfg = _rod_cfg()
    k = [tip_stiffness(make_rod(cfg.tree, 0.6, r, 0.03), cfg.sim, hold_s=2.5) for r in (0.01, 0.02)]
    assert 16 * 0.7 < k[1] / k[0] < 16 * 1.3


def test_release_shows_the_modal_frequency_and_the_configured_damping(taichi):
    """On a rod, the release's frequency is the modal analysis' and its damping ratio the
    Rayleigh damping's plus backward Euler's pi f h: the material is what the config says."""
    for over in ({}, {"mass_damping": 0.0, "stiffness_damping": 0.0}):
        cfg = _rod_cfg(substeps=20, **over)
        rod = make_rod(cfg.tree, 0.6, 0.012, 0.03)
        f_modal = natural_frequencies(rod, cfg.sim, 1)[0]
        tip = int(np.argmax(rod.rest[:, 2]))
        run = release(rod, cfg.sim, particle=tip, push=0.04, hold_s=1.0, record_s=3.0)
        w = 2 * np.pi * f_modal
        sim = cfg.sim
        zeta = sim.mass_damping / (2 * w) + sim.stiffness_damping * w / 2
        zeta += w * sim.dt / sim.substeps / 2
        assert run.fit.freq_hz == pytest.approx(f_modal, rel=0.02), over
        assert run.fit.damping_ratio == pytest.approx(zeta, abs=0.01), over
        assert not run.unstable


def test_frequency_does_not_depend_on_substeps_or_iterations(taichi):
    """The tree's first mode after a release of the trunk's top, at 10 and 40 substeps and 1 and
    3 iterations: one material, one frequency (a short trace)."""
    freqs = []
    for substeps, iterations in ((10, 1), (40, 1), (10, 3)):
        cfg = config.preset("tiny", {"sim.substeps": substeps, "sim.solver_iterations": iterations})
        tree = make_tree(cfg.tree)
        trunk = np.flatnonzero(tree.branch == 0)
        top = int(trunk[np.argmax(tree.rest[trunk, 2])])
        run = release(tree, cfg.sim, particle=top, hold_s=1.0, record_s=2.0)
        assert not run.unstable
        freqs.append(run.fit.freq_hz)
    assert (max(freqs) - min(freqs)) / np.mean(freqs) < 0.03, freqs
    assert 1.0 < np.mean(freqs) < 4.0, "a sapling-like first mode"


def test_local_and_paper_are_the_same_tree():
    """Same skeleton and material, other particle counts: the same natural frequencies."""
    f = [
        natural_frequencies(make_tree(config.preset(p).tree), config.preset(p).sim, 3)
        for p in ("local", "paper")
    ]
    np.testing.assert_allclose(f[0], f[1], rtol=0.1)
    assert 1.0 < f[1][0] < 4.0


def test_release_springs_back(taichi):
    cfg = config.preset("tiny")
    run = release(make_tree(cfg.tree), cfg.sim, hold_s=1.0, record_s=3.0)
    assert run.pushed > 0.07 and not run.unstable
    assert run.residual < 0.01, f"still {run.residual:.3f} m from rest after the release"
    assert abs(run.trace[-10:]).max() < 0.2 * run.pushed


def test_modes_picture_plots_the_trace_and_fit_it_was_given(taichi, tmp_path):
    from qgmg.sim.viz import plot_modes

    cfg = config.preset("tiny")
    run = release(make_tree(cfg.tree), cfg.sim, hold_s=0.5, record_s=2.0)
    drawn = plot_modes(run, tmp_path / "modes.png")
    assert drawn.path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_allclose(drawn.trace[:, 0], run.time)
    np.testing.assert_allclose(drawn.trace[:, 1], 1e3 * run.trace, rtol=1e-6)
    np.testing.assert_allclose(drawn.fit[:, 1], 1e3 * run.fit(drawn.fit[:, 0]), rtol=1e-6)
    assert f"{run.fit.freq_hz:.3f} Hz" in drawn.title
    assert f"damping ratio {run.fit.damping_ratio:.3f}" in drawn.title


def test_show_modes_command_writes_a_png(tmp_path):
    from qgmg.cli import main

    out = tmp_path / "modes.png"
    argv = ["show-modes", "--preset", "tiny", "--seconds", "2", "--out", str(out)]
    assert main(argv) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
