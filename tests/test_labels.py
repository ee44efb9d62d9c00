"""The labeling kernel (seed 002 §4.4, supplemental §3): exact nearest sites, block-independent."""

import numpy as np
import pytest

from slicer.conefoam import ConeFoam, ConeSettings
from slicer.fields import parse_field_arg

CASES = {
    "uniform": (ConeSettings(cell=1.0, label=0.05), {}),
    "k3-theta60": (ConeSettings(k=3, theta=60, mu=0.3, cell=1.0, label=0.05, seed=3), {}),
    "aniso": (ConeSettings(k=8, mu=0.8, sigma=0.4, zeta=30, cell=1.0, label=0.05, seed=5), {}),
    "graded-mu-density": (ConeSettings(cell=1.0, label=0.05, seed=9, levels=2), {
        "mu": "mu=linear from=0,0,0 to=8,0,0 values=0.2,0.9",
        "density": "density=radial center=4,4,0 radius=4 values=1,0"}),
    "graded-sigma-zeta": (ConeSettings(cell=1.0, label=0.05, seed=11), {
        "sigma": "sigma=linear from=0,0,0 to=0,8,0 values=0.3,1",
        "zeta": "zeta=radial center=4,4,2 radius=6 values=0,120"}),
    "tandem-theta": (ConeSettings(theta=50, mu=0.5, cell=1.0, label=0.05, seed=13), {
        "theta": "theta=linear from=0,0,0 to=8,8,0 values=50,75"}),
}


def foam_for(name):
    s, f = CASES[name]
    foam = ConeFoam(s, {k: parse_field_arg(v)[1] for k, v in f.items()})
    foam.check((-1, -1, -1, 9, 9, 9))
    return foam


def window(foam):
    return foam.grid_window(0.0, 0.0, 8.0, 8.0)


@pytest.mark.parametrize("name", list(CASES))
def test_every_label_equals_brute_force_over_all_sites(name):
    foam = foam_for(name)
    gi0, gj0, nx, ny = window(foam)
    for z in (2.0, 3.37):
        lab, sl = foam.labels(z, gi0, gj0, nx, ny, block=64)
        brute, _ = foam.labels(z, gi0, gj0, nx, ny, brute=True, sl=sl)
        assert np.array_equal(lab, brute)
        assert len(np.unique(lab)) > 20


@pytest.mark.parametrize("name", ["uniform", "graded-mu-density", "graded-sigma-zeta"])
def test_labels_agree_with_float64_numpy_except_at_near_ties(name):
    foam = foam_for(name)
    gi0, gj0, nx, ny = foam.grid_window(1.0, 1.0, 5.0, 5.0)
    z = 2.5
    lab, sl = foam.labels(z, gi0, gj0, nx, ny)
    h = foam.settings.label
    xs = (gi0 + np.arange(nx) + 0.5) * h
    ys = (gj0 + np.arange(ny) + 0.5) * h
    cx, cy = np.meshgrid(xs, ys)
    c = np.stack([cx.ravel(), cy.ravel(), np.full(cx.size, z)], axis=1)
    best = np.full(len(c), np.inf)
    second = np.full(len(c), np.inf)
    arg = np.zeros(len(c), dtype=np.int64)
    for s0 in range(0, len(sl.sites), 256):
        pos, g = sl.sites.pos[s0:s0 + 256], sl.gauges[s0:s0 + 256]
        d = np.max(np.einsum("snc,pc->psn", g, c) - np.einsum("snc,sc->sn", g, pos)[None], axis=2)
        order = np.argsort(d, axis=1)[:, :2]
        d1 = np.take_along_axis(d, order, axis=1)
        for cand, dist in ((s0 + order[:, 0], d1[:, 0]), (s0 + order[:, 1], d1[:, 1])):
            better = dist < best
            second = np.where(better, best, np.minimum(second, dist))
            arg = np.where(better, cand, arg)
            best = np.where(better, dist, best)
    differ = arg != lab.ravel()
    assert np.all(second[differ] - best[differ] < 1e-4)      # only near-ties may differ (float32 vs 64)
    assert differ.mean() < 1e-3


@pytest.mark.parametrize("name", ["uniform", "graded-mu-density"])
def test_block_size_and_order_do_not_change_labels(name):
    foam = foam_for(name)
    gi0, gj0, nx, ny = window(foam)
    ref, sl = foam.labels(2.2, gi0, gj0, nx, ny, block=1024)
    keys = sl.sites.key[ref]
    for block, order in ((16, "rows"), (48, "reverse"), (80, "shuffle"), (160, "shuffle")):
        lab, _ = foam.labels(2.2, gi0, gj0, nx, ny, block=block, order=order, sl=sl)
        assert np.array_equal(lab, ref)
    # A window of the grid computed on its own (its own site table) gives the same sites.
    sub, sl2 = foam.labels(2.2, gi0 + 37, gj0 + 21, 50, 90, block=32)
    assert np.array_equal(sl2.sites.key[sub], keys[21:111, 37:87])


