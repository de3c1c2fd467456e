"""experiments.bench.common: the one timer, the tables, the machine record, the overrides."""

import ast
import json
import pathlib

import jax.numpy as jnp
import pytest

from experiments.bench import common


def test_time_calls_warms_up_then_times_each_call():
    calls = []

    def fn(x):
        calls.append(x)
        return jnp.asarray(x)

    times = common.time_calls(fn, 3, repeats=4, warmup=2)
    assert len(calls) == 6 and len(times) == 4 and all(t >= 0 for t in times)


def test_time_calls_stops_once_the_budget_is_spent():
    times = common.time_calls(lambda: None, repeats=50, budget_s=-1.0)
    assert len(times) == 1  # the first timed call already spends more than the budget


def test_markdown_and_text_tables():
    assert common.markdown_row(("a", 1, 2.5)) == "| a | 1 | 2.5 |"
    assert common.markdown_table(("x", "y"), [(1, 2)]).splitlines() == [
        "| x | y |",
        "|---|---|",
        "| 1 | 2 |",
    ]
    assert common.markdown_table(("x",)) == "| x |\n|---|"  # the header of a streamed table
    assert common.text_table(("name", "n"), [("ab", "123")]).splitlines() == [
        "name    n",
        "----  ---",
        "  ab  123",
    ]


def test_environment_is_json_and_named_in_one_line(tmp_path):
    env = common.environment()
    assert env["backend"] == "cpu" and env["num_devices"] >= 1
    path = tmp_path / "e.json"
    common.write_json(str(path), {"environment": env})
    assert json.loads(path.read_text())["environment"] == env
    line = common.environment_line(env)
    assert line.startswith("# ") and f"jax {env['jax']}" in line and env["mujoco"] in line


def test_overrides_parse_json_and_reject_unknown_keys():
    from ppi_jax import presets

    cfg = presets.model_config("cpu")
    common.apply_overrides(cfg, ["layer_scan_unroll=0", "mlp_activation=relu"])
    assert cfg.layer_scan_unroll == 0 and cfg.mlp_activation == "relu"
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        common.apply_overrides(cfg, ["no_such_key=1"])
    common.apply_overrides(cfg, ["diffusion.sample_unroll=0"])  # nested field
    assert cfg.diffusion.sample_unroll == 0
    with pytest.raises(SystemExit, match="sample_unroll"):  # lists the nested keys
        common.apply_overrides(cfg, ["diffusion.no_such_key=1"])
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        common.apply_overrides(cfg, ["width.x=1"])


def imported_modules(source: str) -> set[str]:
    """Dotted names a module's import statements bring in (``from a import b`` -> a.b)."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def test_no_tool_imports_another_tool():
    bench = pathlib.Path(common.__file__).parent
    tools = sorted(p for p in bench.glob("*.py") if p.name != "__init__.py")
    assert len(tools) >= 10
    for path in tools:
        inside = {
            n for n in imported_modules(path.read_text()) if n.startswith("experiments.bench")
        }
        assert inside <= {"experiments.bench.common"}, (path.name, inside)
