"""The law benchmark reports per-call figures for both laws on both models (no timing asserted:
figures depend on the machine; ``hil bench`` compares them as ratios)."""
import math

import pytest

from hil.bench.law import bench_laws


def test_bench_reports_median_p99_and_ratio_for_each_law_and_model():
    res = bench_laws(repeats=50)
    assert set(res) == {"2-link (2-DOF, xy)", "panda (7-DOF, spatial)"}
    for rows in res.values():
        assert set(rows) == {"stiffness_damping", "inertia_shaping"}
        for r in rows.values():
            assert 0 < r["median_us"] <= r["p99_us"] and 0 < r["pinocchio_median_us"] <= r["pinocchio_p99_us"]
            assert math.isclose(r["ratio"], r["median_us"] / r["pinocchio_median_us"])
            assert r["ratio"] > 1.0  # the law makes those Pinocchio calls and more
    with pytest.raises(ValueError, match="repeats"):
        bench_laws(repeats=1)