def test_paths_are_deterministic():
    import shapely

    foam = foam_for("graded-mu-density")
    region = shapely.Point(4, 4).buffer(3.5)
    a = foam.paths(3.0, region)
    b = foam_for("graded-mu-density").paths(3.0, region)
    assert len(a) == len(b) and all(np.array_equal(p, q) for p, q in zip(a, b))



@pytest.mark.parametrize("name", ["uniform", "graded-mu-density", "tandem-theta"])
def test_layers_that_reuse_a_slices_sites_label_as_a_fresh_foam_does(name, monkeypatch):
    """Layers of the same window of cells share one slice's sites (kept by the foam): going up
    through many layers, each labels grid equals the one a fresh foam computes for that height.
    The foam keeps the windows last used up to SITE_CACHE sites in all, and two at least."""
    import slicer.conefoam as cf

    for cache in (cf.SITE_CACHE, 0):
        monkeypatch.setattr(cf, "SITE_CACHE", cache)
        foam = foam_for(name)
        gi0, gj0, nx, ny = window(foam)
        for z in np.arange(0.3, 3.0, 0.2):
            lab, sl = foam.labels(float(z), gi0, gj0, nx, ny)
            fresh, sl2 = foam_for(name).labels(float(z), gi0, gj0, nx, ny)
            assert np.array_equal(sl.sites.key[lab], sl2.sites.key[fresh])
            assert np.array_equal(sl.fixed, sl2.fixed) and np.array_equal(sl.gauges, sl2.gauges)
        kept = [len(v.sites) for v in foam._sites.values()]
        assert len(kept) == 2 if cache == 0 else (len(kept) > 2 and sum(kept) <= cache)


@pytest.mark.parametrize("item", [1, 2, 4])
def test_labels_are_the_same_whatever_each_work_item_labels(monkeypatch, item):
    """``cone_labels`` gives a GPU's work-item one label and a CPU's a whole sub-tile: labels by
    1, 2 or 4 per side equal the sub-tile's (the CPU's), the candidate lists overflowing too."""
    import slicer.conefoam as cf

    foam = foam_for("graded-sigma-zeta")
    gi0, gj0, nx, ny = foam.grid_window(1.3, 0.7, 6.1, 5.2)
    want = [foam.labels(z, gi0, gj0, nx, ny, block=48)[0] for z in (1.1, 2.6)]
    assert cf.labels_per_item(cf.runtime.get().device) == cf.SUB
    monkeypatch.setattr(cf, "labels_per_item", lambda device: item)
    got = [foam.labels(z, gi0, gj0, nx, ny, block=48)[0] for z in (1.1, 2.6)]
    assert all(np.array_equal(a, b) for a, b in zip(want, got))
    monkeypatch.setattr(cf, "MAXB", 2)
    monkeypatch.setattr(cf, "MAXC", 3)
    got = [foam.labels(z, gi0, gj0, nx, ny, block=48)[0] for z in (1.1, 2.6)]
    assert all(np.array_equal(a, b) for a, b in zip(want, got))


@pytest.mark.parametrize("caps", [(1, 2, 4), (2, 128, 256), (8, 3, 256)],
                         ids=["every-list-overflows", "sub-tiles-overflow", "tiles-overflow"])
def test_labels_equal_brute_force_where_candidate_lists_overflow(monkeypatch, caps):
    """With candidate lists too short to hold their sites, the labels fall back on the tile's list
    or walk the search list themselves: still the brute-force labels."""
    import slicer.conefoam as cf

    monkeypatch.setattr(cf, "MAXB", caps[0])
    monkeypatch.setattr(cf, "MAXC", caps[1])
    monkeypatch.setattr(cf, "MAXS", caps[2])
    foam = foam_for("graded-mu-density")
    gi0, gj0, nx, ny = foam.grid_window(2.0, 2.0, 5.0, 5.0)
    for z in (0.7, 1.9):
        lab, sl = foam.labels(z, gi0, gj0, nx, ny, block=32, order="shuffle")
        brute, _ = foam.labels(z, gi0, gj0, nx, ny, brute=True, sl=sl)
        assert np.array_equal(lab, brute)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st


@settings(max_examples=8, deadline=None)
@given(family=st.sampled_from(["mu", "sigma-zeta", "theta"]), lo=st.floats(0.0, 0.4), hi=st.floats(0.6, 1.0),
       direction=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
       seed=st.integers(0, 2**31 - 1), z=st.floats(0.5, 3.0), dense=st.booleans())
