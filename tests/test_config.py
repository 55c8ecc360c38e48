"""Config presets, overrides, validation and JSON round trips."""

import dataclasses

import pytest

from qgmg import config as C


def test_paper_preset_holds_the_papers_numbers():
    cfg = C.preset("paper")
    assert cfg.tree.n_particles == 1317 and cfg.tree.n_segments == 8
    assert cfg.graph.n_full_vertices == 227
    assert (cfg.model.latent, cfg.model.mp_steps) == (128, 10)
    assert (cfg.plan.horizon, cfg.plan.samples, cfg.plan.replan_every) == (32, 64, 4)
    assert (cfg.plan.iters_first, cfg.plan.iters_after, cfg.plan.gamma) == (5, 3, 0.95)
    assert cfg.plan.noise_var == pytest.approx(3.6e-5)
    assert (cfg.stage1.popsize, cfg.stage1.mean0, cfg.stage1.w_dyn) == (20, 0.7, 0.005)
    assert (cfg.generator.diffusion_steps, cfg.generator.batch) == (100, 64)
    assert cfg.interactions.n_interactions == 600_000
    assert (cfg.queries.t_window_min, cfg.queries.t_window_max) == (24, 72)


@pytest.mark.parametrize("name", C.PRESETS)
def test_every_preset_is_valid_and_round_trips_json(name, tmp_path):
    cfg = C.preset(name)
    assert cfg.preset == name
    path = tmp_path / "cfg.json"
    C.save(cfg, path)
    assert C.load(path) == cfg


def test_string_overrides_are_parsed_by_field_type():
    cfg = C.preset("tiny", ["sim.substeps=30", "model.bf16=false", "plan.gamma=0.9", "seed=7"])
    assert cfg.sim.substeps == 30 and cfg.model.bf16 is False
    assert cfg.plan.gamma == 0.9 and cfg.seed == 7
    assert isinstance(C.preset("tiny", {"sim.dt": 1}).sim.dt, float)


@pytest.mark.parametrize(
    "bad, words",
    [
        ("sim.substeps=0", ["sim.substeps", "[1, 1000]"]),
        ("sim.nope=1", ["sim.nope", "substeps"]),
        ("nope.x=1", ["nope.x", "sections"]),
        ("sim.substeps=abc", ["sim.substeps", "int"]),
        ("sim.arch=tpu", ["sim.arch", "cpu"]),
        ("model.bf16=maybe", ["model.bf16", "bool"]),
        ("substeps", ["section.key=value"]),
    ],
)
def test_bad_overrides_name_the_key_and_the_allowed_values(bad, words):
    with pytest.raises(C.ConfigError) as err:
        C.preset("tiny", [bad])
    for w in words:
        assert w in str(err.value)


def test_cross_field_constraints():
    with pytest.raises(C.ConfigError, match="t_window_min"):
        C.preset("tiny", {"queries.t_window_min": 11, "queries.t_window_max": 10})
    with pytest.raises(C.ConfigError, match="unknown preset"):
        C.preset("huge")


def test_config_is_frozen():
    cfg = C.preset("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sim.substeps = 3  # type: ignore[misc]


def test_load_rejects_unknown_keys(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text('{"sim": {"substepz": 3}}')
    with pytest.raises(C.ConfigError, match="substepz"):
        C.load(path)
