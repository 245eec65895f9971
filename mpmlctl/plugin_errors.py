"""Failures of plugin code reported by name: which plugin (kind, name, entry point, distribution,
version), which method, and what went wrong, in one line.

``plugin_call`` wraps a call into plugin code; ``checked_action`` validates what a controller or a
learner returned. The original exception stays the ``__cause__``, so ``--debug`` shows its traceback.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType

import numpy as np

from mpmlctl.contracts import FloatArray
from mpmlctl.errors import ActionError, MpmlError, PluginError
from mpmlctl.leo import params
from mpmlctl.registry import Kind, identity


def joint_vector_problem(value: object) -> str | None:
    """Why ``value`` is not a finite float array of shape (4,) (one value per joint); None when it is."""
    if not isinstance(value, np.ndarray):
        return f"a {type(value).__name__}, expected a numpy float array of shape ({params.N_JOINTS},)"
    if value.shape != (params.N_JOINTS,):
        return f"shape {value.shape}, expected exactly ({params.N_JOINTS},): ankle, knee, hip, arm"
    if value.dtype.kind != "f":  # the floating dtypes, float16 to longdouble
        return f"dtype {value.dtype}, expected a float dtype"
    if not np.isfinite(value).all():
        return f"a non-finite value {value}"
    return None


def checked_action(kind: Kind, name: str, method: str, value: object) -> FloatArray:
    """``value`` if it is a finite float array of shape (4,); else an ActionError naming plugin and method."""
    problem = joint_vector_problem(value)
    if problem is not None:
        raise ActionError(f"{identity(kind, name)}: {method}() returned {problem}")
    return value  # type: ignore[return-value]


@dataclass(frozen=True, slots=True)
class PluginCall:
    """Context manager turning an exception raised by plugin code into a one-line PluginError.

    The tool's own errors (``MpmlError``: an ``ActionError`` from a plant, a ``HardwareError`` after a
    safe stop) are already one line and keep their type; ``KeyboardInterrupt`` passes untouched.
    Stateless, so one instance may wrap every call of the same method.
    """

    kind: Kind
    name: str
    method: str

    def __enter__(self) -> None:
        return None

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc is None or isinstance(exc, MpmlError) or not isinstance(exc, Exception):
            return
        detail = " ".join(str(exc).split())  # one line, whatever the plugin's message looked like
        raise PluginError(
            f"{identity(self.kind, self.name)} raised {type(exc).__name__} in {self.method}"
            + (f": {detail}" if detail else "")
        ) from exc


def plugin_call(kind: Kind, name: str, method: str) -> PluginCall:
    """``with plugin_call("learner", "mpml", "act"): a = learner.act(...)``."""
    return PluginCall(kind, name, method)
