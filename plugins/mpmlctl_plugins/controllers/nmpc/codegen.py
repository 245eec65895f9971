"""Compile the NMPC's CasADi functions to C once per machine.

The generated C is compiled with gcc and cached on disk by ``mpmlctl.leo.compiled`` (cache dir
``$MPMLCTL_CACHE_DIR`` or ``~/.cache/mpmlctl``, keyed by a hash of the generated source, the compiler
command and the CasADi version; written to a temporary file and renamed into place, so concurrent
builds never see a partial library). A second process only regenerates the source to hash it.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.leo.compiled import CompiledFunction

NativeFunction = Callable[..., list[FloatArray]]
"""Called with flat float arrays (CasADi column-major), returns flat arrays."""


def native(f: ca.Function, compile: bool) -> tuple[NativeFunction, bool]:
    """``f`` as a numpy callable: compiled C when ``compile`` (and a C compiler exists), else CasADi's VM.

    Returns the callable and whether it runs compiled code.
    """
    if compile:
        compiled = CompiledFunction(f)
        return compiled, compiled.native

    def call(*args: FloatArray) -> list[FloatArray]:
        out = f.call([np.asarray(a, dtype=float) for a in args])
        return [np.asarray(o, dtype=float).ravel(order="F") for o in out]

    return call, False
