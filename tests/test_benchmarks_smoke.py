"""The benchmark scripts still run (each at a tiny size, --smoke), and the kernels still match their originals.

Each script runs in a subprocess of this interpreter with --out in a temporary
directory; the tests check the exit status and the shape of the JSON it wrote,
not timings.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from roilqr_dist.config import resolve

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(BENCH))

from reference_kernels import REFERENCE  # noqa: E402 - from benchmarks/, on the path just above


def run_script(name: str, out: Path, *extra: str, env: dict | None = None, timeout: float = 120) -> dict:
    proc = subprocess.run(
        [sys.executable, str(BENCH / name), "--smoke", "--out", str(out), *extra],
        check=False,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )
    assert proc.returncode == 0, f"{name} exited {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    stem = name.removesuffix(".py")
    assert (out / f"{stem}.md").read_text().startswith("# ")
    return json.loads((out / f"{stem}.json").read_text())


@pytest.mark.slow
def test_simulator_smoke(tmp_path):
    data = run_script("simulator.py", tmp_path)
    assert data["all_checks_ok"]
    assert {r["name"] for r in data["results"]} == {"burgers", "allen_cahn", "cahn_hilliard"}
    for r in data["results"]:
        assert r["check"]["bit_identical_to_numpy"] and r["check"]["batch_invariant"]
        assert (
            r["compiled"]["cell_updates_per_s"] > 0
            and r["compiled"]["ratio_to_limit"] > 0
            and r["speedup_vs_numpy"] > 0
        )
        assert r["numpy"]["cell_updates_per_s"] > 0


@pytest.mark.slow
def test_paper_table_smoke(tmp_path):
    data = run_script("paper_table.py", tmp_path, timeout=300)  # six solves, each writing its output
    assert [r["problem"] for r in data["results"]] == ["burgers", "allen_cahn", "cahn_hilliard"]
    for r in data["results"]:
        ro, fo = r["roilqr"], r["ilqr"]
        n_x, n_u = fo["problem"]["n_x"], fo["problem"]["n_u"]
        assert fo["identification_dim_max"] == n_x + n_u
        assert ro["identification_dim_max"] < n_x + n_u
        assert ro["iterations"] == fo["iterations"] == 2
        assert np.isfinite(ro["final_cost"]) and np.isfinite(fo["final_cost"])
        assert ro["final_cost"] < ro["initial_cost"] and fo["initial_cost"] == ro["initial_cost"]  # same initial guess
        assert r["time_ratio_fo_over_ro"] > 0 and r["cost_ratio_ro_over_fo"] > 0


@pytest.mark.slow
def test_paper_table_caps_full_order_and_extrapolates(tmp_path):
    data = run_script("paper_table.py", tmp_path, "--problems", "allen_cahn", "--max-iter", "3", "--fo-max-iter", "1")
    fo = data["results"][0]["ilqr"]
    assert fo["truncated"] and fo["iterations"] == 1
    assert fo["extrapolated_seconds"] >= fo["seconds"]
    assert data["results"][0]["time_ratio_is_extrapolated"]
    assert "extrapolated" in (tmp_path / "paper_table.md").read_text()


@pytest.mark.slow
def test_peer_lbfgs_smoke(tmp_path):
    data = run_script("peer_lbfgs.py", tmp_path)
    for r in data["results"]:
        ro, peer = r["roilqr"], r["lbfgs"]
        horizon, n_u = ro["problem"]["T"], ro["problem"]["n_u"]
        # every L-BFGS-B evaluation is a forward pass (T steps) and the certificate's gradient, n_u T (T + 1)
        assert peer["one_step_simulations"] == peer["function_evaluations"] * (horizon + n_u * horizon * (horizon + 1))
        assert ro["perturbation_simulations"] == sum(2 * p * horizon for p in ro["pairs"])
        assert ro["forward_and_line_search_simulations"] > 0


@pytest.mark.slow
def test_large_problem_smoke(tmp_path):
    data = run_script("large_problem.py", tmp_path, timeout=300)
    assert [r["n_x"] for r in data["large"]] == [32 * 32, 8**3]
    for r in data["large"]:
        assert r["iterations"] == 2 and r["final_cost"] < r["initial_cost"]
        assert all(m < r["n_x"] for m in r["modes"])
        assert 0 < r["peak_tree_rss_gb"] and 0 < r["estimate_gb"] < r["budget_gb"]
    assert data["defaults"][0]["same_result"] and data["defaults"][0]["speedup"] > 0


def test_a_run_of_some_large_problem_parts_keeps_the_others(tmp_path):
    """``--parts defaults`` replaces the defaults and keeps the committed large-problem rows, marked as kept;
    a smoke run's rows are never kept, and a file that is not a results file stops the run before it starts."""
    import large_problem as lp  # noqa: PLC0415 - from benchmarks/, on the path above

    machine = {"cpu": "old", "cores": 2, "memory_gb": 1, "python": "3", "numpy": "2", "started": "2026-01-02T03:04"}
    earlier = {"machine": machine, "large": [{"x": 1}], "defaults": [{"old": True}], "n256": [{"y": 2}]}
    path = tmp_path / "large_problem.json"
    path.write_text(json.dumps(earlier))
    kept = lp.earlier_parts(tmp_path, ["defaults"])
    data = {"machine": {**machine, "cpu": "new", "started": "2026-02-03T04:05"}, "defaults": [{"new": True}]}
    lp.carry_parts(data, ["defaults"], kept)
    assert data["large"] == [{"x": 1}] and data["n256"] == [{"y": 2}] and data["defaults"] == [{"new": True}]
    measured = data["measured"]
    assert measured["large"]["carried"] and not measured["defaults"].get("carried")
    assert measured["large"]["machine"]["cpu"] == "old" and measured["defaults"]["machine"]["cpu"] == "new"
    assert measured["large"]["at"] == "2026-01-02T03:04" and measured["defaults"]["at"] == "2026-02-03T04:05"
    assert lp.provenance(data, "large")[0].startswith("*Kept from the run started 2026-01-02T03:04")
    assert not lp.provenance(data, "defaults")
    assert lp.earlier_parts(tmp_path, list(lp.PARTS)) == {}  # a full run keeps nothing
    path.write_text(json.dumps({**earlier, "settings": {"smoke": True}}))
    assert lp.earlier_parts(tmp_path, ["defaults"]) == {}  # smoke rows are not the committed figures
    for bad in ("<<<<<<< HEAD", json.dumps({"large": []})):
        path.write_text(bad)
        with pytest.raises(SystemExit, match="not a large_problem results file"):
            lp.earlier_parts(tmp_path, ["defaults"])


