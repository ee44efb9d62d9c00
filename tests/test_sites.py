"""Jittered multi-resolution sites (seed 002 §4.3.1) and their search bound (supplemental §3.2)."""

import numpy as np
import pyopencl as cl
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer import runtime, sites
from slicer.cone import cone_gauges, lambda_max


def test_hash_and_jitter_are_identical_in_numpy_and_opencl():
    rng = np.random.default_rng(1)
    cells = rng.integers(-40000, 40000, size=(5000, 4)).astype(np.int32)
    cells[:, 3] = rng.integers(0, 5, size=5000)
    seed = 12345
    rt = runtime.get()
    out = np.empty((len(cells), 4), dtype=np.float32)
    buf = rt.empty(out.nbytes)
    rt.kernel("hash", "fs_jitter")(rt.queue, (len(cells),), None, rt.buffer(cells), np.int32(seed), buf,
                                   np.int32(len(cells)))
    cl.enqueue_copy(rt.queue, out, buf)
    host = sites.jitter(cells[:, 0], cells[:, 1], cells[:, 2], cells[:, 3], seed)
    assert np.array_equal(out[:, :3].astype(np.float64), host)      # bit for bit
    assert np.all((host >= 0) & (host < 1))


def test_jitter_is_spread_and_depends_on_the_seed():
    i = np.arange(20000)
    a = sites.jitter(i, 0, 0, 0, 1)
    b = sites.jitter(i, 0, 0, 0, 2)
    assert abs(a.mean() - 0.5) < 0.01 and not np.allclose(a, b)


def density_x(p):
    return np.clip(p[:, 0] / 20.0, 0, 1)


def test_sites_do_not_depend_on_the_window():
    grid = sites.SiteGrid(cell=2.0, levels=2, seed=7)
    big = sites.generate(grid, (-3, -3, -2), (8, 8, 4), density_x)
    small = sites.generate(grid, (1, 2, 0), (5, 6, 2), density_x)
    where = {k: i for i, k in enumerate(big.key)}
    idx = np.array([where[k] for k in small.key])
    assert np.array_equal(big.pos[idx], small.pos)
    assert np.all(np.diff(idx) > 0)                  # same global order in both windows


def test_subdivision_follows_density_and_keeps_a_site_per_cell():
    grid = sites.SiteGrid(cell=2.0, levels=2, seed=0)
    uni = sites.generate(grid, (0, 0, 0), (4, 4, 4), lambda p: np.ones(len(p)))
    assert len(uni) == 125 * 64
    graded = sites.generate(grid, (0, 0, 0), (9, 4, 4), density_x)
    counts = np.diff(graded.cell_start).reshape(5, 5, 10)          # (iz, iy, ix)
    assert counts.min() >= 1
    assert counts[..., 0].max() == 1 and counts[..., -1].min() == 64
    # Every site lies in its own coarse cell.
    cell_of = np.repeat(np.arange(250), np.diff(graded.cell_start))
    ix, iy, iz = cell_of % 10, (cell_of // 10) % 5, cell_of // 50
    assert np.all(np.floor(graded.pos / 2.0).astype(int) == np.stack([ix, iy, iz], axis=1))


@settings(max_examples=10, deadline=None)
@given(st.floats(50, 80), st.floats(0.1, 0.9), st.floats(0.3, 1.0), st.integers(0, 2**31 - 1))
def test_lambda_max_bounds_the_nearest_site_under_subdivision(theta, mu, sigma, seed):
    """Supplemental §3.2: no point is farther than lambda_max from its nearest site, graded density included."""
    grid = sites.SiteGrid(cell=2.0, levels=2, seed=seed)
    th = np.radians(theta)
    g, apex = cone_gauges(8, th, mu, sigma, np.radians(30))
    lam = lambda_max(2.0, th, mu, sigma)
    # The window that can hold a site within lam of points in [2, 8]^3: s in c - lam P.
    reach = lam / np.tan(th) / np.cos(np.pi / 8)
    lo = np.floor(np.array([2 - reach, 2 - reach, 2 - lam * apex[0]]) / 2.0).astype(int)
    hi = np.floor(np.array([8 + reach, 8 + reach, 8 + lam]) / 2.0).astype(int)
    st_ = sites.generate(grid, lo, hi, density_x)
    pts = np.random.default_rng(seed % 1000).uniform(2, 8, size=(200, 3))
    d = np.max(np.einsum("fc,pnc->pnf", g[0], pts[:, None, :] - st_.pos[None, :, :]), axis=2)
    assert np.all(d.min(axis=1) <= lam)


def test_constant_density_setting_subdivides_every_cell():
    from slicer.conefoam import ConeFoam, ConeSettings

    coarse = ConeFoam(ConeSettings(levels=1)).slice_sites(5.0, 0.0, 0.0, 4.0, 4.0)
    fine = ConeFoam(ConeSettings(levels=1, density=1.0)).slice_sites(5.0, 0.0, 0.0, 4.0, 4.0)
    assert np.array_equal(coarse.sites.shape, fine.sites.shape)
    assert len(fine.sites) == 8 * len(coarse.sites)


def test_coordinates_beyond_the_ids_are_one_line_naming_the_range_in_mm():
    """The ids hold +/-MAX_INDEX coarse cells (sites._key): a window beyond (a part far off, z = 1e6 ..
    1e308) is a UserError naming the coordinates a grid of its cell covers, raised before any integer
    of the window could overflow (it was a plain ValueError, or an OverflowError at 1e308)."""
    import pytest

    from slicer.errors import UserError

    span = sites.MAX_INDEX * 2.0
    lo, hi = sites.cells_of(2.0, (-span + 1, 0, 0), (span - 1, 0, 0))
    assert hi[0] == sites.MAX_INDEX - 1 and lo[0] == -sites.MAX_INDEX
    for far in (1e6, 1e18, 1e308, float("inf"), float("nan")):
        with pytest.raises(UserError) as exc:
            sites.cells_of(2.0, (0.0, 0.0, 0.0), (10.0, 10.0, far))
        msg = str(exc.value)
        assert "\n" not in msg and f"-{span:g}..{span:g} mm" in msg and "cell 2 mm" in msg, msg
    with pytest.raises(UserError, match="cover coordinates"):
        sites.generate(sites.SiteGrid(cell=2.0), (0, 0, 40000), (0, 0, 40000))