def test_labels_equal_brute_force_for_random_fields(family, lo, hi, direction, seed, z, dense):
    d = np.array(direction)
    if np.linalg.norm(d) < 0.1:
        d = np.array([1.0, 0.0, 0.0])
    end = ",".join(f"{v:.4f}" for v in 2.0 + 4.0 * d / np.linalg.norm(d))
    grad = f"from=2,2,2 to={end}"
    if family == "mu":
        fields = {"mu": f"mu=linear {grad} values={0.1 + 0.8 * lo:.3f},{0.1 + 0.8 * hi:.3f}"}
    elif family == "sigma-zeta":
        fields = {"sigma": f"sigma=linear {grad} values={0.2 + 0.8 * lo:.3f},{0.2 + 0.8 * hi:.3f}",
                  "zeta": f"zeta=radial center=2,2,2 radius=3 values=0,{180 * hi:.1f}"}
    else:
        fields = {"theta": f"theta=linear {grad} values={45 + 40 * lo:.2f},{45 + 40 * hi:.2f}"}
    if dense:
        fields["density"] = f"density=linear {grad} values=0,1"
    foam = ConeFoam(ConeSettings(cell=1.0, label=0.05, seed=seed, levels=1),
                    {k: parse_field_arg(v)[1] for k, v in fields.items()})
    foam.check((-2, -2, -2, 6, 6, 8))
    gi0, gj0, nx, ny = foam.grid_window(0.5, 0.5, 3.5, 3.5)
    lab, sl = foam.labels(z, gi0, gj0, nx, ny, block=32, order="shuffle")
    brute, _ = foam.labels(z, gi0, gj0, nx, ny, brute=True, sl=sl)
    assert np.array_equal(lab, brute)


@pytest.mark.parametrize("name", ["uniform", "graded-mu-density", "tandem-theta"])
def test_search_list_holds_every_cell_within_lambda_max(name):
    """Supplemental §3.2-3.3: Σ lists every cell with a site at distance <= lambda_max of a rectangle's point."""
    from slicer.conefoam import TILE

    foam = foam_for(name)
    z = 2.7
    sl = foam.slice_sites(z, 0.0, 0.0, 8.0, 8.0)
    off, lower = foam.search_list(sl, TILE)
    assert np.all(np.diff(lower) >= 0)
    listed = {tuple(o) for o in off}
    a, h = foam.settings.cell, foam.settings.label
    rng = np.random.default_rng(0)
    for x0, y0 in rng.uniform(1.0, 6.0, size=(6, 2)):
        gx, gy = np.floor(x0 / h), np.floor(y0 / h)
        c = np.stack(np.meshgrid((gx + np.arange(TILE) + 0.5) * h, (gy + np.arange(TILE) + 0.5) * h), -1).reshape(-1, 2)
        c = np.hstack([c, np.full((len(c), 1), z)])
        base = np.floor(np.array([c[0, 0], c[0, 1], z]) / a).astype(int)
        d = np.max(np.einsum("snc,pc->psn", sl.gauges, c) - np.einsum("snc,sc->sn", sl.gauges, sl.sites.pos)[None],
                   axis=2)
        near = np.flatnonzero((d <= sl.lam).any(axis=0))
        cells = np.floor(sl.sites.pos[near] / a).astype(int) - base
        assert {tuple(v) for v in cells} <= listed
        assert d.min(axis=1).max() <= sl.lam                       # lambda_max bounds the nearest site


@pytest.mark.parametrize("name,item", [("uniform", 8), ("aniso", 8), ("aniso", 1)])
def test_exact_ties_go_to_the_smaller_site_index(monkeypatch, name, item):
    """Eq. (4)'s tie-break: with every site twice (the same cone at the same place, the copy next in
    the order), every label is a tie, and goes to the smaller index, as in the brute force, whether
    a work-item labels a sub-tile (a CPU's, eight labels at once) or one label (a GPU's)."""
    import dataclasses

    import slicer.conefoam as cf

    monkeypatch.setattr(cf, "labels_per_item", lambda device: item)
    foam = foam_for(name)
    gi0, gj0, nx, ny = window(foam)
    _, sl = foam.labels(2.0, gi0, gj0, nx, ny)
    st = sl.sites
    twice = lambda a: np.repeat(a, 2, axis=0)          # noqa: E731
    sites2 = dataclasses.replace(st, pos=twice(st.pos), key=twice(st.key), level=twice(st.level),
                                 cell_start=st.cell_start * 2)
    tied = dataclasses.replace(sl, sites=sites2, fixed=twice(sl.fixed), gauges=twice(sl.gauges), buffers=None)
    lab, _ = foam.labels(2.0, gi0, gj0, nx, ny, sl=tied)
    brute, _ = foam.labels(2.0, gi0, gj0, nx, ny, brute=True, sl=tied)
    assert np.array_equal(lab, brute)
    assert np.all(lab % 2 == 0)                         # never the copy
    single, _ = foam.labels(2.0, gi0, gj0, nx, ny, sl=sl)
    assert np.array_equal(lab // 2, single)             # and the labels of the sites once


def test_a_grid_of_many_blocks_takes_one_blocks_working_lists():
    """Blocks are labelled in turn with the same device buffers: what a slice takes from the runtime's
    scratch pool does not grow with the number of blocks (memory bounded by the block size)."""
    from slicer import runtime

    rt = runtime.get()
    foam = foam_for("uniform")
    gi0, gj0, nx, ny = window(foam)
    taken = []
    for block in (nx, 64, 32):
        with rt.scratch():
            lab, _ = foam.labels(2.0, gi0, gj0, nx, ny, block=block)
            taken.append(len(rt._taken))
        if block == nx:
            ref = lab
        assert np.array_equal(lab, ref)
    assert taken[0] == taken[1] == taken[2]
