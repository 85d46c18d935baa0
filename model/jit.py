"""The one place that decides how RT code is compiled, and tells the user when it is.

Every compiled kernel uses `njit` from here: cached on disk (`cache=True`) so the first-run compile
happens once per machine, `nogil` so the ZeroMQ thread keeps running during a step, and no fastmath
so that the compiled step equals the NumPy reference to 1e-9.

Kernels are compiled without Numba's runtime (NRT, `_nrt=False`, an option Numba keeps private). They
take preallocated arrays and never allocate (the RT rule), so they need no allocator; with the
runtime, every array a kernel passes to another kernel, or slices, costs two atomic reference-count
updates through a function call, and those calls keep LLVM from inlining the small helpers: the
simulator's period cost 1.7x as much (docs/BENCHMARKS.md "One loop"). Without it an allocation
inside a kernel (np.zeros, an array expression, an array assignment that copies through a
temporary) does not compile: the rule is enforced by the compiler (tests/test_jit.py). Code that
must allocate (test harnesses) uses numba.njit.

Numba's cache is keyed on the source file of each function only, so a cached caller keeps stale
copies of kernels it calls from other modules (and of their layout constants). To make that
impossible, the cache lives in a directory named after a hash of all the project's sources
(`cache_dir()`): any edit anywhere gives a fresh cache. Override the location with ITBOT_CACHE_DIR.
Each import marks its cache directory as used (mtime); creating a new one removes the sibling
`numba-<hash>` directories beyond the `KEEP_CACHES` most recently used (`use_cache`), so edits do
not pile up stale caches while switching between a few checkouts still finds each one compiled.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numba

_PACKAGES = ("model", "wire", "rt_core", "rtd", "fpga_sim", "drivers", "itbot")
KEEP_CACHES = 3  # cache directories kept, the current one included
_CACHE_NAME = re.compile(r"numba-[0-9a-f]{16}")  # what cache_dir() names; nothing else is ever removed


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


def use_cache(path: Path, keep: int = KEEP_CACHES) -> None:
    """Mark the cache directory `path` as just used; if it is new, create it and prune its siblings.

    Best effort: an unwritable cache root, or another process creating or pruning at the same time,
    is not an error (Numba then compiles without caching or recreates what it needs)."""
    try:
        path.mkdir(parents=True)
    except FileExistsError:
        try:
            os.utime(path)
        except OSError:
            pass
        return
    except OSError:
        return
    prune_caches(path, keep)


def prune_caches(current: Path, keep: int = KEEP_CACHES) -> None:
    """Remove the `numba-<hash>` directories beside `current` except the `keep` - 1 most recently
    used (by mtime); `current` itself, symbolic links and anything not named like a cache are never
    touched, and entries that vanish or cannot be removed are skipped."""
    others = []
    try:
        with os.scandir(current.parent) as entries:
            for entry in entries:
                if entry.name == current.name or not _CACHE_NAME.fullmatch(entry.name):
                    continue
                try:
                    if entry.is_dir(follow_symlinks=False):
                        others.append((entry.stat(follow_symlinks=False).st_mtime, entry.name))
                except OSError:
                    continue
    except OSError:
        return
    others.sort(reverse=True)
    for _, name in others[max(keep - 1, 0):]:
        shutil.rmtree(current.parent / name, ignore_errors=True)


_CACHE_DIR = cache_dir()
use_cache(_CACHE_DIR)
numba.config.CACHE_DIR = str(_CACHE_DIR)


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Compile `fn` with the project's settings (cached, nogil, no fastmath, no runtime)."""
    return numba.njit(cache=True, nogil=True, _nrt=False)(fn)


def njit_inline(fn: Callable[..., Any]) -> Callable[..., Any]:
    """`njit`, and inlined into every compiled caller (Numba's `inline="always"`, at its IR level).

    For the pieces of the simulated period that take many arrays: a compiled call passes each array
    as its seven words (pointer, sizes, strides...) whether the callee reads them or not, and LLVM
    does not inline such large functions itself. Called from Python it is an ordinary kernel."""
    return numba.njit(cache=True, nogil=True, _nrt=False, inline="always")(fn)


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
