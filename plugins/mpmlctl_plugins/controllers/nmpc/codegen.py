"""Compile the NMPC's CasADi function to C once per machine, also mapped over a batch of controllers.

The generated C is compiled with gcc and cached on disk by ``mpmlctl.leo.compiled`` (cache dir
``$MPMLCTL_CACHE_DIR`` or ``~/.cache/mpmlctl``, keyed by a hash of the generated source, the compiler
command and the CasADi version; written to a temporary file and renamed into place, so concurrent
builds never see a partial library). A second process only regenerates the source to hash it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.leo.compiled import CompiledFunction

NativeFunction = Callable[..., list[FloatArray]]
"""Called with flat float arrays (CasADi column-major), returns flat arrays (possibly reused buffers)."""

MAX_CHUNK = 64
"""The largest mapped size; a batch is split into power-of-two chunks up to this (10 = 8 + 2)."""


def native(f: ca.Function, compile: bool) -> tuple[NativeFunction, bool]:
    """``f`` as a numpy callable: compiled C when ``compile`` (and a C compiler exists), else CasADi's VM.

    Returns the callable and whether it runs compiled code. The compiled callable returns its own
    output buffers, which the next call overwrites.
    """
    if compile:
        compiled = CompiledFunction(f)
        return compiled.call_views, compiled.native

    shapes = [f.size_in(i) for i in range(f.n_in())]

    def call(*args: FloatArray) -> list[FloatArray]:
        out = f.call(
            [np.asarray(a, dtype=float).reshape(shape, order="F") for a, shape in zip(args, shapes, strict=True)]
        )
        return [np.asarray(o, dtype=float).ravel(order="F") for o in out]

    return call, False


@functools.cache
def chunks(size: int) -> list[int]:
    """``size`` as a sum of powers of two up to ``MAX_CHUNK``, largest first (cached: do not change it)."""
    parts = []
    while size:
        b = min(MAX_CHUNK, 1 << (size.bit_length() - 1))
        parts.append(b)
        size -= b
    return parts


class Batched:
    """``f`` evaluated for many instances: one call of ``f.map(b)`` per chunk of b instances.

    A mapped function runs the same generated C per instance, so every instance gets exactly the
    outputs a call of ``f`` alone gives. Each chunk size is built (and disk-cached) on first use.
    """

    def __init__(self, f: ca.Function, compile: bool) -> None:
        self.function = f
        self.compile = compile
        self._by_size: dict[int, NativeFunction] = {}
        self.compiled = self._sized(1)[1]

    def _sized(self, b: int) -> tuple[NativeFunction, bool]:
        built = native(self.function if b == 1 else self.function.map(b), self.compile)
        self._by_size[b] = built[0]
        return built

    def __call__(self, inputs: Sequence[FloatArray]) -> list[FloatArray]:
        """``inputs[j]`` stacks input j of every instance along axis 0 (C-contiguous, any trailing shape).

        Returns output j of every instance as a (B, size) array (CasADi column-major within a row):
        views of the compiled buffers when the batch is one chunk, valid until the next call.
        """
        size = len(inputs[0])
        parts: list[list[FloatArray]] = []
        start = 0
        for b in chunks(size):
            call = self._by_size.get(b) or self._sized(b)[0]
            out = call(*[a[start : start + b].ravel() for a in inputs])
            parts.append([o.reshape(b, -1) for o in out])
            start += b
        if len(parts) == 1:
            return parts[0]
        return [np.concatenate(outputs) for outputs in zip(*parts, strict=True)]
