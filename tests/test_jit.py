"""The compiled-kernel cache location and its pruning (model.jit): a new numba-<hash> directory
removes the least recently used siblings, and nothing else is ever touched. Kernels compile without
Numba's runtime: one that allocates is a compile error, views and scalar work are not."""

from __future__ import annotations

import os
import re
import shutil

import numba
import numpy as np
import pytest
from numba.core.errors import NumbaError

from model import jit
from model.jit import KEEP_CACHES, cache_dir, njit, njit_inline, prune_caches, use_cache

HASHES = [f"{k:016x}" for k in range(1, 7)]  # numba-0000000000000001 ... 06


def make_caches(root, ages):
    """numba-<hash> directories with one file each, the k-th last used ages[k] s ago."""
    now = 1_700_000_000
    for h, age in zip(HASHES, ages, strict=False):
        d = root / f"numba-{h}"
        (d / "sub").mkdir(parents=True)
        (d / "sub" / "kernel.nbi").write_bytes(b"x")
        os.utime(d, (now - age, now - age))
    return now


def names(root):
    return sorted(p.name for p in root.iterdir())


def test_cache_dir_is_under_itbot_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("ITBOT_CACHE_DIR", str(tmp_path))
    d = cache_dir()
    assert d.parent == tmp_path and re.fullmatch(r"numba-[0-9a-f]{16}", d.name)


def test_a_new_cache_keeps_only_the_most_recently_used_siblings(tmp_path):
    make_caches(tmp_path, ages=[500, 100, 400, 200, 300])  # hashes 1..5; 2 and 4 are the newest
    current = tmp_path / f"numba-{HASHES[5]}"
    use_cache(current)
    assert KEEP_CACHES == 3
    assert names(tmp_path) == [f"numba-{HASHES[1]}", f"numba-{HASHES[3]}", current.name]
    assert current.is_dir()


def test_only_cache_directories_are_removed(tmp_path):
    make_caches(tmp_path, ages=[900, 800, 700])
    outside = tmp_path / "elsewhere"
    (outside / "keep-me").mkdir(parents=True)
    old = (1, 1)  # older than everything
    untouchable = {
        "numba-notahash": "dir", "numba-00000000000000aa.bak": "dir", "NUMBA-00000000000000BB": "dir",
        "numba-00000000000000cc": "file", "other": "dir",
    }
    for name, kind in untouchable.items():
        p = tmp_path / name
        p.mkdir() if kind == "dir" else p.write_text("not a cache")
        os.utime(p, old)
    link = tmp_path / "numba-00000000000000dd"
    link.symlink_to(outside, target_is_directory=True)
    os.utime(link, old, follow_symlinks=False)
    current = tmp_path / f"numba-{HASHES[5]}"
    use_cache(current, keep=1)  # only the current cache may stay
    assert names(tmp_path) == sorted([*untouchable, "elsewhere", link.name, current.name])
    assert (outside / "keep-me").is_dir() and link.is_symlink()


def test_an_existing_cache_is_marked_used_and_prunes_nothing(tmp_path):
    now = make_caches(tmp_path, ages=[500, 100, 400, 200, 300])
    oldest = tmp_path / f"numba-{HASHES[0]}"
    use_cache(oldest)
    assert len(names(tmp_path)) == 5  # no new cache, no pruning
    assert oldest.stat().st_mtime > now  # ... but it is now the most recently used
    use_cache(tmp_path / f"numba-{HASHES[5]}")
    assert names(tmp_path) == [oldest.name, f"numba-{HASHES[1]}", f"numba-{HASHES[5]}"]


def test_an_unusable_cache_root_is_not_an_error(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    use_cache(blocker / f"numba-{HASHES[0]}")  # mkdir fails: nothing to do
    prune_caches(tmp_path / "missing" / f"numba-{HASHES[0]}")  # no parent to list
    assert names(tmp_path) == ["a-file"]


def test_a_sibling_removed_by_another_process_meanwhile_is_skipped(tmp_path, monkeypatch):
    make_caches(tmp_path, ages=[500, 400, 300, 200])
    real_rmtree = shutil.rmtree

    def racing_rmtree(path, ignore_errors=False):
        real_rmtree(path)  # another process got there first
        real_rmtree(path, ignore_errors=ignore_errors)

    monkeypatch.setattr(jit.shutil, "rmtree", racing_rmtree)
    use_cache(tmp_path / f"numba-{HASHES[5]}")
    assert names(tmp_path) == [f"numba-{HASHES[2]}", f"numba-{HASHES[3]}", f"numba-{HASHES[5]}"]


def _allocates(n):
    return np.zeros(n)[0]


def _copies_through_a_temporary(dst, src):
    dst[:, :] = src[0]  # an array assignment: Numba copies the source into a new array first


def _add(row, value):
    for i in range(row.shape[0]):
        row[i] += value


_add_into = njit(_add)
_add_into_inlined = njit_inline(_add)


@njit
def _views_only(a):
    """Slices passed on to another kernel: views of the caller's memory, nothing allocated."""
    _add_into(a[1:3], 2.0)
    _add_into(a[3:], -1.0)
    return a[1] + a[4]


@njit
def _view_through_an_inlined_kernel(a):
    _add_into_inlined(a[1:3], 2.0)
    return a[1]


def test_a_kernel_that_allocates_does_not_compile():
    """Both compile with Numba's runtime (numba.njit): the error is the missing allocator; an
    inlined kernel (njit_inline) obeys the same rule."""
    copy_args = (np.zeros((2, 2)), np.ones((1, 2, 2)))
    for fn, args in ((_allocates, (3,)), (_copies_through_a_temporary, copy_args)):
        numba.njit(fn)(*args)
        for compile_rt in (njit, njit_inline):
            with pytest.raises(NumbaError):
                compile_rt(fn)(*args)


def test_an_inlined_kernel_works_on_the_callers_views_and_from_python():
    a = np.arange(5.0)
    assert _view_through_an_inlined_kernel(a) == 3.0
    assert a.tolist() == [0.0, 3.0, 4.0, 3.0, 4.0]
    _add_into_inlined(a, 1.0)  # called from Python it is an ordinary kernel
    assert a.tolist() == [1.0, 4.0, 5.0, 4.0, 5.0]


def test_a_kernel_on_views_compiles_and_writes_the_callers_array():
    a = np.arange(5.0)
    assert _views_only(a) == 3.0 + 3.0
    assert a.tolist() == [0.0, 3.0, 4.0, 2.0, 3.0]
