"""The training benchmark's peak-memory figure measures the training process, not the benchmark."""

from __future__ import annotations

import numpy as np

from mpmlctl.benchmarks.training import peak_rss_mb


def test_the_peak_memory_is_the_childs_own_whatever_the_parent_holds() -> None:
    held = np.ones(40_000_000)  # 320 MB resident in this process while the children run
    small = peak_rss_mb(["-c", "pass"])
    large = peak_rss_mb(["-c", "import numpy as np; a = np.ones(60_000_000)"])  # 480 MB: 457.8 MiB
    assert held.sum() == 40_000_000
    assert small < 100  # an empty interpreter, not this process's 320 MB
    assert 457.8 <= large < 600  # MiB, as the figure is
