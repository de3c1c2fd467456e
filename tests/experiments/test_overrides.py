"""KEY=VALUE overrides of the experiment tools."""

import argparse

import pytest

from experiments import bridge, evaluate
from experiments.bench import env as bench_env
from experiments.overrides import parse_override


def test_values_parse_as_json_else_stay_strings():
    assert parse_override("max_contact_points=48") == ("max_contact_points", 48)
    assert parse_override("friction_grasp_only=true") == ("friction_grasp_only", True)
    assert parse_override("crop_lo=[0.1, 0.2, 0.3]") == ("crop_lo", [0.1, 0.2, 0.3])
    assert parse_override("grasp_mode=contact") == ("grasp_mode", "contact")
    for bad in ("no_equals", "=5"):
        with pytest.raises(argparse.ArgumentTypeError, match="KEY=VALUE"):
            parse_override(bad)


def test_tools_collect_repeated_overrides():
    args = bench_env.build_parser().parse_args(["--set", "max_contact_points=48", "--set", "a=b"])
    assert args.set == [("max_contact_points", 48), ("a", "b")]
    args = evaluate.build_parser().parse_args(["--policy", "expert", "--env_set", "x=1"])
    assert args.env_set == [("x", 1)]


def test_an_unknown_env_key_is_refused_by_name():
    with pytest.raises(ValueError, match="unknown config key 'no_such_key'"):
        bridge.make_env("lift_ball", overrides={"no_such_key": 1})
