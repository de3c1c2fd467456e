"""experiments.bench.inference: one tiny case end to end (table row, JSON, call overhead)."""

import json

from experiments.bench import inference as bench_inference


def test_cpu_case_writes_rows_whose_overhead_is_below_the_latency(tmp_path):
    out = tmp_path / "inf.json"
    result = bench_inference.main(
        ["--cases", "cpu_ddim10", "--batches", "1", "--repeats", "3", "--out", str(out)]
    )
    (row,) = json.loads(out.read_text())["rows"]
    assert row == result["rows"][0]
    assert (row["case"], row["batch"], row["steps"], row["repeats"]) == ("cpu_ddim10", 1, 10, 3)
    assert row["params"] > 0 and row["compile_s"] > 0
    # A call that does nothing costs less than ten denoising steps with the scene encoder.
    assert 0 < row["overhead_ms"] < row["latency_ms"]
    assert abs(row["per_step_ms"] - row["latency_ms"] / 10) < 1e-2
