"""A family of hard problems for the certificate: RO-ILQR from both guesses against L-BFGS-B's optimum.

    python benchmarks/family.py --fixtures [--case NAME ...]   # L-BFGS-B optima -> results/family_optima.json
    python benchmarks/family.py [--case NAME ...]              # RO-ILQR runs -> results/family.json / .md
    python benchmarks/family.py --quick                        # the fast cases, into results/quick/
    python benchmarks/family.py --basins                       # + L-BFGS-B from each run's end (its basin)

Each case varies what a reduced model finds hard: Kuramoto-Sivashinsky set up
as public PDE-control suites set it up (``examples.pde_suite:KSSuite``: box
actuator supports, cell weight 1, q = qT = r = 1, many ETDRK4 substeps),
Burgers at low viscosity on a grid fine enough for the scheme (cell Peclet
|u| dx / nu below 2; a substep short enough for large controls' CFL), a phase-field goal orthogonal to the initial
trajectory, and bounded controls.  The optimum is L-BFGS-B over the whole
control sequence from zeros and from the run's random guess (the lower of the
two; both are recorded), run to gtol = 1e-9.  A run passes when it ends within
0.1 % of it with ``success`` true, or with ``success`` false; ``success`` true
above 0.1 % is a failure of the certificate.  The certificate is local (a
gradient cannot see another basin), so ``--basins`` also runs L-BFGS-B from
each run's end: the optimum of the basin the run is in, what a local
certificate claims to be within gtol of.  The ``slow`` cases (an L-BFGS-B
solve of the 99-substep KS takes 10-30 minutes on 2 cores) run here only;
tests/test_family.py runs the others.
"""

from __future__ import annotations

import argparse
import json
import time

import _common as c  # puts the repository root on sys.path: the KS model is examples.pde_suite
from roilqr_dist import SerialBackend, resolve, solve
from roilqr_dist.config import parse_set
from roilqr_dist.initial import initial_controls
from roilqr_dist.lbfgs import lbfgs_reference

KS = "examples.pde_suite:KSSuite"
# name -> (problem, fields, slow)
CASES: dict[str, tuple[str, dict, bool]] = {
    "ks_suite": (KS, {}, True),
    "ks_suite_8_actuators": (KS, {"actuators": 8}, True),
    "ks_suite_long": (KS, {"T": 30, "dt": 0.01, "substeps": 50, "ic_seed": 1}, True),
    "ks_suite_coarse": (KS, {"dt": 0.05, "substeps": 10}, False),
    "ks_suite_coarse_8": (KS, {"dt": 0.05, "substeps": 10, "actuators": 8, "ic_seed": 2}, False),
    "ks_builtin_r001": ("kuramoto_sivashinsky", {"r": 0.01, "qT": 1.0}, False),
    "burgers_nu001": ("burgers", {"nu": 0.01, "n_nodes": 200, "dt": 0.0005, "K": 400}, False),
    "allen_cahn_orthogonal": ("allen_cahn", {"N": 20, "goal": "checkerboard"}, False),
    "burgers_bounded": (
        "burgers",
        {"nu": 0.01, "n_nodes": 200, "dt": 0.0005, "K": 400, "u_min": -0.5, "u_max": 0.5},
        False,
    ),
}
INITS = ("random", "zeros")
BOUND = 1e-3  # success must mean within 0.1 % of the optimum
OPTIMA = c.DEFAULT_OUT / "family_optima.json"


def optimum(name: str) -> dict:
    problem, fields, _ = CASES[name]
    out = {"problem": problem, "set": fields}
    for init in INITS:
        rc = resolve(problem, {**fields, "init": init})
        model = rc.build_problem()
        started = time.perf_counter()
        ref = lbfgs_reference(
            model, initial_controls(model, rc.solver), gtol=1e-9, max_iter=5000, limits=rc.solver.limits(model)
        )
        out[init] = {
            "cost": ref.cost,
            "iterations": ref.iterations,
            "simulations": ref.simulations,
            "seconds": time.perf_counter() - started,
            "message": ref.message,
        }
        print(f"{name} from {init}: {ref.cost!r} ({ref.iterations} it, {out[init]['seconds']:.0f} s)", flush=True)
    out["optimum"] = min(out[i]["cost"] for i in INITS)
    return out


