"""``fast.huge_pages``: which pages of a map it advises (only whole 2 MB pages inside the buffer),
that the solver's large maps are advised before they are written, and that it changes no value."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from idnrefine.solver import fast

pytestmark = pytest.mark.skipif(not fast.numba_available(), reason="numba not installed")


@pytest.fixture
def advised(monkeypatch):
    """Records each ``madvise`` call instead of making it: ``(start, length, advice)``."""
    calls: list[tuple[int, int, int]] = []
    monkeypatch.setattr(fast, "_MADVISE", lambda start, length, advice: calls.append((start, length, advice)) or 0)
    return calls


@pytest.mark.parametrize("mb", [4, 5, 9, 33])
def test_only_whole_huge_pages_inside_the_buffer(advised, mb):
    a = np.empty(mb << 20, np.uint8)
    assert fast.huge_pages(a) is a
    ((start, length, advice),) = advised
    addr = a.ctypes.data
    assert advice == 14  # MADV_HUGEPAGE
    assert start % fast.HUGE_PAGE == 0 and length % fast.HUGE_PAGE == 0 and length > 0
    assert addr <= start and start + length <= addr + a.nbytes  # nothing outside the map
    # every whole 2 MB page inside it
    assert start - addr < fast.HUGE_PAGE and addr + a.nbytes - (start + length) < fast.HUGE_PAGE


def test_small_maps_are_left_alone(advised):
    fast.huge_pages(np.empty((2 << 20) - 1, np.uint8))
    fast.huge_pages(np.empty((640, 480), np.float32))  # 1.2 MB: a 640x480 view's maps
    assert advised == []


def test_without_madvise_nothing_happens(monkeypatch):
    monkeypatch.setattr(fast, "_MADVISE", None)
    a = np.ones(8 << 20, np.uint8)
    assert fast.huge_pages(a) is a and a.all()


def test_the_solvers_large_maps_are_advised_and_results_unchanged(advised, monkeypatch):
    from idnrefine.solver import solve

    rng = np.random.default_rng(0)
    h, w = 1024, 1024  # 4 MB float32 maps
    depth = torch.from_numpy(2 + 0.01 * rng.random((1, 1, h, w), dtype=np.float32))
    image = torch.from_numpy(255 * rng.random((1, 3, h, w), dtype=np.float32))
    K = torch.tensor([[[800.0, 0, w / 2], [0, 800.0, h / 2], [0, 0, 1]]])
    conf = torch.full((1, 1, h, w), 0.9)
    res = solve(depth, None, image, K, conf, iterations=1)
    n_advised = len(advised)
    # cleaning (2 maps), affinity, its totals, the fitted normals and their support
    assert n_advised >= 6
    monkeypatch.setattr(fast, "_MADVISE", None)
    ref = solve(depth, None, image, K, conf, iterations=1)
    for x, y in ((res.depth, ref.depth), (res.normal, ref.normal), (res.confidence, ref.confidence)):
        assert torch.equal(x, y)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise is Linux's")
def test_the_kernel_takes_the_advice_where_it_gives_huge_pages():
    try:
        mode = open("/sys/kernel/mm/transparent_hugepage/enabled").read()
    except OSError:
        pytest.skip("no transparent huge pages here")
    if "[never]" in mode:
        pytest.skip("transparent huge pages are off on this machine")
    a = fast.huge_pages(np.zeros(16 << 20, np.uint8))
    a[::4096] = 1  # first touch, after the advice
    start = a.ctypes.data
    huge = 0
    with open("/proc/self/smaps") as f:
        inside = False
        for line in f:
            head = line.split()[0]
            if "-" in head and not head.endswith(":"):
                lo, hi = (int(v, 16) for v in head.split("-"))
                inside = lo <= start < hi or (start <= lo < start + a.nbytes)
            elif inside and head == "AnonHugePages:":
                huge += int(line.split()[1])
    if huge == 0:
        pytest.skip("the kernel gave no huge page (none free, or THP limited here)")
    assert huge >= 2048  # kB: at least one 2 MB page
