#!/usr/bin/env python3
"""Reference solutions of the continuous and discrete algebraic Riccati equations.

Role: generates `riccati_reference.json`, against which `inner-loop/tests/riccati_reference.rs`
checks the crate's solvers (`inner_loop::riccati`). Uses numpy and scipy.linalg
(`solve_continuous_are`, `solve_discrete_are`, cross term via `s=`).

Usage: python3 riccati_reference.py [OUTPUT_JSON]   (default: riccati_reference.json beside this file)
"""
import json
import os
import sys

import numpy as np
import scipy
import scipy.linalg as sla

IXX = 4.0e-3
IZZ = 8.4e-3
DT = 0.002
EPS = 1.0e-4


def double_integrator(inertia):
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[0.0], [1.0 / inertia]])
    return a, b


def zoh_double_integrator(inertia, dt):
    a = np.array([[1.0, dt], [0.0, 1.0]])
    b = np.array([[dt * dt / (2.0 * inertia)], [dt / inertia]])
    return a, b


def case(name, kind, a, b, q, r, s=None):
    if kind == "care":
        p = sla.solve_continuous_are(a, b, q, r, s=s)
        sv = np.zeros((a.shape[0], b.shape[1])) if s is None else s
        k = np.linalg.solve(r, b.T @ p + sv.T)
    else:
        p = sla.solve_discrete_are(a, b, q, r, s=s)
        sv = np.zeros((a.shape[0], b.shape[1])) if s is None else s
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a + sv.T)
    return {
        "name": name,
        "kind": kind,
        "a": a.tolist(),
        "b": b.tolist(),
        "q": q.tolist(),
        "r": r.tolist(),
        "s": None if s is None else s.tolist(),
        "p": p.tolist(),
        "k": k.tolist(),
    }


def relaxed(a, b, q, r, eps):
    return q + eps * a.T @ a, r + eps * b.T @ b, eps * a.T @ b


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(os.path.abspath(__file__)), "riccati_reference.json")
    cases = []
    q_rp = np.diag([200.0, 2.0])
    q_yaw = np.diag([20.0, 2.0])
    r1 = np.array([[1.0]])

    a, b = double_integrator(IXX)
    cases.append(case("care_di_roll", "care", a, b, q_rp, r1))
    qr, rr, n = relaxed(a, b, q_rp, r1, EPS)
    cases.append(case("care_di_roll_relaxed_paper", "care", a, b, qr, rr))
    cases.append(case("care_di_roll_relaxed_exact", "care", a, b, qr, rr, s=n))
    a, b = double_integrator(IZZ)
    cases.append(case("care_di_yaw", "care", a, b, q_yaw, r1))

    ad, bd = zoh_double_integrator(IXX, DT)
    cases.append(case("dare_di_roll_zoh", "dare", ad, bd, q_rp * DT, r1 * DT))
    a, b = double_integrator(IXX)
    qr, rr, _ = relaxed(a, b, q_rp, r1, EPS)
    cases.append(case("dare_di_roll_zoh_relaxed", "dare", ad, bd, qr * DT, rr * DT))
    ad, bd = zoh_double_integrator(IZZ, DT)
    cases.append(case("dare_di_yaw_zoh", "dare", ad, bd, q_yaw * DT, r1 * DT))

    rng = np.random.default_rng(20250101)
    b4 = rng.standard_normal((4, 2))
    m = rng.standard_normal((4, 4))
    q4 = m @ m.T + 0.5 * np.eye(4)
    r2 = np.array([[2.0, 0.3], [0.3, 1.0]])
    s4 = 0.1 * rng.standard_normal((4, 2))
    a_unstable = rng.standard_normal((4, 4)) + 0.5 * np.eye(4)
    a_stable = rng.standard_normal((4, 4))
    a_stable = a_stable - (np.max(np.linalg.eigvals(a_stable).real) + 0.5) * np.eye(4)
    cases.append(case("care_random_stable_4x4", "care", a_stable, b4, q4, r2))
    cases.append(case("care_random_unstable_4x4", "care", a_unstable, b4, q4, r2))
    cases.append(case("care_random_unstable_4x4_cross", "care", a_unstable, b4, q4, r2, s=s4))
    qr, rr, n = relaxed(a_unstable, b4, q4, r2, 0.05)
    cases.append(case("care_random_unstable_4x4_relaxed_exact", "care", a_unstable, b4, qr, rr, s=n))

    ad_unstable = rng.standard_normal((4, 4)) * 0.6
    ad_unstable += (1.2 - np.max(np.abs(np.linalg.eigvals(ad_unstable)))) * np.eye(4) * 0.0
    ad_unstable = ad_unstable * (1.3 / np.max(np.abs(np.linalg.eigvals(ad_unstable))))
    ad_stable = ad_unstable * (0.8 / 1.3)
    cases.append(case("dare_random_stable_4x4", "dare", ad_stable, b4, q4, r2))
    cases.append(case("dare_random_unstable_4x4", "dare", ad_unstable, b4, q4, r2))
    cases.append(case("dare_random_unstable_4x4_cross", "dare", ad_unstable, b4, q4, r2, s=s4))

    doc = {
        "generator": "inner-loop/tests/reference/riccati_reference.py",
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "cases": cases,
    }
    with open(out, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
