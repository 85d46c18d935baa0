"""The one place that decides how RT code is compiled, and tells the user when it is.

Every compiled kernel uses `njit` from here: cached on disk (`cache=True`) so the first-run compile
happens once per machine, `nogil` so the ZeroMQ thread keeps running during a step, and no fastmath
so that the compiled step equals the NumPy reference to 1e-9.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numba


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Compile `fn` with the project's settings (cached, nogil, no fastmath)."""
    return numba.njit(cache=True, nogil=True)(fn)


@contextmanager
def compile_notice(what: str, quiet: bool = False) -> Iterator[None]:
    """Print what is being prepared and how long it took; the first run compiles (about a minute),
    later runs load the on-disk cache in well under a second."""
    if not quiet:
        print(f"[itbot] preparing compiled {what} (first run compiles and caches; later runs load "
              "the cache) ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    yield
    if not quiet:
        print(f"[itbot] {what} ready in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
