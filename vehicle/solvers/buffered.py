"""A CasADi Function called on numpy buffers: the small functions of a controller step without DM.

Where it sits: under the controllers and estimators (the OCP's prediction model F and reference p_ref
on numbers, for the MPC's warm starts and the step's numbers, ``vehicle/control/ocp.py``; the
sway-aware MHE's model, ``vehicle/estimation/mhe_nav.py``). Calling a CasADi Function from Python with numbers
converts every argument and result to a DM (~50–200 µs for F(z, w, v_c, ũ_c, v̂_r), against its
~1 µs of arithmetic); :class:`Buffered` evaluates the same Function through ``Function.buffer()``
into preallocated numpy arrays (~4 µs), the same arithmetic and so the same bits.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np


class Buffered:
    """``fn(*args)`` for numbers: each argument a float or an array (flattened column-major, as
    CasADi stores a dense matrix), each result a new flat float array (a tuple of them when ``fn``
    has several outputs). Results are densified; not thread-safe (one caller at a time)."""

    def __init__(self, fn: ca.Function) -> None:
        if not all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out())):
            ins = [ca.MX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
            fn = ca.Function(fn.name(), ins, [ca.densify(o) for o in fn.call(ins)])
        if not all(fn.sparsity_in(i).is_dense() for i in range(fn.n_in())):
            raise ValueError(f"{fn.name()}: a sparse input cannot be set from a dense array")
        self.fn = fn
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buf, self._eval = fn.buffer()
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args: Any) -> Any:
        if len(args) != len(self._args):
            raise TypeError(f"{self.fn.name()} takes {len(self._args)} arguments, {len(args)} given")
        for a, v in zip(self._args, args, strict=True):
            a[:] = np.ravel(v, order="F") if np.ndim(v) > 1 else v
        self._eval()
        if self._buf.ret() != 0:
            raise RuntimeError(f"{self.fn.name()}: evaluation failed ({self._buf.ret()})")
        out = tuple(r.copy() for r in self._res)
        return out[0] if len(out) == 1 else out
