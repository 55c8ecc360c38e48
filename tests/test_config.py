"""Config presets, overrides, validation and JSON round trips."""

import dataclasses
import json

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
        ({"preset": "huge"}, ["preset='huge'", "paper, local, local-large, tiny, custom"]),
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
        (["plan.horizon=3"], r"plan\.replan_every=4 must be <= plan\.horizon=3"),
        (["generator.sample_steps=21"], r"sample_steps=21 must be <= generator\.diffusion_st"),
        (["push.interactions.gap_min=0.09"], r"push\.interactions\.gap_min must be <= push\.in"),
        (["push.queries.gap_min=0.09"], r"push\.queries\.gap_min must be <= push\.queries\.gap"),
        (["push.demo.gap_max=0.01"], r"push\.demo\.gap_min must be <= push\.demo\.gap_max"),
        (["push.interactions.speed_min=0.6", "push.interactions.speed_max=0.5"], "speed_min"),
        (["push.queries.depth_min=0.4"], r"push\.queries\.depth_min must be <= push\.queries\.de"),
    ],
)
def test_fields_that_must_agree_are_checked_together(bad, match):
    with pytest.raises(C.ConfigError, match=match):
        C.preset("tiny", bad)


def test_fields_that_agree_at_their_limits_pass():
    cfg = C.preset("tiny", ["plan.horizon=4", "plan.replan_every=4"])
    assert cfg.plan.replan_every == cfg.plan.horizon
    gaps = ["push.interactions.gap_min=0.05", "push.interactions.gap_max=0.05"]
    assert C.preset("tiny", gaps).push.interactions.gap_min == 0.05
    depths = {"push.queries.depth_min": 0.2, "push.queries.depth_max": 0.2}
    assert C.preset("tiny", depths).push.queries.depth_max == 0.2


@pytest.mark.parametrize("name", C.PRESETS)
def test_every_stream_has_its_own_count_and_the_plan_draws_train_and_test_only(name):
    from qgmg.pipeline import query_plan

    cfg = C.preset(name, {"queries.n_train_trajectories": 7, "queries.n_test_trajectories": 3})
    drawn: dict[str, list[int]] = {}
    for sid, payload in query_plan(cfg):
        assert sid.startswith(f"q-{payload['stream']}-")
        drawn.setdefault(payload["stream"], []).extend(payload["trajectory_ids"])
    assert drawn == {"train": list(range(7)), "test": list(range(3))}  # validation: never stored
    with pytest.raises(C.ConfigError, match=r"n_val_trajectories=0 is out of range"):
        C.preset(name, ["queries.n_val_trajectories=0"])


def test_an_old_runs_one_range_split_is_read_as_the_streams_counts():
    old = C.to_dict(C.preset("local"))
    q = old["queries"]
    del q["n_train_trajectories"], q["n_test_trajectories"]
    q["n_trajectories"], q["test_frac"] = 150, 0.34
    old["generator"]["keep_contact"] = True  # a key that is gone: read without it
    cfg = C.from_dict(old)
    assert (cfg.queries.n_train_trajectories, cfg.queries.n_test_trajectories) == (98, 52)
    for key in ("queries.test_frac=0.2", "queries.n_trajectories=9"):
        with pytest.raises(C.ConfigError, match="three seed streams"):
            C.preset("local", [key])
    with pytest.raises(C.ConfigError, match="generator\\+contact"):
        C.preset("local", ["generator.keep_contact=true"])


# --------------------------------------------------------------------------------------------
# The push section: one PushConfig per sampler, keys three deep; the keys it replaced
# --------------------------------------------------------------------------------------------


def test_push_keys_are_three_deep_and_checked_like_any_other():
    cfg = C.preset("tiny", ["push.queries.gap_max=0.05", "push.demo.across_axis=false"])
    assert cfg.push.queries.gap_max == 0.05 and cfg.push.demo.across_axis is False
    assert cfg.push.interactions == C.preset("tiny").push.interactions  # the others untouched
    assert C.preset("tiny", {"push.queries.max_tries": 3}).push.queries.max_tries == 3
    assert isinstance(C.preset("tiny", {"push.demo.gap_max": 1}).push.demo.gap_max, float)
    for bad, words in [
        ("push.queries.gap_max=2", ["push.queries.gap_max=2.0 is out of range", "[0.0, 1.0]"]),
        ("push.queries.pace=fast", ["push.queries.pace='fast'", "speed, depth"]),
        ("push.queries.nope=1", ["push.queries.nope", "push.queries has:", "gap_min"]),
        ("push.nope.gap_min=1", ["push.nope.gap_min", "push has: demo, interactions, queries"]),
        ("push.queries=1", ["'push.queries' is a section", "push.queries.gap_min=VALUE"]),
        ("push=1", ["'push' is a section", "push.interactions=VALUE"]),
        ("push.queries.gap_min.x=1", ["push.queries.gap_min is a single value", "not a section"]),
    ]:
        with pytest.raises(C.ConfigError) as err:
            C.preset("tiny", [bad])
        for w in words:
            assert w in str(err.value), (bad, str(err.value))


