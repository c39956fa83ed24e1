"""Config: the defaults of docs/paper.md, presets, precedence, and errors that name the key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from common import config as cfgmod
from common.config import Config, ConfigError, WorldConfig


def test_defaults_are_the_paper_numbers() -> None:
    c = Config()
    assert (c.world.arena_side_m, c.world.target_side_m, c.world.robot_length_m) == (10.0, 0.6, 0.5)
    assert c.world.target_radius_m + c.world.robot_radius_m == pytest.approx(0.55)
    assert (c.world.forward_step_m, c.world.turn_step_deg, c.world.max_steps) == (0.15, 15.0, 1000)
    assert (c.world.max_collisions, c.world.image_px, c.world.frame_stack) == (5, 64, 4)
    assert (c.reward.free_step, c.reward.obstacle_collision, c.reward.robot_collision) == (
        0.03,
        -3.0,
        -5.0,
    )
    assert (c.reward.success_bonus, c.reward.mix_p, c.reward.t_max_steps) == (120.0, 0.7, 200)
    assert (c.replay.capacity_transitions, c.replay.min_size_transitions) == (400_000, 50_000)
    assert (c.learner.batch_size, c.learner.gamma, c.learner.target_sync_updates) == (
        32,
        0.99,
        10_000,
    )
    assert (c.exploration.epsilon_start, c.exploration.epsilon_end) == (1.0, 0.1)
    assert c.exploration.epsilon_decay_steps == 800_000


@pytest.mark.parametrize(
    "name,robots", [("paper-2", 2), ("paper-3", 3), ("paper-4", 4), ("smoke", 1)]
)
def test_presets_load(name: str, robots: int) -> None:
    c = cfgmod.load(preset=name)
    assert c.world.num_robots == robots
    assert c.run.name == name


def test_paper_presets_change_nothing_but_the_robot_count() -> None:
    for n in (2, 3, 4):
        c = cfgmod.load(preset=f"paper-{n}")
        assert c.world == WorldConfig(num_robots=n)
        assert (c.reward, c.replay, c.learner, c.exploration) == (
            Config().reward, Config().replay, Config().learner, Config().exploration
        )  # fmt: skip


# docs/paper.md §6: Table 1 and Fig. 6 (2, 3, 4 robots x three networks), Fig. 7 (3 robots,
# one stream)
TABLE1 = [(n, v) for n in (2, 3, 4) for v in ("tfdqn", "tfddqn", "tfdueling")]
EXPERIMENTS = [*TABLE1, (3, "tdueling"), (3, "fdueling")]


def test_every_experiment_of_the_paper_has_a_preset() -> None:
    experiments = {f"paper-{n}-{variant}" for n, variant in EXPERIMENTS}
    paper = {name for name in cfgmod.preset_names() if name.startswith("paper-")}
    future = {f"paper-{n}-tfdueling-per" for n in (2, 3, 4)}  # the paper's future work (§7)
    fast = {f"paper-{n}-tfdueling-fast" for n in (2, 3, 4)}  # smoke's winning additions
    assert paper == experiments | future | fast | {"paper-2", "paper-3", "paper-4"}


@pytest.mark.parametrize("robots", [2, 3, 4])
def test_fast_presets_add_only_the_data_efficient_knobs(robots: int) -> None:
    name = f"paper-{robots}-tfdueling-fast"
    c = cfgmod.load(preset=name)
    base = cfgmod.load(preset=f"paper-{robots}-tfdueling")
    learner = dataclasses.replace(base.learner, n_step=3, augment="shift", augment_pad_px=2)
    run = dataclasses.replace(base.run, name=name)
    assert c == dataclasses.replace(base, run=run, learner=learner)


@pytest.mark.parametrize("robots", [2, 3, 4])
def test_future_work_presets_add_only_prioritised_replay_and_3_step_returns(robots: int) -> None:
    name = f"paper-{robots}-tfdueling-per"
    c = cfgmod.load(preset=name)
    base = cfgmod.load(preset=f"paper-{robots}-tfdueling")
    assert c == dataclasses.replace(
        base,
        run=dataclasses.replace(base.run, name=name),
        replay=dataclasses.replace(base.replay, sampler="prioritized"),
        learner=dataclasses.replace(base.learner, n_step=3),
    )


@pytest.mark.parametrize("robots,variant", EXPERIMENTS)
def test_experiment_presets_differ_from_paper_n_only_in_name_and_variant(
    robots: int, variant: str
) -> None:
    name = f"paper-{robots}-{variant}"
    c = cfgmod.load(preset=name)
    assert (c.run.name, c.world.num_robots, c.learner.variant) == (name, robots, variant)
    base = cfgmod.load(preset=f"paper-{robots}")
    assert c == dataclasses.replace(
        base,
        run=dataclasses.replace(base.run, name=name),
        learner=dataclasses.replace(base.learner, variant=c.learner.variant),
    )
    assert cfgmod.read_preset_text(name).startswith("# ")  # says which experiment it is


def test_smoke_preset_is_small() -> None:
    c = cfgmod.load(preset="smoke")
    assert c.world.arena_side_m < 10 and c.world.num_rock_heaps < 6
    assert c.replay.capacity_transitions <= 50_000 and c.replay.min_size_transitions <= 1_000


def test_precedence_defaults_file_set(tmp_path: Path) -> None:
    f = tmp_path / "run.toml"
    f.write_text("[world]\nnum_robots = 3\nmax_steps = 300\n")
    c = cfgmod.load(config_file=f, overrides=["world.num_robots=4"])
    assert c.world.num_robots == 4  # --set beats the file
    assert c.world.max_steps == 300  # the file beats the default
    assert c.world.arena_side_m == 10.0  # the default stands
    assert cfgmod.load(preset="paper-2", overrides=["world.num_robots=3"]).world.num_robots == 3


def test_set_parses_toml_values_and_bare_strings() -> None:
    c = cfgmod.load(
        overrides=["learner.variant=tdueling", "world.arena_side_m=8", "run.name='x-1'"]
    )
    assert c.learner.variant == "tdueling"
    assert c.world.arena_side_m == 8.0 and isinstance(c.world.arena_side_m, float)
    assert c.run.name == "x-1"
    assert cfgmod.load(
        overrides=["world.redraw_targets_each_episode=true"]
    ).world.redraw_targets_each_episode


@pytest.mark.parametrize(
    "override,words",
    [
        ("world.num_robot=3", ["world.num_robot", "--set", "num_robots"]),
        ("wrld.num_robots=3", ["[wrld]", "world"]),
        ("world.num_robots=three", ["world.num_robots", "integer", "'three'"]),
        ("world.num_robots=2.5", ["world.num_robots", "integer"]),
        ("world.num_robots=9", ["world.num_robots", "between 1 and 8"]),
        ("world.num_robots=0", ["world.num_robots", "between 1 and 8"]),
        ("world.redraw_targets_each_episode=1", ["redraw_targets_each_episode", "true or false"]),
        ("learner.variant=dueling", ["learner.variant", "'tfdueling'"]),
        ("world.arena_side_m=-1", ["world.arena_side_m", "> 0"]),
        ("actor.step_nice=20", ["actor.step_nice", "between 0 and 19"]),
        ("num_robots=3", ["section.key=value"]),
        ("world.num_robots", ["section.key=value"]),
    ],
)
def test_bad_override_names_the_key(override: str, words: list[str]) -> None:
    with pytest.raises(ConfigError) as err:
        cfgmod.load(overrides=[override])
    for word in words:
        assert word in str(err.value)


def test_bad_file_names_file_and_key(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[world]\nnum_robots = 'two'\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*world\.num_robots.*integer"):
        cfgmod.load(config_file=f)
    f.write_text("[world\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        cfgmod.load(config_file=f)
    with pytest.raises(ConfigError, match="cannot read config file"):
        cfgmod.load(config_file=tmp_path / "missing.toml")
    f.write_text("world = 3\n")
    with pytest.raises(ConfigError, match=r"\[world\] must be a table"):
        cfgmod.load(config_file=f)


def test_unknown_preset_lists_the_known_ones() -> None:
    with pytest.raises(
        ConfigError,
        match=r"unknown preset 'paper-9'; available: paper-2, paper-2-tfddqn, .*, smoke",
    ):
        cfgmod.load(preset="paper-9")


def test_preset_and_file_together_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not both"):
        cfgmod.load(preset="smoke", config_file=tmp_path / "x.toml")


def test_keyword_construction_checks_types_too() -> None:
    with pytest.raises(ConfigError, match="world.seed: expected an integer"):
        WorldConfig(seed="1")  # type: ignore[arg-type]
    assert WorldConfig(arena_side_m=8).arena_side_m == 8.0


def test_shown_config_loads_back_unchanged(tmp_path: Path) -> None:
    c = cfgmod.load(preset="smoke", overrides=["learner.variant=fdueling"])
    f = tmp_path / "resolved.toml"
    f.write_text(cfgmod.to_toml(c))
    assert cfgmod.load(config_file=f) == c
    assert "# Robots in the arena" in f.read_text()


@pytest.mark.parametrize("name", cfgmod.preset_names())
def test_every_preset_builds_its_world(name: str) -> None:
    from services.actor.env import MultiRobotEnv

    world = cfgmod.load(preset=name).world
    for scene_seed in range(3):
        env = MultiRobotEnv(world, scene_seed=scene_seed)
        try:
            env.reset(seed=scene_seed)
            assert len(env.agents) == world.num_robots
        finally:
            env.close()


def test_cross_section_rules() -> None:
    with pytest.raises(ConfigError, match="world.frame_stack must be 4"):
        cfgmod.load(overrides=["world.frame_stack=3"])
    with pytest.raises(
        ConfigError, match=r"--set replay.rate_error_buffer=100: replay.rate_error_buffer"
    ):
        cfgmod.load(overrides=["replay.rate_error_buffer=100"])
    assert cfgmod.load(overrides=["replay.rate_error_buffer=100", "replay.samples_per_insert=-1"])
    with pytest.raises(ConfigError, match=r"replay.throttle_reply_s must be at most half"):
        cfgmod.load(overrides=["replay.throttle_reply_s=6"])
    assert cfgmod.load(overrides=["replay.throttle_reply_s=6", "network.timeout_s=12"])