def roilqr(name: str, init: str, fields: dict | None = None, with_basin: bool = False) -> dict:
    problem, case_fields, _ = CASES[name]
    rc = resolve(problem, {**case_fields, "init": init, **(fields or {})})
    model = rc.build_problem()
    started = time.perf_counter()
    res = solve(model, rc.solver, SerialBackend(model))
    seconds = time.perf_counter() - started
    basin = None
    if with_basin:  # L-BFGS-B from the run's end: the optimum of the basin the run stopped in
        ref = lbfgs_reference(model, res.controls, gtol=1e-9, max_iter=5000, limits=rc.solver.limits(model))
        basin = min(ref.cost, res.final_cost)
    return {
        "cost": res.final_cost,
        "success": res.success,
        "stop_reason": res.stop_reason,
        "iterations": res.iterations,
        "simulations": res.total_simulations,
        "certificate_simulations": res.simulations.get("certificate", 0),
        "measure": None if res.certificate is None else res.certificate.measure,
        "checks": sum(1 for r in res.records if r.certificate is not None),
        "refine_steps": sum(1 for r in res.records if r.refine_step > 0),
        "seconds": seconds,
        "basin_optimum": basin,
    }


def verdict(run: dict, best: float) -> str:
    above = run["cost"] / best - 1.0
    if run["success"]:
        return "ok" if above <= BOUND else "FALSE SUCCESS"
    return "honest failure" if above > BOUND else "ok, uncertified"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixtures", action="store_true", help="compute the L-BFGS-B optima")
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="only these cases (repeatable)")
    ap.add_argument("--quick", action="store_true", help="the fast cases; results into results/quick/")
    ap.add_argument("--set", action="append", default=[], help="solver field for every RO-ILQR run, KEY=VALUE")
    ap.add_argument("--basins", action="store_true", help="also L-BFGS-B from each run's end (its basin's optimum)")
    args = ap.parse_args()
    names = args.case or [n for n, (_, _, slow) in CASES.items() if not (args.quick and slow)]
    if args.fixtures:
        data = json.loads(OPTIMA.read_text()) if OPTIMA.exists() else {}
        for name in names:
            data[name] = optimum(name)
            data[name]["command"] = f"python benchmarks/family.py --fixtures --case {name}"
            OPTIMA.write_text(json.dumps(data, indent=1) + "\n")
        return
    extra = parse_set(args.set)
    optima = json.loads(OPTIMA.read_text())
    rows, missing = [], [n for n in names if n not in optima]
    for name in (n for n in names if n in optima):
        best = optima[name]["optimum"]
        for init in INITS:
            run = roilqr(name, init, extra, with_basin=args.basins)
            run.update(case=name, init=init, optimum=best, above=run["cost"] / best - 1.0)
            run["verdict"] = verdict(run, best)
            if run["basin_optimum"] is not None:
                run["above_basin"] = run["cost"] / run["basin_optimum"] - 1.0
                run["verdict_in_basin"] = verdict(run, run["basin_optimum"])
            rows.append(run)
            print(
                f"{name:24s} {init:6s} {run['cost']:.9g} above {run['above']:+.2e} {run['stop_reason']:18s} "
                f"{run['verdict']:15s} it {run['iterations']} checks {run['checks']} refine {run['refine_steps']} "
                f"sims {run['simulations']} ({run['certificate_simulations']} cert) {run['seconds']:.1f} s",
                flush=True,
            )
    header = ["case", "guess", "RO-ILQR cost", "L-BFGS-B optimum", "above", "stop", "verdict", "iterations"]
    header += ["checks", "refine steps", "predicted gap", "simulations (certificate)", "seconds"]
    basins = any("above_basin" in r for r in rows)
    if basins:
        header += ["its basin's L-BFGS-B optimum", "above it", "verdict in its basin"]
    body = [
        [r["case"], r["init"], f"{r['cost']:.9g}", f"{r['optimum']:.9g}", f"{r['above']:.1e}", r["stop_reason"]]
        + [r["verdict"], r["iterations"], r["checks"], r["refine_steps"], f"{r['measure']:.1e}"]
        + [f"{r['simulations']} ({r['certificate_simulations']})", f"{r['seconds']:.1f}"]
        + ([f"{r['basin_optimum']:.9g}", f"{r['above_basin']:.1e}", r["verdict_in_basin"]] if basins else [])
        for r in rows
    ]
    markdown = c.table(header, body)
    if missing:
        markdown += f"\n\nNot run (no L-BFGS-B optimum computed yet): {', '.join(missing)}."
    partial = args.quick or bool(args.case) or bool(extra)  # a subset never replaces the committed full table
    data = {"machine": c.machine(), "set": extra, "runs": rows, "not_run": missing}
    paths = c.write_results(c.DEFAULT_OUT, "family", data, markdown, quick=partial)
    print("wrote", *paths)


if __name__ == "__main__":
    main()
