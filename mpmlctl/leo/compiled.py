"""CasADi functions compiled to C and called through ctypes with preallocated buffers.

A CasADi ``Function`` call from Python costs about 10-20 us; the generated C called through ctypes
costs about 1-2 us. The shared library is cached on disk under ``$MPMLCTL_CACHE_DIR`` (default
``~/.cache/mpmlctl``), keyed by a hash of the generated source and the compiler command, so a
process compiles a function once per machine. Without a C compiler, calls go through CasADi.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from mpmlctl.contracts import FloatArray

CFLAGS = ("-O3", "-fPIC", "-shared", "-fno-math-errno")
"""-fno-math-errno lets gcc inline sqrt and pair sin/cos; results stay IEEE (no -ffast-math)."""
_DoubleP = ctypes.POINTER(ctypes.c_double)


def cache_dir() -> Path:
    """Directory for compiled functions: ``$MPMLCTL_CACHE_DIR`` or ``~/.cache/mpmlctl``."""
    env = os.environ.get("MPMLCTL_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "mpmlctl"


def _generate(f: ca.Function, directory: Path) -> str:
    name = f"{f.name()}_gen.c"
    cg = ca.CodeGenerator(name, {"with_header": False, "casadi_int": "long long int", "casadi_real": "double"})
    cg.add(f)
    cg.generate(str(directory) + os.sep)
    return (directory / name).read_text()


def _compiler() -> str | None:
    wanted = os.environ.get("CC")
    return shutil.which(wanted) if wanted else shutil.which("gcc") or shutil.which("cc")


@functools.cache
def _warn_no_compiler(wanted: str | None) -> None:
    """Once per process (and per $CC): every later function falls back the same way."""
    missing = f"$CC ({wanted}) is not on PATH" if wanted else "no C compiler (gcc or cc) on PATH"
    warnings.warn(
        f"{missing}: CasADi functions run through CasADi's own virtual machine, about 10x slower;"
        " install gcc or set CC to use compiled C",
        stacklevel=3,
    )


def compile_source(name: str, source: str, link: Sequence[str] = ()) -> Path | None:
    """Compile C ``source`` into a cached shared library ``name_<hash>.so``; None without a C compiler.

    ``link`` lists extra libraries to link against (paths). A failed compilation warns and returns None.
    """
    compiler = _compiler()
    if compiler is None:
        return None
    root = cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    recipe = "\n".join([source, compiler, *CFLAGS, *link, ca.CasadiMeta.version()])
    target = root / f"{name}_{hashlib.sha256(recipe.encode()).hexdigest()[:20]}.so"
    if target.exists():
        return target
    with tempfile.TemporaryDirectory(dir=root) as tmp:
        c_file = Path(tmp) / "f.c"
        c_file.write_text(source)
        built = Path(tmp) / "f.so"
        result = subprocess.run(
            [compiler, *CFLAGS, str(c_file), "-o", str(built), *link, "-lm"], capture_output=True, text=True
        )
        if result.returncode != 0:
            warnings.warn(f"compiling {name} failed: {result.stderr[:200]}", stacklevel=2)
            return None
        os.replace(built, target)  # atomic: concurrent processes never see a partial library
    return target


def build_library(f: ca.Function) -> Path | None:
    """Generate and compile ``f``; return the cached shared library, or None without a C compiler."""
    if _compiler() is None:
        _warn_no_compiler(os.environ.get("CC"))
        return None
    with tempfile.TemporaryDirectory() as tmp:
        source = _generate(f, Path(tmp))
    return compile_source(f.name(), source)


class CompiledFunction:
    """Call a CasADi Function on dense numpy vectors through its compiled C code.

    Every input and output is treated as a flat column (dense); outputs are returned as fresh arrays.
    """

    def __init__(self, f: ca.Function) -> None:
        self.function = f
        self.name: str = f.name()
        self._n_in = f.n_in()
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i in range(f.n_in()):
            if f.nnz_in(i) != f.numel_in(i):
                raise ValueError(f"{self.name}: input {i} is sparse; CompiledFunction needs dense inputs")
        library = build_library(f)
        self.native = library is not None
        if library is None:
            return
        self._lib = ctypes.CDLL(str(library))
        fn = getattr(self._lib, self.name)
        fn.argtypes = [
            ctypes.POINTER(_DoubleP),
            ctypes.POINTER(_DoubleP),
            ctypes.POINTER(ctypes.c_longlong),
            _DoubleP,
            ctypes.c_int,
        ]
        fn.restype = ctypes.c_int
        self._fn = fn
        self._arg = (_DoubleP * max(f.sz_arg(), 1))()
        self._res = (_DoubleP * max(f.sz_res(), 1))()
        for i, buf in enumerate(self._in):
            self._arg[i] = buf.ctypes.data_as(_DoubleP)
        for i, buf in enumerate(self._out):
            self._res[i] = buf.ctypes.data_as(_DoubleP)
        self._iw = (ctypes.c_longlong * max(f.sz_iw(), 1))()
        self._w_buf = np.zeros(max(f.sz_w(), 1))
        self._w = self._w_buf.ctypes.data_as(_DoubleP)

    def __call__(self, *args: FloatArray) -> list[FloatArray]:
        return [o.copy() for o in self.call_views(*args)]

    def call_views(self, *args: FloatArray) -> list[FloatArray]:
        """Like calling, but returns the output buffers themselves: valid until the next call."""
        if len(args) != self._n_in:
            raise ValueError(f"{self.name} takes {self._n_in} inputs, got {len(args)}")
        if not self.native:
            out = self.function.call([np.asarray(a, dtype=float) for a in args])
            return [np.asarray(o, dtype=float).ravel(order="F") for o in out]
        for buf, a in zip(self._in, args, strict=True):
            buf[:] = a
        if self._fn(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise FloatingPointError(f"{self.name}: the compiled function reported an error")
        return self._out
