"""Robust NMPC of the IBVS model: model, offline design, solver, setpoints (docs/model.md 4-7).

Modules, one job each:

- ``config``      -- the ``control:`` profile section as frozen dataclasses.
- ``model``       -- f(x, u) of docs/model.md section 4, written once for numpy and CasADi; RK4.
- ``visibility``  -- target points in the *real* image, projected through the attitude implied
  by h (beyond the paper).
- ``design``      -- the offline design of Remark 1 (K, P, eps, L, margins, conditions).
- ``design_cli``  -- ``companion design --profile P``.
- ``nmpc``        -- :class:`RobustNMPC`, Algorithm 1 on problem P, never raising in the loop.
- ``nmpc_problem`` -- problem P as a CasADi NLP: its decision vector's layout, bounds, cost.
- ``nmpc_backends`` -- the solvers of P (nlpsol, the generated C SQP, Opti) and their options.
- ``source_edits`` -- the edits of the generated solver's C source (its report, qrqp's speed-ups).
- ``setpoints``   -- (h, psidot) -> attitude / velocity targets for the autopilot.
- ``closed_loop`` -- a closed-loop simulator on the numpy model with bounded disturbances.
"""
