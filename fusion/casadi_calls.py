"""Fast casadi evaluation from Python, for the prior's hot paths: a function evaluated in place on
numpy buffers (:class:`BufferedCall`), and a function compiled to machine code once per process
(:func:`compiled`)."""

from __future__ import annotations

import tempfile
from collections.abc import Callable

import casadi as ca
import numpy as np

COMPILED: dict[tuple, ca.Function] = {}  # this process's compiled functions, by what they were built from


class BufferedCall:
    """``function`` evaluated in place through casadi's ``FunctionBuffer`` on preallocated numpy
    arrays: about 5 µs a call from Python, against 40 µs for ``function(x, u)`` and as much again
    for converting its DM results to numpy — most of a single 60 Hz step's cost in the EKF and the
    controller. The function itself is evaluated (a wrapper around it, e.g. one densifying its
    outputs, would run in casadi's virtual machine even where the function is compiled: 4× slower
    for the controller's forecast), so the numbers are the same. Inputs are dense; each output comes
    back as a fresh dense array of its casadi shape, its structural zeros 0. One set of buffers:
    not for sharing between threads."""

    def __init__(self, function: ca.Function) -> None:
        if not all(function.sparsity_in(i).is_dense() for i in range(function.n_in())):
            raise ValueError(f"{function.name()} has a sparse input; in-place evaluation here takes dense ones")
        self._ins = [np.zeros(function.numel_in(i)) for i in range(function.n_in())]
        sparsities = [function.sparsity_out(i) for i in range(function.n_out())]
        self._outs = [np.zeros(sp.nnz()) for sp in sparsities]
        self._shapes = [sp.size() for sp in sparsities]
        # the (rows, columns) of each output's stored entries
        self._where = [tuple(np.array(i, dtype=int) for i in sp.get_triplet()) for sp in sparsities]
        self._buffer, self._evaluate = function.buffer()
        for i, a in enumerate(self._ins):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self._outs):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        for buffer, arg in zip(self._ins, args):
            buffer[:] = np.ravel(arg, order="F")  # casadi's matrices are column-major
        self._evaluate()
        results = []
        for values, shape, where in zip(self._outs, self._shapes, self._where):
            out = np.zeros(shape)
            out[where] = values
            results.append(out)
        return results




def compiled(key: tuple, build: Callable[[], ca.Function]) -> ca.Function:
    """``build()`` compiled to machine code by the system's C compiler, once per process and ``key``
    (about 0.2 s), for the hot paths whose casadi work outweighs the call's own overhead (about 40 µs
    from Python): the controller's forecast (its fold over the horizon, mapped over the sigma
    points, about a quarter of casadi's virtual machine's time) and the smoother's linearisation
    (the step's Jacobian mapped over a window or a trial, a third); without a working compiler, as built."""
    if key not in COMPILED:
        function = build()
        try:
            with tempfile.TemporaryDirectory(prefix="pivot-casadi-") as folder:  # loaded before it is removed
                args = function.mx_in()
                COMPILED[key] = ca.Function(f"{function.name()}_jit", args, function.call(args),
                                             {"jit": True, "compiler": "shell", "jit_temp_suffix": True,
                                              "jit_cleanup": False,
                                              "jit_options": {"flags": ["-O2"], "directory": folder, "cleanup": False}})
        except RuntimeError:  # no C compiler (or it failed): casadi's virtual machine, the same numbers
            COMPILED[key] = function
    return COMPILED[key]
