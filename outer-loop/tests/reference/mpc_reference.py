#!/usr/bin/env python3
"""Independent solutions of the outer-loop MPC's conic QP (cvxpy + ECOS).

Role: generates `mpc_reference.json`, against which `outer-loop/tests/mpc_reference.rs`
checks `outer_loop::mpc::Mpc::solve` (Clarabel). The Rust side exports, per case, the QP
it hands to Clarabel (`Mpc::qp_data`) in Clarabel's standard form

    minimise  1/2 x'P x + q'x   subject to   A x + s = b,   s in K,
    K = R+^{n_lin} x SOC(3)^{N_u} (x SOC(4)^{N_u}: the thrust ceiling of specific-thrust
    inputs)   (blocks listed in `cones`, in row order),

with P given as its upper triangle. This script rebuilds the problem from those matrices
with its own reading of the cone encoding (s = b - A x; nonnegative rows s >= 0; second-
order blocks s_0 >= ||s_1..||), solves it with ECOS (interior point, not Clarabel: the
solver is passed explicitly because cvxpy's default may be Clarabel itself), checks
feasibility, and reports which constraint kinds are active at the optimum.

Needs: numpy, scipy, cvxpy, ecos  (cvxpy >= 1.6 no longer installs ECOS itself).

Usage: python3 mpc_reference.py CASES_JSON OUTPUT_JSON
  CASES_JSON is written by the Rust test (`cargo test --release -p outer-loop --test
  mpc_reference`, with QUADRIG_PYTHON set); to refresh the committed reference run that
  test with QUADRIG_UPDATE_REFERENCE=1 as well.
"""
import json
import sys

import cvxpy as cp
import ecos
import numpy as np
import scipy.sparse as sp

# ECOS tolerances (its defaults are 1e-8 / 1e-8 / 1e-8).
ECOS_OPTS = dict(abstol=1e-9, reltol=1e-9, feastol=1e-9, max_iters=500)
# A nonnegative row is active when its slack is below this (absolute, in the row's units:
# N for thrust, m/s for speed); a cone is active when s_0 - ||s_rest|| is below it.
ACTIVE_TOL = 1e-6


def coo(m):
    return sp.coo_matrix(
        (np.array(m["vals"], dtype=float), (np.array(m["rows"]), np.array(m["cols"]))),
        shape=(m["nrows"], m["ncols"]),
    ).toarray()


def solve_case(case):
    qp = case["qp"]
    pu = coo(qp["p_upper"])
    p = pu + pu.T - np.diag(np.diag(pu))
    q = np.array(qp["q"], dtype=float)
    a = coo(qp["a"])
    b = np.array(qp["b"], dtype=float)
    kinds = qp["row_kinds"]
    n = q.size
    assert a.shape == (b.size, n) and p.shape == (n, n) and len(kinds) == b.size

    x = cp.Variable(n)
    s = b - a @ x
    cons = []
    blocks = []
    row = 0
    for blk in qp["cones"]:
        d = blk["dim"]
        if blk["kind"] == "nonnegative":
            if d > 0:
                cons.append(s[row : row + d] >= 0)
        elif blk["kind"] == "second_order":
            cons.append(cp.SOC(s[row], s[row + 1 : row + d]))
        else:
            raise ValueError(f"unknown cone {blk['kind']}")
        blocks.append((blk["kind"], row, d))
        row += d
    assert row == b.size, "cone dimensions do not cover the rows"

    obj = 0.5 * cp.quad_form(x, cp.psd_wrap(p)) + q @ x
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.ECOS, **ECOS_OPTS)
    if prob.status != cp.OPTIMAL:
        raise RuntimeError(f"{case['name']}: ECOS status {prob.status}")
    xv = np.asarray(x.value, dtype=float)
    sv = b - a @ xv
    objective = float(0.5 * xv @ p @ xv + q @ xv)

    active = set()
    worst_violation = 0.0
    for kind, r0, d in blocks:
        if kind == "nonnegative":
            for i in range(r0, r0 + d):
                worst_violation = max(worst_violation, -sv[i])
                if sv[i] <= ACTIVE_TOL:
                    active.add(kinds[i])
        else:
            margin = sv[r0] - np.linalg.norm(sv[r0 + 1 : r0 + d])
            worst_violation = max(worst_violation, -margin)
            if margin <= ACTIVE_TOL:
                active.add(kinds[r0])
    if worst_violation > 1e-7:
        raise RuntimeError(f"{case['name']}: constraint violation {worst_violation:e}")

    # Third, solver-free check: if the unconstrained minimiser (P x = -q) is feasible it is
    # the optimum, and ECOS must have found it.
    x_free = np.linalg.solve(p, -q)
    s_free = b - a @ x_free
    free_feasible = True
    for kind, r0, d in blocks:
        if kind == "nonnegative":
            free_feasible &= bool(np.all(s_free[r0 : r0 + d] > 0.0))
        else:
            free_feasible &= bool(s_free[r0] > np.linalg.norm(s_free[r0 + 1 : r0 + d]))
    free_dev = float(np.max(np.abs(xv - x_free))) if free_feasible else None
    if free_feasible and free_dev > 1e-6 * max(1.0, float(np.max(np.abs(x_free)))):
        raise RuntimeError(f"{case['name']}: ECOS misses the unconstrained optimum by {free_dev:e}")

    nu = case["control_horizon"]
    ur0 = case["qp"]["reference_inputs"][0]
    delta0 = [float(xv[0]), float(xv[nu]), float(xv[2 * nu])]
    first = [ur0[k] + delta0[k] for k in range(3)]
    out = dict(case)
    out["reference"] = {
        "solver": "ECOS",
        "solver_version": ecos.__version__,
        "cvxpy_version": cp.__version__,
        "numpy_version": np.__version__,
        "status": prob.status,
        "objective": objective,
        "x": xv.tolist(),
        "first_delta_input": delta0,
        "first_input": first,
        "active_kinds": sorted(active),
        "worst_violation": float(worst_violation),
        "unconstrained_optimum_feasible": free_feasible,
        "max_deviation_from_unconstrained_optimum": free_dev,
    }
    return out


def main():
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    with open(sys.argv[1]) as f:
        doc = json.load(f)
    cases = [solve_case(c) for c in doc["cases"]]
    for c in cases:
        r = c["reference"]
        print(
            f"{c['name']:32} J = {r['objective']:+.9e}  u0 = "
            + ", ".join(f"{v:+.6f}" for v in r["first_input"])
            + f"  active: {','.join(r['active_kinds']) or '-'}"
            + (
                f"  |x - x_free| = {r['max_deviation_from_unconstrained_optimum']:.1e}"
                if r["unconstrained_optimum_feasible"]
                else ""
            )
        )
    out = {
        "about": "Outer-loop MPC QPs (exported by outer_loop::mpc::Mpc::qp_data) and their "
        "ECOS solutions via cvxpy; generated by mpc_reference.py, checked by "
        "outer-loop/tests/mpc_reference.rs.",
        "cases": cases,
    }
    with open(sys.argv[2], "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
