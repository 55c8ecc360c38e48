"""Config presets, overrides, validation and JSON round trips."""

import dataclasses
import json
import warnings

import pytest

from qgmg import config


def test_the_packages_docstring_names_every_preset_and_counts_them():
    doc = " ".join(config.__doc__.split())
    assert all(f"``{name}``" in doc for name in config.PRESETS)
    count = {3: "three", 4: "four", 5: "five", 6: "six"}[len(config.PRESETS)]
    assert f"all {count}" in doc


def test_paper_preset_holds_the_papers_numbers():
    cfg = config.preset("paper")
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


@pytest.mark.parametrize("name", config.PRESETS)
def test_every_preset_is_valid_and_round_trips_json(name, tmp_path):
    cfg = config.preset(name)
    assert cfg.preset == name
    path = tmp_path / "cfg.json"
    config.save(cfg, path)
    assert config.load(path) == cfg


def test_string_overrides_are_parsed_by_field_type():
    cfg = config.preset("tiny", ["sim.substeps=30", "model.bf16=false", "plan.gamma=0.9", "seed=7"])
    assert cfg.sim.substeps == 30 and cfg.model.bf16 is False
    assert cfg.plan.gamma == 0.9 and cfg.seed == 7
    assert isinstance(config.preset("tiny", {"sim.dt": 1}).sim.dt, float)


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
    with pytest.raises(config.ConfigError) as err:
        config.preset("tiny", [bad])
    for w in words:
        assert w in str(err.value)


def test_cross_field_constraints():
    with pytest.raises(config.ConfigError, match="t_window_min"):
        config.preset("tiny", {"queries.t_window_min": 11, "queries.t_window_max": 10})
    with pytest.raises(config.ConfigError, match="unknown preset"):
        config.preset("huge")


