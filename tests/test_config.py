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


# --------------------------------------------------------------------------------------------
# Values that passed or crashed before: NaN, misplaced keys, folders, a file's own preset
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("raw", ["nan", "NaN", "-nan"])
def test_nan_fails_the_range_check_naming_the_key(raw):
    with pytest.raises(C.ConfigError, match=r"sim\.dt=nan is not a number.*\[0\.0001, 1\.0\]"):
        C.preset("tiny", [f"sim.dt={raw}"])
    with pytest.raises(C.ConfigError, match=r"plan\.delta=nan"):
        C.preset("tiny", {"plan.delta": float("nan")})


def test_nan_and_infinity_in_a_config_file_are_refused(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text('{"preset": "tiny", "sim": {"mass_damping": NaN}}')  # json.loads accepts NaN
    with pytest.raises(C.ConfigError, match=r"cfg\.json: sim\.mass_damping=nan"):
        C.load(path)
    path.write_text('{"preset": "tiny", "sim": {"mass_damping": Infinity}}')
    with pytest.raises(C.ConfigError, match=r"sim\.mass_damping=inf is out of range"):
        C.load(path)
    with pytest.raises(C.ConfigError, match=r"sim\.gravity=-inf is out of range"):
        C.preset("tiny", ["sim.gravity=-inf"])


@pytest.mark.parametrize(
    "bad, words",
    [
        (["seed.x=1"], ["'seed.x'", "seed is a single value", "seed=VALUE"]),
        (["preset.x=tiny"], ["'preset.x'", "single value"]),
        (["sim=3"], ["'sim' is a section", "sim.dt=VALUE"]),
        (["sim.dt.x=3"], ["'sim.dt.x'", "unknown config key"]),
    ],
)
def test_a_key_in_the_wrong_place_is_a_config_error(bad, words):
    with pytest.raises(C.ConfigError) as err:
        C.preset("tiny", bad)
    for w in words:
        assert w in str(err.value)


@pytest.mark.parametrize(
    "data, words",
    [
        ({"seed": {"a": 1}}, ["seed=", "single value, not an object"]),
        ({"sim": 3}, ["sim=3", "sim is a section"]),
        ({"sim": {"dt": {"x": 1}}}, ["sim.dt=", "expected a number"]),
        ({"nope": {"a": 1}}, ["'nope'", "sections are"]),
        ({"preset": "huge"}, ["preset='huge'", "paper, local, tiny, custom"]),
        ({"preset": 3}, ["preset=3"]),
    ],
)
def test_from_dict_refuses_misshapen_data_naming_the_key(data, words):
    with pytest.raises(C.ConfigError) as err:
        C.from_dict(data)
    for w in words:
        assert w in str(err.value)


def test_load_of_a_folder_or_a_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(C.ConfigError, match="is a folder; expected a config JSON file"):
        C.load(tmp_path)
    with pytest.raises(C.ConfigError, match=r"nope\.json: cannot read it \(No such file"):
        C.load(tmp_path / "nope.json")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(C.ConfigError, match="not valid JSON"):
        C.load(tmp_path / "bin.json")


def test_a_config_file_starts_from_the_preset_it_names(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text('{"preset": "tiny", "sim": {"substeps": 30}}')
    cfg = C.load(path)
    assert cfg == C.preset("tiny", ["sim.substeps=30"])
    assert cfg.tree.n_particles == C.preset("tiny").tree.n_particles != C.preset("paper").tree
    # Without a preset it starts from the base the caller gives (the paper's by default).
    path.write_text('{"sim": {"substeps": 30}}')
    assert C.load(path) == C.preset("paper", ["sim.substeps=30"])
    assert C.load(path, base="local") == C.preset("local", ["sim.substeps=30"])
    # custom starts from the paper's values and keeps its name.
    custom = C.from_dict({"preset": "custom", "seed": 3})
    assert custom.preset == "custom" and custom.tree == C.preset("paper").tree


def _args(**kw):
    import argparse

    parser = argparse.ArgumentParser()
    C.add_arguments(parser)
    argv = []
    for key, value in kw.items():
        for v in value if isinstance(value, list) else [value]:
            argv += [f"--{key}", v]
    return parser.parse_args(argv)


def test_config_and_preset_arguments_combine_or_refuse(tmp_path):
    tiny = tmp_path / "tiny.json"
    tiny.write_text('{"preset": "tiny", "seed": 5}')
    bare = tmp_path / "bare.json"
    bare.write_text('{"seed": 5}')
    assert C.from_arguments(_args()) == C.preset("local")
    assert C.from_arguments(_args(config=str(tiny))) == C.preset("tiny", ["seed=5"])
    assert C.from_arguments(_args(config=str(tiny), preset="tiny")).preset == "tiny"
    assert C.from_arguments(_args(config=str(bare))) == C.preset("local", ["seed=5"])
    assert C.from_arguments(_args(config=str(bare), preset="tiny")) == C.preset("tiny", ["seed=5"])
    got = C.from_arguments(_args(config=str(tiny), set=["sim.substeps=30"]))
    assert got == C.preset("tiny", ["seed=5", "sim.substeps=30"])
    with pytest.raises(C.ConfigError, match="--preset local contradicts --config .*'tiny'"):
        C.from_arguments(_args(config=str(tiny), preset="local"))


# --------------------------------------------------------------------------------------------
# Fields that must agree
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad, match",
    [
        (["queries.n_trajectories=1"], "at least one test and one training trajectory"),
        (["queries.test_frac=0.0"], r"holds out 0 trajectories"),
        (["queries.test_frac=0.9"], r"n_trajectories=2 holds out 2 trajectories"),
        (["plan.horizon=3"], r"plan\.replan_every=4 must be <= plan\.horizon=3"),
        (["interactions.start_gap_min=0.09"], "start_gap_min must be <= interactions.start_gap"),
        (["interactions.push_speed_min=0.6", "interactions.push_speed_max=0.5"], "push_speed_min"),
    ],
)
def test_fields_that_must_agree_are_checked_together(bad, match):
    with pytest.raises(C.ConfigError, match=match):
        C.preset("tiny", bad)


def test_fields_that_agree_at_their_limits_pass():
    cfg = C.preset("tiny", ["plan.horizon=4", "plan.replan_every=4"])
    assert cfg.plan.replan_every == cfg.plan.horizon
    gaps = ["interactions.start_gap_min=0.05", "interactions.start_gap_max=0.05"]
    assert C.preset("tiny", gaps).interactions.start_gap_min == 0.05


@pytest.mark.parametrize("name", C.PRESETS)
def test_validate_holds_out_the_trajectories_the_split_holds_out(name):
    from qgmg.pipeline import split_of

    for n, frac in [(2, 0.25), (2, 0.5), (3, 0.1), (45, 0.4), (1100, 0.1), (10, 0.9)]:
        cfg = C.preset(name, {"queries.n_trajectories": n, "queries.test_frac": frac})
        split = list(split_of(cfg).values())
        assert split.count("test") == C.n_test_trajectories(cfg.queries) >= 1
        assert split.count("train") >= 1
