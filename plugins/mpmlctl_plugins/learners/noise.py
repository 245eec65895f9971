"""Ornstein-Uhlenbeck exploration noise in discrete time (FACTS section 5, paper section V.C)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class OuNoise:
    """n_t = (1 - theta) n_{t-1} + N(0, sigma^2) per action dimension; ``sample`` returns ``scale`` n_t.

    The stationary standard deviation of n is sigma / sqrt(1 - (1 - theta)^2).
    """

    def __init__(self, theta: float, sigma: float, scale: float, dims: int) -> None:
        self.theta = theta
        self.sigma = sigma
        self.scale = scale
        self.state = np.zeros(dims)
        """n_{t-1}, in units of ``scale``."""

    def reset(self) -> None:
        self.state = np.zeros_like(self.state)

    def sample(self, rng: np.random.Generator) -> FloatArray:
        """Advance the process one step and return the new noise, in the units of ``scale``."""
        self.state = (1.0 - self.theta) * self.state + self.sigma * rng.standard_normal(self.state.shape[0])
        return self.scale * self.state

    def stationary_std(self) -> float:
        """Standard deviation of ``sample()`` once the process has forgotten its start."""
        return float(self.scale * self.sigma / np.sqrt(1.0 - (1.0 - self.theta) ** 2))