def test_config_is_frozen():
    cfg = config.preset("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sim.substeps = 3  # type: ignore[misc]


def test_load_rejects_unknown_keys(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text('{"sim": {"substepz": 3}}')
    with pytest.raises(config.ConfigError, match="substepz"):
        config.load(path)


# --------------------------------------------------------------------------------------------
# Values that passed or crashed before: NaN, misplaced keys, folders, a file's own preset
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("raw", ["nan", "NaN", "-nan"])
def test_nan_fails_the_range_check_naming_the_key(raw):
    with pytest.raises(config.ConfigError, match=r"sim\.dt=nan is not a number.*\[0\.0001, 1\.0\]"):
        config.preset("tiny", [f"sim.dt={raw}"])
    with pytest.raises(config.ConfigError, match=r"plan\.delta=nan"):
        config.preset("tiny", {"plan.delta": float("nan")})


def test_nan_and_infinity_in_a_config_file_are_refused(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text('{"preset": "tiny", "sim": {"mass_damping": NaN}}')  # json.loads accepts NaN
    with pytest.raises(config.ConfigError, match=r"cfg\.json: sim\.mass_damping=nan"):
        config.load(path)
    path.write_text('{"preset": "tiny", "sim": {"mass_damping": Infinity}}')
    with pytest.raises(config.ConfigError, match=r"sim\.mass_damping=inf is out of range"):
        config.load(path)
    with pytest.raises(config.ConfigError, match=r"sim\.gravity=-inf is out of range"):
        config.preset("tiny", ["sim.gravity=-inf"])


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
    with pytest.raises(config.ConfigError) as err:
        config.preset("tiny", bad)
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
    with pytest.raises(config.ConfigError) as err:
        config.from_dict(data)
    for w in words:
        assert w in str(err.value)


def test_load_of_a_folder_or_a_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(config.ConfigError, match="is a folder; expected a config JSON file"):
        config.load(tmp_path)
    with pytest.raises(config.ConfigError, match=r"nope\.json: cannot read it \(No such file"):
        config.load(tmp_path / "nope.json")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(config.ConfigError, match="not valid JSON"):
        config.load(tmp_path / "bin.json")


def test_a_config_file_starts_from_the_preset_it_names(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text('{"preset": "tiny", "sim": {"substeps": 30}}')
    cfg = config.load(path)
    assert cfg == config.preset("tiny", ["sim.substeps=30"])
    assert (
        cfg.tree.n_particles
        == config.preset("tiny").tree.n_particles
        != config.preset("paper").tree
    )
    # Without a preset it starts from the base the caller gives (the paper's by default).
    path.write_text('{"sim": {"substeps": 30}}')
    assert config.load(path) == config.preset("paper", ["sim.substeps=30"])
    assert config.load(path, base="local") == config.preset("local", ["sim.substeps=30"])
    # custom starts from the paper's values and keeps its name.
    custom = config.from_dict({"preset": "custom", "seed": 3})
    assert custom.preset == "custom" and custom.tree == config.preset("paper").tree


def _args(**kw):
    import argparse

    parser = argparse.ArgumentParser()
    config.add_arguments(parser)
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
    assert config.from_arguments(_args()) == config.preset("local")
    assert config.from_arguments(_args(config=str(tiny))) == config.preset("tiny", ["seed=5"])
    assert config.from_arguments(_args(config=str(tiny), preset="tiny")).preset == "tiny"
    assert config.from_arguments(_args(config=str(bare))) == config.preset("local", ["seed=5"])
    assert config.from_arguments(_args(config=str(bare), preset="tiny")) == config.preset(
        "tiny", ["seed=5"]
    )
    got = config.from_arguments(_args(config=str(tiny), set=["sim.substeps=30"]))
    assert got == config.preset("tiny", ["seed=5", "sim.substeps=30"])
    with pytest.raises(config.ConfigError, match="--preset local contradicts --config .*'tiny'"):
        config.from_arguments(_args(config=str(tiny), preset="local"))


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
    with pytest.raises(config.ConfigError, match=match):
        config.preset("tiny", bad)


def test_fields_that_agree_at_their_limits_pass():
    cfg = config.preset("tiny", ["plan.horizon=4", "plan.replan_every=4"])
    assert cfg.plan.replan_every == cfg.plan.horizon
    gaps = ["push.interactions.gap_min=0.05", "push.interactions.gap_max=0.05"]
    assert config.preset("tiny", gaps).push.interactions.gap_min == 0.05
    depths = {"push.queries.depth_min": 0.2, "push.queries.depth_max": 0.2}
    assert config.preset("tiny", depths).push.queries.depth_max == 0.2


@pytest.mark.parametrize("name", config.PRESETS)
def test_every_stream_has_its_own_count_and_the_plan_draws_train_and_test_only(name):
    from qgmg.pipeline import query_plan

    cfg = config.preset(name, {"queries.n_train_trajectories": 7, "queries.n_test_trajectories": 3})
    drawn: dict[str, list[int]] = {}
    for sid, payload in query_plan(cfg):
        assert sid.startswith(f"q-{payload['stream']}-")
        drawn.setdefault(payload["stream"], []).extend(payload["trajectory_ids"])
    assert drawn == {"train": list(range(7)), "test": list(range(3))}  # validation: never stored
    with pytest.raises(config.ConfigError, match=r"n_val_trajectories=0 is out of range"):
        config.preset(name, ["queries.n_val_trajectories=0"])


def test_an_old_runs_one_range_split_is_read_as_the_streams_counts():
    old = config.to_dict(config.preset("local"))
    q = old["queries"]
    del q["n_train_trajectories"], q["n_test_trajectories"]
    q["n_trajectories"], q["test_frac"] = 150, 0.34
    old["generator"]["keep_contact"] = True  # a key that is gone: read without it
    cfg = config.from_dict(old)
    assert (cfg.queries.n_train_trajectories, cfg.queries.n_test_trajectories) == (98, 52)
    for key in ("queries.test_frac=0.2", "queries.n_trajectories=9"):
        with pytest.raises(config.ConfigError, match="three seed streams"):
            config.preset("local", [key])
    with pytest.raises(config.ConfigError, match="generator\\+contact"):
        config.preset("local", ["generator.keep_contact=true"])


# --------------------------------------------------------------------------------------------
# The push section: one PushConfig per sampler, keys three deep; the keys it replaced
# --------------------------------------------------------------------------------------------


def test_push_keys_are_three_deep_and_checked_like_any_other():
    cfg = config.preset("tiny", ["push.queries.gap_max=0.05", "push.demo.across_axis=false"])
    assert cfg.push.queries.gap_max == 0.05 and cfg.push.demo.across_axis is False
    assert cfg.push.interactions == config.preset("tiny").push.interactions  # the others untouched
    assert config.preset("tiny", {"push.queries.max_tries": 3}).push.queries.max_tries == 3
    assert isinstance(config.preset("tiny", {"push.demo.gap_max": 1}).push.demo.gap_max, float)
    for bad, words in [
        ("push.queries.gap_max=2", ["push.queries.gap_max=2.0 is out of range", "[0.0, 1.0]"]),
        ("push.queries.pace=fast", ["push.queries.pace='fast'", "speed, depth"]),
        ("push.queries.nope=1", ["push.queries.nope", "push.queries has:", "gap_min"]),
        ("push.nope.gap_min=1", ["push.nope.gap_min", "push has: demo, interactions, queries"]),
        ("push.queries=1", ["'push.queries' is a section", "push.queries.gap_min=VALUE"]),
        ("push=1", ["'push' is a section", "push.interactions=VALUE"]),
        ("push.queries.gap_min.x=1", ["push.queries.gap_min is a single value", "not a section"]),
    ]:
        with pytest.raises(config.ConfigError) as err:
            config.preset("tiny", [bad])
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
    with pytest.raises(config.ConfigError, match=rf"config key '{old}' is gone: set {new}"):
        config.preset("tiny", [f"{old}=1"])
    with pytest.raises(config.ConfigError, match=rf"'{old}' is gone"):
        config.preset("tiny", {old: 1})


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
    assert config.from_dict(OLD_LAYOUT) == config.preset("local")
    path = tmp_path / "old.json"
    path.write_text(json.dumps({**OLD_LAYOUT, "queries": {"start_clearance_min": 0.02}}))
    moved = config.load(path).push.queries
    assert (moved.gap_min, moved.clearance) == (0.02, 0.01)  # the margin was half the gap
    path.write_text(json.dumps({"preset": "tiny", "graph": {"velocity_history": 3}}))
    assert config.load(path).sim.velocity_history == 3
    clash = {"preset": "tiny", "interactions": {"action_noise": 0.1}}
    clash["push"] = {"interactions": {"noise": 0.2}}
    with pytest.raises(config.ConfigError, match=r"interactions\.action_noise=0\.1 .* disagree"):
        config.from_dict(clash)
    with pytest.raises(config.ConfigError, match="sim.velocity_history"):
        config.from_dict({"sim": {"velocity_history": 5}, "graph": {"velocity_history": 4}})


def test_a_nested_section_round_trips_and_checks_alone():
    cfg = config.preset("tiny", ["push.demo.noise=0.001"])
    assert config.from_dict(json.loads(config.dumps(cfg))) == cfg
    push = config.section("push", {"demo": {"gap_max": 0.03}})
    assert push.demo.gap_max == 0.03 and push.queries == config.PushesConfig().queries
    with pytest.raises(config.ConfigError, match=r"push\.demo\.gap_max=2\.0 is out of range"):
        config.section("push", {"demo": {"gap_max": 2}})
    with pytest.raises(config.ConfigError, match=r"unknown config key push\.demo\.nope"):
        config.section("push", {"demo": {"nope": 1}})
    with pytest.raises(config.ConfigError, match=r"'push\.demo' must be an object"):
        config.section("push", {"demo": 3})
    with pytest.raises(config.ConfigError, match=r"push\.demo=3: push\.demo is a section"):
        config.from_dict({"push": {"demo": 3}})


# --------------------------------------------------------------------------------------------
# Renamed keys (issue 34): eval.n_timed -> eval.n_alone, stage2.seeds -> stage2.repeats
# --------------------------------------------------------------------------------------------

RENAMES = [("eval.n_timed", "eval.n_alone", 7), ("stage2.seeds", "stage2.repeats", 3)]


@pytest.mark.parametrize("old, new, value", RENAMES)
def test_a_renamed_key_still_works_and_says_where_it_went(old, new, value, tmp_path):
    want = config.preset("tiny", [f"{new}={value}"])
    with pytest.warns(config.RenamedKeyWarning, match=rf"'{old}' is now '{new}'.*{new}={value}"):
        assert config.preset("tiny", [f"{old}={value}"]) == want  # --set
    with pytest.warns(config.RenamedKeyWarning, match=rf"'{old}' is now '{new}'"):
        assert config.preset("tiny", {old: value}) == want  # a dict of overrides
    sec, key = old.split(".")
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"preset": "tiny", sec: {key: value}}))
    with pytest.warns(config.RenamedKeyWarning, match=rf"'{old}' is now '{new}'"):
        assert config.load(path) == want  # a config file
    with pytest.warns(config.RenamedKeyWarning):
        got = config.section(sec, {key: value})
    assert getattr(got, new.split(".")[1]) == value
    # The old name's value is parsed and checked as the new key's.
    with pytest.raises(config.ConfigError, match=rf"{old}='x': expected a value of type int"):
        config.preset("tiny", [f"{old}=x"])
    with (
        pytest.warns(config.RenamedKeyWarning),
        pytest.raises(config.ConfigError, match=rf"{new}=-1"),
    ):
        config.preset("tiny", [f"{old}=-1"])


@pytest.mark.parametrize("old, new, value", RENAMES)
def test_an_old_and_a_new_name_with_different_values_disagree(old, new, value):
    sec, key = old.split(".")
    with pytest.warns(config.RenamedKeyWarning), pytest.raises(config.ConfigError) as err:
        config.from_dict({"preset": "tiny", sec: {key: value, new.split(".")[1]: value + 1}})
    assert f"{old}={value} (an earlier name of {new}) and {new}={value + 1} disagree" in str(
        err.value
    )
    with (
        pytest.warns(config.RenamedKeyWarning),
        pytest.raises(config.ConfigError, match="disagree"),
    ):
        config.preset("tiny", [f"{new}={value + 1}", f"{old}={value}"])
    with pytest.warns(config.RenamedKeyWarning):  # the same value under both names is no conflict
        assert config.preset("tiny", {old: value, new: value}) == config.preset(
            "tiny", {new: value}
        )


def test_a_stored_config_of_an_older_qgmg_reads_in_todays_keys():
    from pathlib import Path

    run_json = Path(__file__).parent / "data" / "run_v2" / "run.json"
    old = json.loads(run_json.read_text())["config"]
    assert old["eval"]["n_timed"] == 100 and old["stage2"]["seeds"] == 1
    with pytest.warns(config.RenamedKeyWarning):
        cfg = config.from_dict(old)
    assert (cfg.eval.n_alone, cfg.stage2.repeats) == (100, 1)
    assert (
        "n_timed" not in config.to_dict(cfg)["eval"]
        and "seeds" not in config.to_dict(cfg)["stage2"]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # today's keys read without a word
        assert config.from_dict(config.to_dict(cfg)) == cfg


def _old_config() -> dict:
    """The tiny preset as a run.json of before the renames held it."""
    old = config.to_dict(config.preset("tiny"))
    old["stage2"]["seeds"] = old["stage2"].pop("repeats")
    old["eval"]["n_timed"] = old["eval"].pop("n_alone")
    return old


def _renamed_warnings(seen: list) -> list[str]:
    return [str(w.message) for w in seen if issubclass(w.category, config.RenamedKeyWarning)]


def test_an_old_run_warns_of_each_renamed_key_once_however_often_it_is_read(tmp_path):
    from qgmg.store import Run
    from qgmg.viewer import ViewError, load_episode

    uri = Run.create(str(tmp_path / "old"), _old_config(), seed=3).uri
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")  # Python's own once-per-line rule out of the way
        for _ in range(3):
            run = Run.open(uri)  # each read opens the run again, as each command does
            with pytest.raises(ViewError, match="no query"):
                load_episode(run, "test-0-1")  # the viewer reads the whole config first
            assert config.section("stage2", run.config["stage2"], source=run.uri).repeats == 1
            assert config.from_dict(run.config, source=run.uri).stage2.repeats == 1
    told = _renamed_warnings(seen)
    assert len(told) == 2 and all(m.startswith(f"{uri}: config key") for m in told)
    assert {m.split("'")[1] for m in told} == {"eval.n_timed", "stage2.seeds"}
    # Another run of the same config is another run: told again, once.
    other = Run.create(str(tmp_path / "other"), _old_config(), seed=3)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for _ in range(2):
            config.from_dict(other.config, source=other.uri)
            config.section("stage2", other.config["stage2"], source=other.uri)
    assert len(_renamed_warnings(seen)) == 2
    # A config given by hand (a file, --set) names no source: told every time.
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for _ in range(2):
            config.from_dict(_old_config())
    assert len(_renamed_warnings(seen)) == 4


def test_no_earlier_key_is_a_key_of_today():
    from qgmg.config import fields, migrate

    today = {
        f"{sec}.{f.name}" if sec else f.name for sec, _, f in fields.iter_fields(config.Config())
    }
    earlier = {*migrate.RENAMED, *migrate.MOVED, *migrate.GONE, *migrate.SPLIT_KEYS}
    assert not earlier & today
    assert set(migrate.RENAMED.values()) <= today


# --------------------------------------------------------------------------------------------
# Field comments: one line each, linked reasons that exist in docs/decisions.md
# --------------------------------------------------------------------------------------------


def test_every_decisions_link_of_the_config_names_an_entry_of_decisions_md():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "decisions.md").read_text()
    anchors = set(re.findall(r'<a id="([a-z0-9-]+)"></a>', doc))
    links = set()
    for name in ("schema.py", "presets.py"):
        links |= set(
            re.findall(r"decisions\.md#([a-z0-9-]+)", (root / "qgmg/config" / name).read_text())
        )
    assert links and links <= anchors, sorted(links - anchors)
    assert anchors <= links, f"entries no field links: {sorted(anchors - links)}"
