"""Compiled CasADi functions: same numbers as CasADi, cached under MPMLCTL_CACHE_DIR."""

from __future__ import annotations

import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from mpmlctl.leo.compiled import CompiledFunction, _warn_no_compiler, cache_dir


def _function() -> ca.Function:
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 2)
    return ca.Function("probe_fn", [x, u], [ca.sin(x) * u[0] + u[1], ca.sum1(x)])


def test_cache_dir_follows_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPMLCTL_CACHE_DIR", str(tmp_path))
    assert cache_dir() == tmp_path
    f = CompiledFunction(_function())
    assert f.native
    assert list(tmp_path.glob("probe_fn_*.so"))


def test_compiled_matches_casadi(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPMLCTL_CACHE_DIR", str(tmp_path))
    f = _function()
    compiled = CompiledFunction(f)
    x, u = np.array([0.1, 0.2, 0.3]), np.array([2.0, -1.0])
    out = compiled(x, u)
    np.testing.assert_allclose(out[0], np.asarray(f(x, u)[0]).ravel(), rtol=0, atol=1e-15)
    assert out[1][0] == pytest.approx(0.6)
    # outputs are fresh arrays, not views of the buffers
    out[0][:] = 0.0
    assert compiled(x, u)[0][0] != 0.0


def test_without_compiler_falls_back_to_casadi(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPMLCTL_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    _warn_no_compiler.cache_clear()
    with pytest.warns(UserWarning, match=r"\$CC \(/nonexistent/cc\) is not on PATH: .* CasADi's own virtual machine"):
        compiled = CompiledFunction(_function())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process: the second function falls back silently
        assert not CompiledFunction(_function()).native
    assert not compiled.native
    assert not list(tmp_path.glob("*.so"))
    x, u = np.array([0.1, 0.2, 0.3]), np.array([2.0, -1.0])
    np.testing.assert_allclose(compiled(x, u)[0], 2.0 * np.sin(x) - 1.0, rtol=0, atol=1e-15)
