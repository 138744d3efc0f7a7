#!/usr/bin/env python3
"""Re-solve `vpd control solve --lateral` problems with CasADi + IPOPT and compare.

For each of a few states it asks vpd for the plan and the exact objective (`--json`), rebuilds that
objective from the JSON alone in CasADi (the same terms, weights, bounds and final t), solves it
with IPOPT, and prints both costs and solve times. It needs `casadi` (pip install casadi); it is
not part of the test suite.

    python3 crates/vpd-control/benches/casadi_lateral.py [--vpd PATH] [--repeat 20]
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time

import casadi as ca


def vpd_solve(vpd, state, speed):
    out = subprocess.run(
        [vpd, "control", "solve", "--lateral", "--state", ",".join(map(str, state)), "--speed-mps", str(speed), "--json"],
        check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(out)


def build(spec):
    """The objective of an ObjectiveSpec as a CasADi NLP in the N controls (states by rollout)."""
    n, nx = spec["horizon"], len(spec["states"])
    A, B, c = ca.DM(spec["a"]), ca.DM(spec["b"]), ca.DM(spec["c"])
    x0, xr, q, r, t = ca.DM(spec["x0"]), ca.DM(spec["x_ref"]), spec["q_diag"], spec["r"], spec["t"]
    u = ca.SX.sym("u", n)
    xs = [x0]
    for k in range(n):
        xs.append(ca.mtimes(A, xs[k]) + B * u[k] + c)
    J = 0
    for term in spec["terms"]:
        p, name = term["params"], term["name"]
        if name == "tracking":
            for x in xs:
                e = x - xr
                J += sum(q[i] * e[i] ** 2 for i in range(nx))
        elif name == "effort":
            J += r * ca.sumsqr(u)
        elif name == "steer_log_barrier":
            J += -(1.0 / t) * sum(ca.log(u[k] - p["lo"]) + ca.log(p["hi"] - u[k]) for k in range(n))
        elif name == "offset_exp_barrier":
            # The cap (a Taylor continuation beyond exponent 15) is never reached by in-lane states.
            J += sum(p["q1"] * ca.exp(p["q2"] * p["s"] * (xs[k + 1][0] - xs[k][0])) for k in range(n))
        else:
            raise SystemExit(f"unknown term {name}")
    lo = [-math.pi / 6 + 1e-12] * n
    hi = [math.pi / 6 - 1e-12] * n
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-10, "ipopt.sb": "yes"}
    return ca.nlpsol("lateral", "ipopt", {"x": u, "f": J}, opts), lo, hi, n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_vpd = os.environ.get("VPD_BIN", "vpd")
    ap.add_argument("--vpd", default=default_vpd)
    ap.add_argument("--repeat", type=int, default=20)
    a = ap.parse_args()
    cases = [([1.0, 0, 0, 0], 20.0), ([-0.5, 0, 0.03, 0], 25.0), ([0.3, 0.2, -0.02, 0.05], 15.0), ([1.5, 0, 0.1, 0], 30.0)]
    rows = []
    for state, speed in cases:
        v = vpd_solve(a.vpd, state, speed)
        solver, lo, hi, n = build(v["objective"])
        times = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            res = solver(x0=[0.0] * n, lbx=lo, ubx=hi)
            times.append((time.perf_counter() - t0) * 1e6)
        stats = solver.stats()
        times.sort()
        ipopt_cost = float(res["f"])
        rows.append({
            "state": state, "speed": speed,
            "cilqr_cost": v["cost"], "ipopt_cost": ipopt_cost,
            "rel_diff": (v["cost"] - ipopt_cost) / abs(ipopt_cost),
            "cilqr_us": v["report"]["solve_time_us"], "ipopt_us_median": times[len(times) // 2],
            "ipopt_iterations": stats.get("iter_count"), "ipopt_status": stats.get("return_status"),
            "max_u_diff": max(abs(x - y) for x, y in zip(v["plan"]["controls"], res["x"].full().ravel())),
        })
    json.dump({"casadi": ca.__version__, "cases": rows}, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
