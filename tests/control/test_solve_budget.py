"""Every solve returns within its budget: the deadline stops the SQP and IPOPT attempts."""

from __future__ import annotations

import dataclasses
import time

import casadi as ca
import numpy as np
import pytest

from companion.control import design as design_mod
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.deadline import deadline
from companion.control.nmpc import RobustNMPC, SolveStatus, with_solver

# One SQP iteration (or IPOPT's) past the deadline, and the fallback: interpreted, loaded host.
OVERRUN_S = 0.03


@pytest.fixture(scope="module")
def infeasible(paper_config) -> tuple[RobustNMPC, RobustNMPC]:
    """The paper's problem with the hard terminal constraint, infeasible from s(0) at T = 0.4 s:
    every attempt fails and the IPOPT rescue runs to its iteration limit. Interpreted (no jit),
    with and without a time limit of its own."""
    control = dataclasses.replace(
        paper_config, terminal=dataclasses.replace(paper_config.terminal, mode="hard")
    )
    d = design_mod.design(control, 1.0)
    build = lambda limit: RobustNMPC(  # noqa: E731
        with_solver(control, jit=False, qpsol="qpoases", time_limit_s=limit), d
    )
    return build(10.0), build(0.02)


def _timed(nmpc: RobustNMPC, budget_s: float | None) -> tuple[float, object]:
    nmpc.reset()
    t0 = time.perf_counter()
    res = nmpc.solve(S0, t_s=0.0, budget_s=budget_s)
    return time.perf_counter() - t0, res


def test_an_infeasible_solve_stops_at_its_budget(infeasible) -> None:
    unlimited, limited = infeasible
    free_s, free = _timed(unlimited, None)
    assert free.used_fallback and free.status in (SolveStatus.FAILED, SolveStatus.INFEASIBLE)
    for nmpc, budget in ((unlimited, 0.02), (limited, None)):
        took_s, res = _timed(nmpc, budget)
        assert res.used_fallback  # never without an input
        assert took_s <= 0.02 + OVERRUN_S, (took_s, free_s, res.message)
        # Stopped well before the free solve's end (about 50 ms here, 34 ms once beside a CPU
        # hog, against 21 ms stopped): half of it was too thin a margin on a loaded host.
        assert took_s < 0.8 * free_s, (took_s, free_s)


def test_ipopt_stops_at_the_deadline() -> None:
    x = ca.SX.sym("x", 30)
    nlp = {"x": x, "f": ca.sum1((x - 1) ** 4) + ca.sum1(ca.sin(3 * x) ** 2), "g": ca.sum1(x**2)}
    clock = deadline("~/.cache/ibvs-companion/jit")
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
    solver = ca.nlpsol("s", "ipopt", nlp, opts | {"iteration_callback": clock.function})
    clock.start(10.0)
    solver(x0=5 * np.ones(30), lbg=4, ubg=4)
    assert solver.stats()["success"]
    clock.start(0.0)
    solver(x0=5 * np.ones(30), lbg=4, ubg=4)
    assert solver.stats()["return_status"] == "User_Requested_Stop"
    assert solver.stats()["iter_count"] == 0
