"""Views rendered two at a time on a CPU, and the compositor's per-pixel sums as a sparse product."""

from __future__ import annotations

import threading

import torch

from siren_ns.render import cpu, render_map
from siren_ns.render.cameras import orbit_cameras
from siren_ns.render.cpu import _pixel_starts, _pixel_sums, _pixel_sums_scattered
from siren_ns.render.views_in_parallel import map_views

from conftest import random_map


def test_views_rendered_at_once_are_the_views_rendered_one_by_one(monkeypatch):
    gmap = random_map(300, n_features=3, sh_degree=1, seed=11)
    cams = orbit_cameras(torch.zeros(3), 2.5, 3, width=160, height=120, fov_x_deg=50)
    threads = []
    composite = cpu.composite

    def recorded(*args, **kwargs):
        threads.append(threading.current_thread().name)
        return composite(*args, **kwargs)

    monkeypatch.setattr(cpu, "composite", recorded)
    with torch.no_grad():
        together = render_map(gmap, cams, features=True)
    assert all(name.startswith("siren-render") for name in threads) and len(threads) == 3
    one_by_one = render_map(gmap, cams, features=True)  # autograd on: in this thread
    assert threads[3:] == [threading.current_thread().name] * 3
    for field in ("rgb", "depth", "alpha", "features"):
        assert torch.equal(getattr(together, field), getattr(one_by_one, field)), field


def _threads_used(items, grad: bool, nested: bool = False) -> set[int]:
    seen: set[int] = set()
    lock = threading.Lock()

    def record(x):
        with lock:
            seen.add(threading.get_ident())
        if nested:
            inner = map_views(lambda y: threading.get_ident(), [0, 1, 2], "cpu")
            assert set(inner) == {threading.get_ident()}  # a worker's own views run in that worker
        return x

    with torch.set_grad_enabled(grad):
        assert map_views(record, items, "cpu") == list(items)  # in order
    return seen


def test_map_views_runs_in_the_callers_thread_with_autograd_or_one_item():
    me = threading.get_ident()
    assert _threads_used(range(6), grad=True) == {me}
    assert _threads_used([0], grad=False) == {me}
    assert me not in _threads_used(range(6), grad=False, nested=True)


def test_map_views_workers_run_without_autograd():
    x = torch.ones(3, requires_grad=True)
    with torch.no_grad():
        out = map_views(lambda k: (x * k).requires_grad, [1, 2, 3], "cpu")
    assert out == [False, False, False]


def test_pixel_sums_are_the_scatter_of_the_weighted_values():
    g = torch.Generator().manual_seed(0)
    n_pix, n, p = 50, 30, 400
    pix = torch.sort(torch.randint(0, n_pix, (p,), generator=g)).values
    pix = pix[pix != 7]  # a pixel with no pair
    gauss = torch.randint(0, n, (len(pix),), generator=g)
    w = torch.rand(len(pix), generator=g)
    values = torch.randn(n, 4, generator=g)
    starts = _pixel_starts(pix, n_pix)
    assert starts[0] == 0 and starts[-1] == len(pix)
    assert torch.equal(starts.diff(), torch.bincount(pix, minlength=n_pix))
    expected = torch.zeros(n_pix, 4)
    for i in range(len(pix)):
        expected[pix[i]] += w[i] * values[gauss[i]]
    for sums in (_pixel_sums(values, gauss, w, pix, starts), _pixel_sums_scattered(values, gauss, w, pix, n_pix)):
        torch.testing.assert_close(sums, expected, rtol=0, atol=1e-5)
        assert torch.equal(sums[7], torch.zeros(4))