@pytest.mark.parametrize(
    "old, new",
    [
        ("interactions.start_gap_min", "push.interactions.gap_min"),
        ("interactions.start_clearance", "push.interactions.clearance"),
        ("interactions.push_speed_max", "push.interactions.speed_max"),
        ("interactions.action_noise", "push.interactions.noise"),
        ("interactions.max_start_tries", "push.interactions.max_tries"),
        ("queries.start_clearance_min", "push.queries.gap_min and push.queries.clearance"),
        ("queries.push_distance_max", "push.queries.depth_max"),
        ("queries.approach_speed", "push.queries.approach_speed"),
        ("queries.push_turn_deg", "push.queries.turn_deg"),
        ("plan.demo_clearance", "push.demo.gap_min and push.demo.gap_max"),
        ("plan.demo_push_speed", "push.demo.speed_min and push.demo.speed_max"),
        ("graph.velocity_history", "sim.velocity_history"),
    ],
)
def test_an_override_of_a_moved_key_names_its_new_key(old, new):
    with pytest.raises(C.ConfigError, match=rf"config key '{old}' is gone: set {new}"):
        C.preset("tiny", [f"{old}=1"])
    with pytest.raises(C.ConfigError, match=rf"'{old}' is gone"):
        C.preset("tiny", {old: 1})


# The push and velocity-history keys as the previous layout wrote them (the local preset's
# values), e.g. in a checkpoint's config: they read as today's keys.
OLD_LAYOUT = {
    "preset": "local",
    "graph": {"velocity_history": 5},
    "interactions": {
        "start_gap_min": 0.005,
        "start_gap_max": 0.08,
        "start_clearance": 0.003,
        "max_start_tries": 200,
        "approach_speed": 0.5,
        "push_speed_min": 0.1,
        "push_speed_max": 1.0,
        "push_turn_deg": 45.0,
        "release_prob": 0.5,
        "release_after_min": 0.4,
        "action_noise": 0.004,
    },
    "plan": {"demo_clearance": 0.02, "demo_push_speed": 0.5},
    "queries": {
        "start_clearance_min": 0.005,
        "start_clearance_max": 0.03,
        "approach_speed": 1.0,
        "push_distance_min": 0.05,
        "push_distance_max": 0.2,
        "push_turn_deg": 30.0,
        "max_start_tries": 200,
    },
}


def test_a_config_file_in_the_previous_layout_reads_as_the_same_config(tmp_path):
    assert C.from_dict(OLD_LAYOUT) == C.preset("local")
    path = tmp_path / "old.json"
    path.write_text(json.dumps({**OLD_LAYOUT, "queries": {"start_clearance_min": 0.02}}))
    moved = C.load(path).push.queries
    assert (moved.gap_min, moved.clearance) == (0.02, 0.01)  # the margin was half the gap
    path.write_text(json.dumps({"preset": "tiny", "graph": {"velocity_history": 3}}))
    assert C.load(path).sim.velocity_history == 3
    clash = {"preset": "tiny", "interactions": {"action_noise": 0.1}}
    clash["push"] = {"interactions": {"noise": 0.2}}
    with pytest.raises(C.ConfigError, match=r"interactions\.action_noise=0\.1 .* disagree"):
        C.from_dict(clash)
    with pytest.raises(C.ConfigError, match="sim.velocity_history"):
        C.from_dict({"sim": {"velocity_history": 5}, "graph": {"velocity_history": 4}})


def test_a_nested_section_round_trips_and_checks_alone():
    cfg = C.preset("tiny", ["push.demo.noise=0.001"])
    assert C.from_dict(json.loads(C.dumps(cfg))) == cfg
    push = C.section("push", {"demo": {"gap_max": 0.03}})
    assert push.demo.gap_max == 0.03 and push.queries == C.PushesConfig().queries
    with pytest.raises(C.ConfigError, match=r"push\.demo\.gap_max=2\.0 is out of range"):
        C.section("push", {"demo": {"gap_max": 2}})
    with pytest.raises(C.ConfigError, match=r"unknown config key push\.demo\.nope"):
        C.section("push", {"demo": {"nope": 1}})
    with pytest.raises(C.ConfigError, match=r"'push\.demo' must be an object"):
        C.section("push", {"demo": 3})
    with pytest.raises(C.ConfigError, match=r"push\.demo=3: push\.demo is a section"):
        C.from_dict({"push": {"demo": 3}})
