"""benchmarks/bench_distill_fit.py: runs end to end on a few rows and times every asked minibatch size."""

from __future__ import annotations

from _benchmarks import load_benchmark


def test_it_times_each_minibatch_size_over_the_students_rows() -> None:
    bench = load_benchmark("bench_distill_fit")
    rows = bench.random_rows(10, 8, 40)
    assert rows["entities"].shape == (10, 8, 4) and rows["target"].sum(-1).allclose(rows["target"].new_ones(10))
    results = bench.main(["--rows", "600", "--batch-sizes", "256", "512", "--threads", "1"])
    assert bench.main(["--rows", "300", "--batch-sizes", "256", "--threads", "1", "--bf16"])[0]["rows_per_s"] > 0
    assert bench.main(["--rows", "300", "--batch-sizes", "256", "--threads", "1", "--bf16", "all",
                       "--profile"])[0]["rows_per_s"] > 0
    assert bench.main(["--rows", "300", "--batch-sizes", "256", "--threads", "1", "--student-network", "wide"])
    assert [r["batch_size"] for r in results] == [256, 512]
    assert all(r["seconds"] > 0 and r["rows_per_s"] > 0 for r in results)
