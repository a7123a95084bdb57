"""The main job, the notebooks and the benchmarks run as a user would run them."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_main_job_prints_table_and_writes_png(tmp_path):
    png = tmp_path / "fig.png"
    proc = subprocess.run([sys.executable, "-m", "uncertainty_jax", "--png", str(png)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "std y_e" in proc.stdout
    rows = [l for l in proc.stdout.splitlines() if l.strip().startswith("30.00")]
    assert rows, proc.stdout
    std_end = float(rows[0].split()[-1])
    assert 0.05 < std_end < 0.2  # Fig. 3: about 0.1 m
    assert png.stat().st_size > 10_000
    p_pass = float(proc.stdout.split("(cf. Table I):")[1].split()[0])
    assert 0.8 < p_pass < 0.95


def _notebook_params():
    # quickstart runs in the default suite; the others, which run Monte Carlo, library
    # scoring and tuning, are slow.
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        marks = () if path.name == "quickstart.ipynb" else (pytest.mark.slow,)
        yield pytest.param(path, id=path.name, marks=marks)


def _images(nb):
    return sum("image/png" in out.get("data", {}) for cell in nb.cells
               for out in cell.get("outputs", []))


@pytest.mark.parametrize("notebook", list(_notebook_params()))
def test_notebook_executes(notebook):
    """Committed executed, with its figures; runs again top to bottom without error and
    draws the same figures."""
    nbformat = pytest.importorskip("nbformat")
    pytest.importorskip("nbclient")
    sys.path.insert(0, str(ROOT / "notebooks"))
    try:
        from run import execute
    finally:
        sys.path.pop(0)
    committed = nbformat.read(notebook, as_version=4)
    code = [c for c in committed.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code), \
        f"{notebook.name} is committed unexecuted: run python notebooks/run.py"
    errors = [o for c in code for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, f"{notebook.name} is committed with errors"
    assert _images(committed) >= 1, f"{notebook.name} is committed without its figures"
    fresh = execute(notebook)  # raises CellExecutionError on any failing cell
    assert _images(fresh) == _images(committed)


def _run_quick(tmp_path, script, *extra):
    """Run ``benchmarks/<script>.py --quick`` in a fresh process; return its JSON."""
    out = tmp_path / f"{script}.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / f"{script}.py"), "--quick",
                           "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(out.read_text())


@pytest.mark.slow
def test_throughput_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "throughput")
    assert data["dtype"] == "float64" and data["results"]
    assert data["scipy_max_rel_cov_diff"] < 1e-10


@pytest.mark.slow
def test_paper_fig4_benchmark_quick(tmp_path):
    png = tmp_path / "f.png"
    data = _run_quick(tmp_path, "paper_fig4", "--png", str(png))
    # The Python loop (control.lqr + scipy) and propagate_uncertain agree on the answer.
    ours = [r for r in data["rules"] if r["rule"] == "gauss_hermite" and r["param"] == 2][0]
    assert abs(data["python_loop"]["std"] - ours["std"]) < 1e-9 * ours["std"]
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_paper_table1_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "paper_table1")
    assert 0.8 < data["analytic"]["p_pass"] < 0.95
    assert [r["runs"] for r in data["monte_carlo"]] == [10, 100, 1000]
    assert (tmp_path / "paper_table1.png").stat().st_size > 10_000


@pytest.mark.slow
def test_pass_accuracy_benchmark_quick(tmp_path):
    rows = _run_quick(tmp_path, "pass_accuracy")["rows"]
    assert rows and all(0 <= r["linear_mc"] <= 1 for r in rows)
    assert all(set(r["estimators"]) == {"rice", "poisson", "marginal", "union"} for r in rows)


@pytest.mark.slow
def test_risk_nodes_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "risk_nodes")
    assert len(data["accuracy"]) == 3 and data["batch"] == 64
    # The placed instants are as close to the fine grid as the even 301 were.
    assert data["largest_error"]["a121/101 (default)"] < 2e-3
    assert data["library_plans"]["error"]["a121/101 (default)"]["max"] < 1e-2
    assert all(c["us_per_plan"] > 0 for c in data["cost"].values())


@pytest.mark.slow
def test_first_calls_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "first_calls")
    rows = {r["case"]: r for r in data["rows"]}
    assert set(rows) == {"propagate", "fwd"} and set(data["summary"]) == set(rows)
    for row in rows.values():
        # A first call compiles (tracing and XLA both seen), the second does not.
        assert row["trace_s"] > 0 and row["xla_s"] > 0 and row["first_s"] > row["second_s"]
    # The child process ran the README's call: its P_pass is the one computed here.
    import uncertainty_jax as uj
    p = uj.pass_probability(uj.towing_tank(), uj.paper_plan(),
                            [uj.Segment((4.45, 1.0), (4.45, 3.4))])
    assert abs(rows["fwd"]["value"] - float(p)) < 1e-12


@pytest.mark.slow
def test_fidelity_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "fidelity")
    rows = data["rows"]
    assert len(rows) == 3 and data["mc_samples"] >= 40_000
    # On the paper's wall beyond the turn the default is within 0.01 of the nonlinear
    # Monte Carlo and the paper's linearisation is not: the column order is meaningful.
    wall = rows[0]
    assert abs(wall["default"] - wall["mc"]) < 0.01 < abs(wall["paper"] - wall["mc"])
    err = data["moments"][wall["plan"]]
    assert err["mean"]["mean_error_m"] < 0.003 < err["reference"]["mean_error_m"]
    assert err["mean"]["std_error_rel"] < err["reference"]["std_error_rel"]
    assert data["cost"]["median_s"]["mean"] > 0 and data["cost"]["plans"] == 64


@pytest.mark.slow
def test_fidelity_tails_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "fidelity_tails")
    (row,) = data["scenarios"].values()
    for edge in row["edges"]:
        # The library's Gaussian intensities (4 nodes) against the independent 40-node
        # numpy quadrature (within 0.3 % on these 2000 paths, 0.15 % at 4·10⁴).
        assert edge["gauss"] == pytest.approx(edge["gauss_numpy"], rel=1e-2, abs=1e-7)
    total = row["total"]
    # Rice's integrand from the paths follows their counted crossings (same paths).
    assert abs(total["kernel"] - total["mc"]) <= 0.3 * total["mc"] + 1e-3
    assert 0.0 < total["mc"] < 0.1 and 0.9 < row["mc_pass"] < 1.0
    # The library's own rates: the Edgeworth law raises them on the tight box (its
    # Gaussian law's were 17 % short at 4·10⁴ paths), and follows the count.
    assert total["library"] > 1.1 * total["library_gauss"]
    assert abs(total["library"] - total["mc"]) <= 0.3 * total["mc"] + 1e-3


@pytest.mark.slow
def test_vehicle_models_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "vehicle_models")
    rows = data["fidelity"]["default noise"]["linearizations"]
    # Even at 2000 paths the default (about the mean, with the third-moment closure) and
    # the sigma-point propagation are close to the nonlinear paths (within 2.2 % and
    # 2.5 % at 2·10⁴), and the paper's linearisation about the reference the farthest.
    errs = {k: rows[k]["std_rel_error_max"] for k in ("sigma", "mean", "reference")}
    assert max(errs["sigma"], errs["mean"]) < 0.06 < errs["reference"]
    for k in ("sigma", "mean"):
        assert rows[k]["mean_error_max_m"] < 0.005 < rows["reference"]["mean_error_max_m"]
    assert set(data["cost"]) == {"tank", "otter_linearised", "otter_fixed", "otter_scheduled",
                                 "otter_table"}
    # The gain-table Otter's std against 2000 paths of its own interpolated controller
    # (1.6 % standard error per time at 2000 paths; measured 2.4 % at 2·10⁴ paths).
    assert data["gain_table"]["gain_rel_error_max"] < 0.1
    assert data["gain_table"]["turn_std_rel_error_to_own_mc_max"] < 0.1
    assert all(v["us_per_plan"] > 0 for v in data["cost"].values())


@pytest.mark.slow
def test_planner_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "planner")
    assert data["library"]["max_rel_diff"] < 1e-9
    assert data["risk_chunked"]["finite"]
    # Same grid (equal durations): the library's P_pass is the plans' to rounding.
    assert data["library_risk"]["readme"]["max_abs_diff"] < 1e-3
    assert all(row["finite"] and row["speedup"] > 0 for row in data["library_risk"].values())
    # Shared prefixes or each sequence alone, the same instants: the same values.
    assert all(row["max_abs_diff_alone"] < 1e-9 for row in data["library_risk"].values())
    assert data["library_risk"]["readme"]["error_vs_1201"]["library"]["max"] < 5e-3


@pytest.mark.slow
def test_baselines_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "baselines")
    for env in ("device", "dtype", "jax", "cpu_count"):
        assert data[env]
    final, many = data["results"]["final_time"], data["results"]["many_times"]
    # The closed form agrees with solve_ivp of the moment ODEs, at both time layouts.
    assert final["max_rel_cov_diff_vs_solve_ivp"] < 1e-8
    assert many["max_rel_cov_diff_vs_solve_ivp"] < 1e-8
    for row in (final, many):
        assert row["propagate_us_per_plan"] > 0 and row["monte_carlo_us_per_plan"] > 0
    roof = data["roofline"]
    assert roof["gemm_gflops"] > 0 and roof["flops_per_plan_final_time"] > 10_000
    floor = data["floors"]
    assert floor["product_ns"] > 0 and floor["fill_gbps"] > 0
    assert floor["products_per_plan_final_time"] * 432 == roof["flops_per_plan_final_time"]
    # Every output time costs at least its congruence (two products).
    assert floor["products_per_plan_many_times"] > 2 * data["times"]
    assert floor["many_times_floor_us"] > floor["many_times_products_us"] > 0


@pytest.mark.slow
def test_scaling_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "scaling")
    # Every point of the quick sweeps (batch 1, 4; maneuvers 1, 2; times 1, 5) is there,
    # with the sizes it was asked for, a finite cost and a compile time apart.
    got = {(r["sweep"], r[r["sweep"]]) for r in data["results"]}
    assert got == {("batch", 1), ("batch", 4), ("maneuvers", 1), ("maneuvers", 2),
                   ("times", 1), ("times", 5)}
    for r in data["results"]:
        assert r["batch"] == (r["batch"] if r["sweep"] == "batch" else 4)
        assert r["maneuvers_per_plan"] == (r["maneuvers"] if r["sweep"] == "maneuvers" else 3)
        assert r["times_per_plan"] == (r["times"] if r["sweep"] == "times" else 1)
        assert np.isfinite(r["us_per_plan"]) and r["us_per_plan"] > 0 and r["compile_s"] >= 0
    assert (tmp_path / "scaling.png").stat().st_size > 10_000


@pytest.mark.slow
def test_gradient_benchmark_quick(tmp_path):
    rows = _run_quick(tmp_path, "gradient")["results"]
    assert [r["objective"] for r in rows] == ["moments", "risk"]
    assert all(r["grad_finite"] and r["grad_over_forward"] > 0 for r in rows)
    # The timed gradients are the right ones.
    assert all(r["grad_fd_rel_err"] < 1e-5 for r in rows), [r["grad_fd_rel_err"] for r in rows]


@pytest.mark.slow
def test_readme_python_examples_run():
    """Every ```python block of the README runs as written, in order, in one namespace."""
    import re

    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks
    code = "\n".join(blocks)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.mark.slow
def test_tuning_benchmark_quick(tmp_path):
    data = _run_quick(tmp_path, "tuning")
    rows = data["results"]
    assert len(rows) == 1
    row = rows[0]
    ours, ref = row["tune_plan"], row["reference"]
    assert ours["feasible"] and ours["converged"] and ours["kkt_residual"] < 1e-4
    # Against the independent trust-constr multi-start on the same problem.
    assert ref["total_time"] is not None and row["ratio_tune_plan"] < 1.02
    assert ours["p_pass"] >= row["min_pass"] - 1e-3
    assert ours["goal_distance"] <= row["goal_tolerance"] * (1 + 1e-3)
    assert row["tune_plans"]["starts"] == 2 and row["tune_plans"]["feasible"] >= 1
    # The batch of starts in lockstep, pruned (one of the two ends after 10 rounds) and
    # not, against the same starts tuned one by one: here every start reaches the same
    # optimum, so all three find it.
    batch = data["batch"]
    assert batch["starts"] == 2
    assert batch["pruned"]["pruned"] == 1 and batch["unpruned"]["pruned"] == 0
    for run in (batch["pruned"], batch["unpruned"]):
        assert run["best_feasible"] and run["feasible"] >= 1
        assert run["best_total_time"] == pytest.approx(batch["loop_best_total_time"],
                                                       rel=1e-3)
