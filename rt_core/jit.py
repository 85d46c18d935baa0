"""The one place that decides how RT code is compiled, and tells the user when it is.

Every compiled kernel uses `njit` from here: cached on disk (`cache=True`) so the first-run compile
happens once per machine, `nogil` so the ZeroMQ thread keeps running during a step, and no fastmath
so that the compiled step equals the NumPy reference to 1e-9.

Numba's cache is keyed on the source file of each function only, so a cached caller keeps stale
copies of kernels it calls from other modules (and of their layout constants). To make that
impossible, the cache lives in a directory named after a hash of all the project's sources
(`cache_dir()`): any edit anywhere gives a fresh cache. Override the location with ITBOT_CACHE_DIR.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numba

_PACKAGES = ("rt_core", "fpga_sim", "drivers", "itbot")


def cache_dir() -> Path:
    """<base>/numba-<hash of every .py file of the project's packages>."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for package in _PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    base = os.environ.get("ITBOT_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "itbot-rt")
    return Path(base) / f"numba-{digest.hexdigest()[:16]}"


numba.config.CACHE_DIR = str(cache_dir())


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
