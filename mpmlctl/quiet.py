"""Drop the banners that C libraries print while they load, and pass on everything else.

pybullet's module initialisation writes "pybullet build time: ..." to the process's stderr (file
descriptor 2, past Python's ``sys.stderr``), so every command that loads the pybullet plant, even
``mpmlctl show``, printed it.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from collections.abc import Iterator

BANNER = re.compile(rb"^pybullet build time: .*\n?", re.MULTILINE)


@contextlib.contextmanager
def banners_dropped() -> Iterator[None]:
    """Capture file descriptor 2 for the duration, then write what it got, less the banners, to stderr."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to capture
        yield
        return
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            rest = BANNER.sub(b"", capture.read())
            if rest:
                sys.stderr.write(rest.decode(errors="replace"))
                sys.stderr.flush()
