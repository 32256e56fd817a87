"""Configuration and bad input: clear errors, nothing silently corrupted."""

import numpy as np
import pytest

from amber_env import Belief, load_config, swarm_v0
from amber_env.config import EnvConfig, from_dict, list_scenarios


@pytest.mark.parametrize("kw, words", [
    (dict(num_robots=33), ["num_robots", "33", "32"]),
    (dict(num_robots=0), ["num_robots", "0"]),
    (dict(tags_per_robot=7), ["num_tags", "7", "6"]),
    (dict(num_anchors=37), ["count", "37", "36"]),
    (dict(uwb={"noise_std": -1.0}), ["noise_std", "-1.0"]),
    (dict(uwb={"dropout": 1.5}), ["dropout", "1.5", "1.0"]),
    (dict(uwb={"noise_sd": 0.1}), ["noise_sd", "uwb", "noise_std"]),
    (dict(bogus=1), ["bogus"]),
    (dict(task="dance"), ["dance", "formation", "navigation"]),
    (dict(robot={"drive": "tank"}), ["drive", "tank", "holonomic"]),
    (dict(world={"dt": float("nan")}), ["dt", "nan"]),
    (dict(max_steps="ten"), ["max_steps", "ten"]),
    (dict(camera={"occlusion": "yes"}), ["occlusion", "yes"]),
    (dict(num_robots=1, task="formation"), ["formation", "2"]),
    (dict(num_anchors=0, task="navigation"), ["navigation", "anchors"]),
    (dict(world={"obstacles": [{"center": [0, 0], "size": [1.0]}]}), ["size", "2"]),
])
def test_invalid_config_raises_naming_field_value_and_range(kw, words):
    with pytest.raises(ValueError) as err:
        swarm_v0.parallel_env(**kw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


@pytest.mark.parametrize("kw, words", [
    (dict(gate_sigma=0.0), ["gate_sigma", "0.0", "None or (0.0, inf)"]),
    (dict(gate_sigma=float("inf")), ["gate_sigma", "inf"]),
    (dict(heading_fit_misfit="x"), ["heading_fit_misfit", "'x'", "None or a number"]),
    (dict(revote_margin=1.5), ["revote_margin", "1.5", "None or an integer"]),
    (dict(revote_margin=0), ["revote_margin", "None or [1, inf]"]),
    (dict(range_odometry="yes"), ["range_odometry", "'yes'", "bool"]),
    (dict(robust=1), ["robust", "1", "bool"]),
])
def test_flags_and_optional_numbers_are_checked(kw, words):
    """``amber_env.checked.flag`` takes bools only (not 1, not "yes"); ``num(...,
    optional=True)`` takes None or a number in range; both name field, value and rule."""
    from amber_loc.trackers.pgo import PGOOptions
    with pytest.raises(ValueError) as err:
        PGOOptions(**kw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert PGOOptions(gate_sigma=None, revote_margin=None, heading_fit_misfit=0.25,
                      robust=False).gate_sigma is None


def test_checked_right_open_ranges_required_fields_and_huge_ints():
    """``num(..., hi_open=True)`` excludes ``hi``; ``num(dataclasses.MISSING, ...)`` declares a
    required field; an int too large for a float is out of range, not an OverflowError."""
    import dataclasses

    from amber_env.checked import Checked, num

    @dataclasses.dataclass(frozen=True)
    class Part(Checked):
        count: int = num(dataclasses.MISSING, 0, 10, integer=True)
        rate: float = num(0.5, 0.0, 1.0, hi_open=True)

    assert Part(3).rate == 0.5 and Part(count=0, rate=0).rate == 0
    with pytest.raises(TypeError, match="count"):
        Part()
    for kw, words in ((dict(count=1, rate=1.0), ["Part.rate=1.0", "allowed [0.0, 1.0)"]),
                      (dict(count=10**400), ["Part.count=1000", "allowed [0, 10]"])):
        with pytest.raises(ValueError) as err:
            Part(**kw)
        for w in words:
            assert w in str(err.value), (w, str(err.value))


def test_checked_tuples_check_every_item_the_length_and_the_order():
    """``seq(...)``: a tuple field whose items are checked like ``num`` (or against choices),
    with an exact length or non-emptiness and an optional ascending order."""
    import dataclasses

    from amber_env.checked import Checked, seq

    @dataclasses.dataclass(frozen=True)
    class Part(Checked):
        span: tuple = seq((1, 4), 1, 16, integer=True, length=2, ascending=True)
        dt: tuple = seq((0.1,), 0.02, 0.5)
        kinds: tuple = seq(("a",), choices=("a", "b"))
        widths: tuple = seq((), 1, integer=True, nonempty=False)

    assert Part(span=(3, 3), dt=(0.02, 0.5), kinds=("b", "a"), widths=(8,)).span == (3, 3)
    for kw, words in ((dict(span=(4, 1)), ["Part.span=(4, 1)", "2 integers in [1, 16], "
                                                              "ascending"]),
                      (dict(span=(1, 2, 3)), ["Part.span=(1, 2, 3)"]),
                      (dict(span=[1, 2]), ["Part.span=[1, 2]"]),  # a list is not a tuple
                      (dict(span=(1.0, 2)), ["integers"]),
                      (dict(dt=()), ["Part.dt=()", "non-empty tuple of numbers in [0.02, 0.5]"]),
                      (dict(dt=(float("nan"),)), ["Part.dt=(nan,)"]),
                      (dict(dt=(True,)), ["Part.dt=(True,)"]),
                      (dict(kinds=("c",)), ["Part.kinds=('c',)", "['a', 'b']"]),
                      (dict(widths=(0,)), ["Part.widths=(0,)", "a tuple of integers in [1, inf]"])):
        with pytest.raises(ValueError) as err:
            Part(**kw)
        for w in words:
            assert w in str(err.value), (w, str(err.value))


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ValueError, match="cluttered_lab"):
        swarm_v0.parallel_env("no_such_scene")


def test_overrides_reach_every_field():
    cfg = load_config("open_field", num_robots=3, tags_per_robot=4, num_anchors=5,
                      uwb__noise_std=0.2, **{"camera.fov_h_deg": 60.0},
                      task={"neighbours": 1})
    assert (cfg.num_robots, cfg.robot.num_tags, cfg.anchors.count) == (3, 4, 5)
    assert cfg.uwb.noise_std == 0.2 and cfg.camera.fov_h_deg == 60.0
    assert cfg.task.neighbours == 1 and cfg.task.name == "navigation"  # merged, not replaced
    assert len(cfg.robot.tag_offsets) == 4
    assert isinstance(from_dict(EnvConfig, {}), EnvConfig)
    assert {"open_field", "corridor", "cluttered_lab"} <= set(list_scenarios())


def test_config_is_frozen():
    cfg = load_config()
    with pytest.raises(AttributeError):
        cfg.num_robots = 5  # type: ignore[misc]


def _env():
    env = swarm_v0.parallel_env("cluttered_lab", max_steps=5)
    env.reset(seed=0)
    return env


def test_nan_action_raises_and_leaves_state_untouched():
    env = _env()
    before = env.unwrapped.ground_truth().position.copy()
    acts = {a: np.zeros(2) for a in env.agents}
    acts["robot_1"] = np.array([np.nan, 0.0])
    with pytest.raises(ValueError, match="robot_1"):
        env.step(acts)
    assert env.unwrapped._step == 0
    np.testing.assert_array_equal(env.unwrapped.ground_truth().position, before)


def test_wrong_shape_missing_or_unknown_actions_raise():
    env = _env()
    acts = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(ValueError, match=r"shape \(3,\).*\(2,\)"):
        env.step({**acts, "robot_0": np.zeros(3)})
    with pytest.raises(ValueError, match="missing"):
        env.step({a: v for a, v in acts.items() if a != "robot_2"})
    with pytest.raises(ValueError, match="unknown"):
        env.step({**acts, "robot_99": np.zeros(2)})


def test_out_of_range_actions_are_clipped_exactly():
    a, b = _env(), _env()
    a.step({k: np.array([7.0, -3.0]) for k in a.agents})
    b.step({k: np.array([1.0, -1.0]) for k in b.agents})
    np.testing.assert_array_equal(a.unwrapped.ground_truth().position,
                                  b.unwrapped.ground_truth().position)


def test_step_after_episode_end_raises():
    env = _env()
    for _ in range(5):
        _, _, term, trunc, _ = env.step({a: np.zeros(2) for a in env.agents})
    assert all(trunc.values()) and not env.agents
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_bad_belief_is_rejected():
    env = _env()
    n = env.unwrapped.cfg.num_robots
    good = env.unwrapped.truth_belief()
    with pytest.raises(ValueError, match="position"):
        env.unwrapped.observations(Belief(np.zeros((n, 3)), good.yaw, good.valid))
    bad = Belief(np.full((n, n, 3), np.nan), good.yaw, good.valid)
    with pytest.raises(ValueError, match="NaN"):
        env.unwrapped.observations(bad)


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode"):
        swarm_v0.parallel_env(render_mode="ascii")
