"""experiments.bench.fps: its argument parsers and one tiny run through the Pallas interpreter."""

import json

import pytest

from experiments.bench import fps as bench_fps


def test_parse_levels_and_configs():
    assert bench_fps.parse_levels("512:256,256:64") == [(512, 256), (256, 64)]
    # Preset names stand for their PointNet++ levels (REFERENCE: paper 6144 -> 3072 -> 1024).
    assert bench_fps.parse_levels("paper,40:9") == [(6144, 3072), (3072, 1024), (40, 9)]
    assert bench_fps.parse_levels("simple") == [(512, 256), (256, 64)]
    assert bench_fps.parse_levels("cpu,tiny") == [(256, 64), (64, 16), (32, 8)]
    assert bench_fps.parse_pallas_configs("1:select,16:scalar") == [(1, "select"), (16, "scalar")]
    for bad in ("512", "64:128", "a:b", "64:0", "huge"):
        with pytest.raises(SystemExit, match="--levels entry"):
            bench_fps.parse_levels(bad)
    with pytest.raises(SystemExit, match="--pallas_configs entry"):
        bench_fps.parse_pallas_configs("8:gather")


def test_tiny_run_checks_every_variant_against_the_first(tmp_path):
    out = tmp_path / "fps.json"
    argv = ["--levels", "40:9,16:16", "--unrolls", "1,4", "--repeats", "1", "--pallas",
            "--pallas_configs", "1:select,2:scalar", "--out", str(out)]  # fmt: skip
    assert bench_fps.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["points"], r["centroids"]) for r in rows] == [(40, 9)] * 4 + [(16, 16)] * 4
    assert all("error" not in r and r["latency_ms"] > 0 for r in rows)
    assert [r.get("num_warps") for r in rows[:4]] == [None, None, 1, 2]