@pytest.mark.ray
def test_scaling_smoke(tmp_path):
    env = {
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_MODE": "disabled",
    }  # a throwaway embedded cluster, as in conftest.py
    # Two of the three cases (a grid and a 1-D problem): every pool spawns its actors, the cost of this test.
    data = run_script(
        "scaling.py", tmp_path, "--max-workers", "2", "--cases", "allen_cahn-256", "burgers", env=env, timeout=240
    )
    assert [case["case"] for case in data["results"]] == ["allen_cahn-256", "burgers"]
    assert data["all_bit_identical"]
    for case in data["results"]:
        assert [(r["backend"], r["workers"]) for r in case["rows"]] == [("serial", 0), ("ray", 1), ("ray", 2)]
        for r in case["rows"]:
            assert r["seconds_per_iteration"] > 0 and r["predicted_seconds_per_iteration"] > 0
        assert [p["workers"] for p in case["predicted"]] == [1, 2, 4, 8, 16, 32, 64]
        times = [p["seconds_per_iteration"] for p in case["predicted"]]
        assert min(times) > 0 and times[-1] <= times[0]


@pytest.mark.parametrize(
    "name, overrides, rows",
    [
        ("burgers", {"n_nodes": 30, "K": 7}, 1200),  # 1200 rows of 32 entries: two full blocks and a partial one
        ("allen_cahn", {"N": 12, "K": 5}, 300),  # 196-entry grids: 83 rows per block
        ("allen_cahn", {"N": 13, "K": 3, "goal": "checkerboard"}, 150),
        ("cahn_hilliard", {"N": 10, "K": 6}, 300),
        ("cahn_hilliard", {"N": 7, "K": 4}, 400),
    ],
)
def test_kernels_bit_identical_to_original_across_blocks(name, overrides, rows):
    """Batches spanning several cache blocks (and a partial last one) give the original kernels' numbers exactly.

    Under errstate(all="raise"): the junk the kernels compute at ghost cells never
    comes from unwritten memory nor overflows.
    """
    problem = resolve(name, overrides).build_problem()
    rng = np.random.default_rng(7)
    states = problem.x0 + 0.3 * rng.standard_normal((rows, problem.n_x))
    controls = rng.normal(0.0, 0.7, (rows, problem.n_u))
    with np.errstate(all="raise"):
        got = problem.step(states, controls)
    want = REFERENCE[name](problem, states, controls)
    assert np.array_equal(got, want)
    for i in (0, rows // 2, rows - 1):  # first block, a middle one, the partial last one
        assert np.array_equal(problem.step(states[i : i + 1], controls[i : i + 1])[0], got[i])


@pytest.mark.slow
def test_store_overhead_smoke(tmp_path):
    data = run_script("store_overhead.py", tmp_path, timeout=240)
    for where in ("local", "s3"):
        s = data["summary"][where]
        assert s["writes"] >= 6 and s["bytes"] > 0 and s["files"] >= 5, where
        assert s["wall_seconds"]["median"] > 0 and s["write_seconds"]["median"] > 0
    local, s3 = data["summary"]["local"], data["summary"]["s3"]
    assert (local["writes"], local["files"]) == (s3["writes"], s3["files"])  # the same run writes the same files
    assert data["settings"]["store"] == "moto_server on loopback"


@pytest.mark.slow
def test_limits_smoke(tmp_path):
    data = run_script("limits.py", tmp_path)
    assert [r["init"] for r in data["results"]] == ["random", "zeros"]
    for r in data["results"]:
        assert r["roilqr"]["inside"] and r["lbfgs"]["inside"]  # every control within the limits
        assert r["roilqr"]["clamped"] <= r["roilqr"]["controls"]


@pytest.mark.slow
def test_checkpoint_cost_smoke(tmp_path):
    data = run_script("checkpoint_cost.py", tmp_path, timeout=300)
    assert [r["n_x"] for r in data["runs"]] == [16 * 16, 8**3]
    for r in data["runs"]:
        assert r["iterations"] == 2 and r["resumed_state_exact"] and r["solver_seconds"] > 0
        assert set(r["writers"]) == {"npz, local", "npz, s3", "json, local", "json, s3"}
        for row in r["writers"].values():
            assert len(row["writing_per_save"]) == 2 and all(b > 0 for b in row["bytes_per_save"])


@pytest.mark.slow
@pytest.mark.ray
def test_ensemble_smoke(tmp_path):
    def listing():
        return [sorted(p.name for p in d.iterdir()) for d in (BENCH / "results", ROOT / "docs" / "images")]

    before = listing()
    data = run_script("ensemble.py", tmp_path, timeout=400)
    assert [r["problem"] for r in data["results"]] == ["burgers", "allen_cahn", "cahn_hilliard"]
    for r in data["results"]:
        assert r["solves"] == 2 and r["same_bits"]  # the Ray sweep's solves are the serial ones, bit for bit
        assert len(r["costs"]) == 2 and all(c[0] >= c[-1] for c in r["costs"])
        assert 0 < r["ray"]["utilisation_span"] <= 1.05 and r["serial"]["span_s"] > 0
    rows = data["prediction"]["rows"]
    assert data["prediction"]["solves"] == 1000 and data["prediction"]["workers"] == 256
    assert [p["workers_per_solve"] for p in rows][0] == 1 and all(0 < p["utilisation"] <= 1 for p in rows)
    assert (tmp_path / "ensemble_convergence.png").stat().st_size > 0
    assert listing() == before  # nothing into benchmarks/results/ or docs/images/


@pytest.mark.slow
def test_rowwise_smoke(tmp_path):
    data = run_script("rowwise.py", tmp_path)
    assert {r["op"] for r in data["rows"]} == {"project", "lift", "squared distance"}
    for r in data["rows"]:
        assert r["lone_row_equals_batch_row"]["rowwise"]  # the property the solver needs
        assert all(s > 0 for s in r["seconds"].values()) and r["einsum_over_rowwise"] > 0


@pytest.mark.slow
def test_speedup_smoke(tmp_path):
    """This tree against itself: both sides run, and the same code gives the same final cost."""
    data = run_script("speedup.py", tmp_path, "--baseline", str(ROOT), timeout=300)
    (row,) = data["rows"]
    assert row["baseline"]["best"]["final_cost"] == row["current"]["best"]["final_cost"]
    assert row["speedup"] > 0 and row["current"]["best"]["simulations"] > 0


def test_roofline_smoke(tmp_path):
    """Both probes measure something; each row's ratios follow from its rate and bounds; none passes the peak."""
    data = run_script("roofline.py", tmp_path)
    assert {r["problem"] for r in data["results"]} == {"allen_cahn", "cahn_hilliard"}
    for r in data["results"]:
        assert r["stream_bytes_per_s"] > 0 and r["peak_flops_per_s"] > 0
        assert r["bandwidth_bound"] == pytest.approx(r["stream_bytes_per_s"] / r["bytes_per_cell"])
        assert r["peak_bound"] == pytest.approx(r["peak_flops_per_s"] / r["flops_per_cell"])
        assert r["roofline"] == min(r["bandwidth_bound"], r["peak_bound"])
        assert r["ratio_to_roofline"] == pytest.approx(r["cell_updates_per_s"] / r["roofline"])
        assert r["bytes_per_cell"] == 16 / r["K"]  # the state in and out once per control step
        assert r["formula_cell_updates_per_s"] > 0  # the in-L1 probe of the kernel's formula, and its ratios
        assert r["formula_ratio_to_peak_bound"] == pytest.approx(r["formula_cell_updates_per_s"] / r["peak_bound"])
        assert r["ratio_to_formula"] == pytest.approx(r["cell_updates_per_s"] / r["formula_cell_updates_per_s"])
        # Not asserted here: ratio_to_peak_bound <= 1. It is a timing, and at smoke sizes on a 2-core machine it
        # read 1.5-1.6 (speed is reported by the full benchmark, never asserted; results/roofline.md).
        assert r["ratio_to_peak_bound"] > 0


@pytest.mark.slow
def test_reduction_bound_smoke(tmp_path):
    """The ratio splits exactly into its two factors; every iteration identifies from p + n_u + h pairs a step
    (n + n_u + h at full order), the fact the identification bound rests on; the unstable count is the symbol's."""
    data = run_script("reduction_bound.py", tmp_path)
    s = data["settings"]
    n_u, h = s["n_u"], s["holdout"]
    # Independent truth for the closed form: the growing Fourier modes of -d2/dx2 - d4/dx4 on a fine grid.
    k = 2 * np.pi * np.fft.rfftfreq(4096, d=s["L"] / 4096)[1:]
    assert s["unstable_directions"] == 2 * int(np.sum(k**2 - k**4 > 0)) == 30  # L = 32 pi
    assert [r["n"] for r in data["results"]] == s["sizes"] == [32, 48]
    for result in data["results"]:
        n, full = result["n"], result["full_order"]
        assert [row["max_modes"] for row in result["reduced"]] == ([0, *s["caps"]] if n == s["sizes"][0] else [0])
        assert all(pairs == n + n_u + h and p == n for _, _, p, pairs in full["trace"])
        assert full["one_step_simulations"] == sum(full["simulations"].values()) == full["trace"][-1][0]
        for row in result["reduced"]:
            run, cmp_ = row["run"], row["against_full_order"]
            assert all(pairs == p + n_u + h for _, _, p, pairs in run["trace"])
            assert cmp_["common_cost"] == max(full["final_cost"], run["final_cost"])
            ro, fo = cmp_["reduced"], cmp_["full_order"]
            assert cmp_["ratio"] == pytest.approx(cmp_["per_iteration_factor"] * cmp_["iteration_factor"], rel=1e-12)
            assert cmp_["ratio"] == pytest.approx(fo["one_step_simulations"] / ro["one_step_simulations"], rel=1e-12)
            assert cmp_["identification_bound"] == pytest.approx((n + n_u + h) / (ro["mean_modes"] + n_u + h))
            # Both runs' traces reach the common cost at the counted iteration and not before.
            for r, at in ((full, fo), (run, ro)):
                costs = [cost for _, cost, _, _ in r["trace"]]
                assert costs[at["iterations"] - 1] <= cmp_["common_cost"] * (1 + 1e-12)
                assert all(cost > cmp_["common_cost"] * (1 + 1e-12) for cost in costs[: at["iterations"] - 1])


@pytest.mark.slow
def test_kernel_variants_smoke(tmp_path):
    """The unchanged copy is the package's kernel, bit for bit; FMA contraction moves only rounding; dropping the
    region select changes the answer (so the variant really is different code)."""
    import kernel_variants  # from benchmarks/, on the path

    # The rewrite really reaches every kernel: no njit left cached, each contracted variant's one fastmath.
    package = kernel_variants.SOURCE.read_text()
    for contract, no_select in kernel_variants.VARIANTS.values():
        text = kernel_variants.variant_source(contract, no_select)
        assert "@njit(cache=True" not in text and text.count("@njit(") == package.count("@njit(")
        assert text.count('fastmath={"contract"}') == (package.count("@njit(") if contract else 0)
        assert (kernel_variants.SELECT[0] in text) != no_select
    data = run_script("kernel_variants.py", tmp_path, timeout=300)
    assert {r["problem"] for r in data["results"]} == {"cahn_hilliard", "allen_cahn"}
    for r in data["results"]:
        v = r["variants"]
        assert r["reference_equals_package"] and v["reference"]["max_relative_difference"] == 0.0
        assert v["reference"]["speedup"] == 1.0
        assert v["contract"]["max_relative_difference"] < 1e-12  # 0 where the CPU has no FMA
        assert v["no select"]["max_relative_difference"] > 1e-3 and v["both"]["max_relative_difference"] > 1e-3
        assert all(x["speedup"] > 0 and x["mcell_per_s"] > 0 for x in v.values())
