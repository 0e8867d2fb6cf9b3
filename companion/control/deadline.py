"""A wall-clock deadline for CasADi's solvers, checked at every iteration.

``sqpmethod`` and IPOPT call their ``iteration_callback`` once an iteration (and a few times
more) and stop (``User_Requested_Stop``) when it returns nonzero. IPOPT's own
``max_wall_time`` is fixed when the solver is built, while a solve's budget is not: it is a
fraction of the sampling interval in *autopilot* time, so it shrinks in wall time when the
SITL runs faster than real time, and the caller may give less. A Python callback costs about
20 us a call, more than the QPs of a warm solve (0.1-0.2 ms for 2 iterations), so the
callback is a few lines of C compiled once (:func:`companion.control.jit.compiled_c_library`):
it compares the monotonic clock with a thread-local deadline that :meth:`Deadline.start`
sets through ctypes (about 1 us). Without a C compiler it is a Python callback instead.
"""

from __future__ import annotations

import ctypes
import math
import time
from pathlib import Path

import casadi as ca

from companion.control.jit import compiled_c_library

NAME = "ibvs_deadline"

# The callback has the nlpsol's outputs as inputs (x, f, g, lam_x, lam_g, lam_p), all
# declared empty so that CasADi copies none of them, and one output: 1 = stop.
_SOURCE = r"""
#include <time.h>
typedef long long int casadi_int;
typedef double casadi_real;

static __thread double deadline_s = 1e300;
static const casadi_int empty[3] = {0, 0, 0};
static const casadi_int scalar[5] = {1, 1, 0, 1, 0};
static const char* names_in[6] = {"x", "f", "g", "lam_x", "lam_g", "lam_p"};

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

void NAME_start(double budget_s) { deadline_s = now_s() + budget_s; }
casadi_int NAME_n_in(void) { return 6; }
casadi_int NAME_n_out(void) { return 1; }
const char* NAME_name_in(casadi_int i) { return (i >= 0 && i < 6) ? names_in[i] : 0; }
const char* NAME_name_out(casadi_int i) { return i == 0 ? "stop" : 0; }
const casadi_int* NAME_sparsity_in(casadi_int i) { return empty; }
const casadi_int* NAME_sparsity_out(casadi_int i) { return scalar; }
int NAME_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {
  if (sz_arg) *sz_arg = 6;
  if (sz_res) *sz_res = 1;
  if (sz_iw) *sz_iw = 0;
  if (sz_w) *sz_w = 0;
  return 0;
}
int NAME(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {
  if (res[0]) res[0][0] = now_s() > deadline_s ? 1.0 : 0.0;
  return 0;
}
""".replace("NAME", NAME)


class _PyDeadline(ca.Callback):
    """The same callback in Python (no compiler): 1 once the deadline has passed."""

    def __init__(self) -> None:
        ca.Callback.__init__(self)
        self.at = math.inf
        self.construct(f"{NAME}_py", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity(0, 0)

    def eval(self, arg: list[ca.DM]) -> list[int]:
        return [int(time.perf_counter() > self.at)]


class Deadline:
    """The ``iteration_callback`` of the solvers of one process (:attr:`function`), and the
    per-thread deadline it checks: :meth:`start` before each solver call."""

    def __init__(self, cache_dir: str | Path) -> None:
        lib = compiled_c_library(NAME, _SOURCE, cache_dir)
        self._py: _PyDeadline | None = None
        if lib is None:
            self._py = _PyDeadline()
            self.function: ca.Function = self._py
            return
        self._start = ctypes.CDLL(str(lib))[f"{NAME}_start"]
        self._start.argtypes = [ctypes.c_double]
        self._start.restype = None
        self.function = ca.external(NAME, str(lib))

    def start(self, budget_s: float) -> None:
        """The solver calls of this thread stop once ``budget_s`` (s, wall) have passed."""
        if self._py is not None:
            self._py.at = time.perf_counter() + budget_s
        else:
            self._start(budget_s)


_shared: dict[str, Deadline] = {}


def deadline(cache_dir: str | Path) -> Deadline:
    """The process's :class:`Deadline` (one library, its deadline per thread)."""
    key = str(Path(cache_dir).expanduser())
    if key not in _shared:
        _shared[key] = Deadline(cache_dir)
    return _shared[key]
