"""experiments.bench.profile_step: interval union, HLO source lines, summaries."""

import inspect

import jax
import jax.numpy as jnp
import pytest

from experiments.bench import profile_step as ps


def _sine_then_double(x):
    y = jnp.sin(x)  # the line hlo_sources must name
    return y * 2.0


def test_busy_us_is_the_union_of_intervals():
    events = [
        {"ts": 0, "dur": 10},
        {"ts": 5, "dur": 10},
        {"ts": 30, "dur": 5},
        {"ts": 31, "dur": 1},
    ]
    assert ps.busy_us(events) == 20.0  # [0, 15] and [30, 35]
    assert ps.busy_us([]) == 0.0


def test_hlo_sources_name_the_python_line():
    text = jax.jit(_sine_then_double).lower(jnp.ones(4)).compile().as_text()
    sources = ps.hlo_sources(text)
    lines = {m.get("where") for m in sources.values()}
    src, first = inspect.getsourcelines(_sine_then_double)
    sin_line = first + next(i for i, s in enumerate(src) if "jnp.sin" in s)
    assert f"test_profile_step.py:{sin_line}" in lines


def test_summarise_sums_by_source_and_op():
    sources = {"f.1": {"where": "a.py:3", "op_name": "jit(f)/mul"}, "f.2": {"where": "b.py:9"}}
    events = [
        {"name": "k1", "ts": 0, "dur": 30, "args": {"hlo_op": "f.1"}},
        {"name": "k1", "ts": 40, "dur": 10, "args": {"hlo_op": "f.1"}},
        {"name": "k2", "ts": 50, "dur": 60, "args": {"hlo_op": "f.2"}},
    ]
    s = ps.summarise(events, sources, calls=2, top=5)
    assert s["kernels_per_call"] == 1.5
    assert s["kernel_ms_per_call"] == pytest.approx(0.05)
    row = {"name": "b.py:9", "ms_per_call": 0.03, "share": 0.6, "kernels_per_call": 0.5}
    assert s["by_source"][0] == row
    assert s["by_source"][1]["name"] == "a.py:3 mul"
    assert s["by_op"][1] == {
        "name": "f.1", "ms_per_call": 0.02, "share": 0.4, "kernels_per_call": 1.0
    }  # fmt: skip
    # By kernels launched, the line with two short kernels comes first.
    assert [r["name"] for r in s["by_source_count"]] == ["a.py:3 mul", "b.py:9"]
    assert "| a.py:3 mul | 0.020 | 40.0 % | 1.0 |" in ps.format_summary(
        dict(s, label="x", wall_ms_per_call=1.0, compile_s=1.0, matched=1.0)
    )


def test_env_entries_are_checked_before_any_work():
    with pytest.raises(SystemExit, match="env:TASK:BATCH:PART"):
        ps.build("env:lift_ball:4", "float32", None)
    with pytest.raises(SystemExit, match="PART must be one of"):
        ps.build("env:lift_ball:4:render", "float32", None)
