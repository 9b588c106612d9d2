"""A test-only solver, the payoff of one folder per method: particles that feel gravity
and the box's walls and nothing else (no pressure, no viscosity), stepped by symplectic
Euler at the scene's ``time_step``. Its whole code is this folder: ``solver.py`` (the
solver), ``consts.py`` (its record), ``numba.py`` (its kernel); it is made a solver by one
call, ``hybridfluid.solver.register(Ballistic)`` (see ``tests/test_solver_contract.py``).

The motion has a closed form, which the tests check: after n steps of dt from rest,
v_n = n g dt and x_n = x_0 + g dt^2 n (n + 1) / 2 (symplectic Euler's own sum).
"""

from __future__ import annotations

from .solver import Ballistic

__all__ = ["Ballistic"]
