"""Orthotropic k-nearest foam (seed 003 §4.1-4.2, §5.4) on real OpenCL (PoCL).

The brute force here builds its own sites window, its own metric tensors
(eq. (3) as E^T U E with numpy matrices) and an all-pairs search, and is
compared with the kernel's per-block edges.
"""

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer import fields, sites
from slicer.errors import UserError
from slicer.knearest import (
    KNearestFoam,
    KNearestSettings,
    frames,
    metric_tensors,
    paper_bound,
)

UNITS = 1024


# ---- an independent brute force ---------------------------------------------

def brute_metric(pos, foam):
    """Per site M = E^T U E (eq. (3)) from explicit rotation matrices."""
    s = foam.settings
    n = len(pos)
    val = {k: (foam.fields[k](pos) if k in foam.fields else np.full(n, float(getattr(s, k))))
           for k in ("stretch", "stretch_v", "angle", "tilt", "roll")}
    a, t, r = (np.radians(val[k]) for k in ("angle", "tilt", "roll"))
    one, zero = np.ones(n), np.zeros(n)

    def mats(rows):
        return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)
    rz = mats([[np.cos(a), -np.sin(a), zero], [np.sin(a), np.cos(a), zero], [zero, zero, one]])
    ry = mats([[np.cos(-t), zero, np.sin(-t)], [zero, one, zero], [-np.sin(-t), zero, np.cos(-t)]])
    rx = mats([[one, zero, zero], [zero, np.cos(r), -np.sin(r)], [zero, np.sin(r), np.cos(r)]])
    e = np.transpose(rz @ ry @ rx, (0, 2, 1))           # clockwise: world -> frame (u, v, w)
    hv = val["stretch_v"] if s.dim == 3 else one
    u = np.zeros((n, 3, 3))
    u[:, 0, 0], u[:, 1, 1], u[:, 2, 2] = val["stretch"] ** -2.0, hv ** -2.0, 1.0
    return np.transpose(e, (0, 2, 1)) @ u @ e


def brute_edges(foam, box, pad):
    """Keys (E, 2) of every edge with an endpoint in the half-open box, by an all-pairs search."""
    s = foam.settings
    dim = s.dim
    z = box[2]
    lo3, hi3 = np.array(box[:3], float), np.array(box[3:], float)
    grow = np.array([1, 1, 1 if dim == 3 else 0]) * 2 * pad
    lo = np.floor((lo3 - grow) / s.cell).astype(int)
    hi = np.floor((hi3 + grow) / s.cell).astype(int)
    dens = foam.fields.get("density")
    if dens is None and s.density > 0:
        dens = lambda p: np.full(len(p), s.density)
    if dim == 2:
        lo[2] = hi[2] = 0
        d0 = dens
        dens = None if d0 is None else (lambda p: d0(np.column_stack([p[:, 0], p[:, 1], np.full(len(p), z)])))
    st = sites.generate(sites.SiteGrid(s.cell, s.levels, s.seed), lo, hi, dens)
    pos, key = st.pos.copy(), st.key
    if dim == 2:
        keep = pos[:, 2] < s.cell / 2.0 ** st.level
        pos, key = pos[keep], key[keep]
        fixed = np.rint(pos / (s.cell / UNITS))
        fixed[:, 2] = 0
        pos[:, 2] = z
    else:
        fixed = np.rint(pos / (s.cell / UNITS))
    order = np.argsort(key, kind="stable")          # index order = key order: stable sorts break ties by key
    pos, key, fixed = pos[order], key[order], fixed[order]
    m = brute_metric(pos, foam)
    qlo, qhi = lo3 - grow / 2, hi3 + grow / 2
    query = np.flatnonzero(np.all((pos[:, :dim] >= qlo[:dim]) & (pos[:, :dim] <= qhi[:dim]), axis=1))
    pairs = []
    for c in range(0, len(query), 64):
        q = query[c:c + 64]
        dlt = fixed[None, :, :] - fixed[q][:, None, :]                  # (c, N, 3)
        qi = np.sum(np.matmul(dlt, m[q]) * dlt, axis=2)
        qj = np.sum(np.einsum("cna,nab->cnb", dlt, m) * dlt, axis=2)
        d = 0.5 * (np.sqrt(np.maximum(qi, 0)) + np.sqrt(np.maximum(qj, 0)))
        d[np.arange(len(q)), q] = np.inf
        nb = np.argsort(d, axis=1, kind="stable")[:, :s.k]
        a = np.repeat(key[q], s.k)
        b = key[nb].ravel()
        pairs.append(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1))
    pairs = np.unique(np.concatenate(pairs), axis=0)
    where = {k: p for k, p in zip(key, pos)}
    inside = lambda k: bool(np.all((where[k][:dim] >= lo3[:dim]) & (where[k][:dim] < hi3[:dim])))
    return {(int(a), int(b)) for a, b in pairs if inside(a) or inside(b)}


def keyset(e):
    return {(int(a), int(b)) for a, b in e.keys}


# ---- eq. (3) ------------------------------------------------------------------

def test_metric_is_eq3_and_stretches_along_the_frame():
    rng = np.random.default_rng(3)
    n = 50
    h = np.column_stack([rng.uniform(1, 20, n), rng.uniform(1, 5, n), np.ones(n)])
    ang = rng.uniform(-3, 3, (3, n))
    m, wid = metric_tensors(h, frames(*ang))
    for i in range(n):
        f = frames(*(a[i:i + 1] for a in ang))[0]
        e = f.T
        full = e.T @ np.diag(h[i] ** -2.0) @ e
        mi = m[i][[0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(3, 3)
        assert np.allclose(mi, full, rtol=1e-13, atol=1e-15)
        # A step t along u costs t / h_u, along w it costs t (eq. (4)).
        assert math.isclose(math.sqrt(f[:, 0] @ mi @ f[:, 0]), 1 / h[i, 0], rel_tol=1e-12)
        assert math.isclose(math.sqrt(f[:, 2] @ mi @ f[:, 2]), 1.0, rel_tol=1e-12)
        # wid: half-widths of the unit ellipse's bounding box.
        assert np.allclose(wid[i], np.sqrt(np.diag(np.linalg.inv(mi))), rtol=1e-10)
    # 2D: angle 30 degrees puts u at 30 degrees from x.
    m, _ = metric_tensors(np.array([[4.0, 1, 1]]), frames(np.radians([30.0]), np.zeros(1), np.zeros(1)))
    u = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    m2 = np.array([[m[0, 0], m[0, 1]], [m[0, 1], m[0, 3]]])
    assert math.isclose(math.sqrt(u @ m2 @ u), 0.25, rel_tol=1e-12)


# ---- edges vs brute force ------------------------------------------------------

CASES = {
    "isotropic": (KNearestSettings(), {}),
    "stretch6_angle30": (KNearestSettings(stretch=6.0, angle=30.0, seed=4), {}),
    "graded_fields": (KNearestSettings(levels=1, seed=9), {
        "stretch": fields.Linear((0, 0, 0), (20, 0, 0), [1.0, 3.0]),
        "angle": fields.Radial((10, 10, 0), 15.0, [0.0, 90.0], axis="z"),
        "density": fields.Linear((0, 0, 0), (0, 20, 0), [0.0, 1.0])}),
    "k8_dense": (KNearestSettings(k=8, density=0.5, stretch=2.5, angle=-50.0), {}),
    "3d_graded": (KNearestSettings(dim=3, levels=0, seed=6), {
        "stretch": fields.Linear((0, 0, 0), (0, 0, 8), [1.0, 1.6]),
        "tilt": fields.Linear((0, 0, 0), (8, 0, 0), [0.0, 90.0])}),
    "3d_tilted": (KNearestSettings(dim=3, stretch=2.0, stretch_v=1.5, angle=20.0, tilt=35.0, roll=10.0,
                                   levels=1, seed=5), {}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_edges_equal_a_brute_force_search(case):
    st, fl = CASES[case]
    foam = KNearestFoam(st, fl)
    if st.dim == 2:
        box = (2.0, 3.0, 0.6, 18.0, 15.0, 0.6)
    elif not fl:
        box = (1.0, 2.0, 3.0, 7.0, 6.0, 6.0)
    else:
        box = (0.0, 1.0, 2.0, 8.0, 7.0, 6.0)
    got = foam.edges(box)
    pad = foam.block(box).reach * 1.1
    want = brute_edges(foam, box, pad)
    assert len(want) > 50
    assert keyset(got) == want
    assert len(got) == len(keyset(got))           # each edge once
    assert np.all(np.diff(got.keys[:, 0]) >= 0)   # sorted


@settings(max_examples=5, deadline=None, derandomize=True)
@given(stretch=st.floats(1.0, 6.0), angle=st.floats(-180.0, 180.0), seed=st.integers(0, 10_000),
       k=st.integers(3, 9), grade=st.booleans())
def test_random_foams_equal_the_brute_force(stretch, angle, seed, k, grade):
    fl = {}
    if grade:               # a varying frame widens the rigorous reach: keep the brute force's window small
        fl = {"angle": fields.Linear((0, 0, 0), (10, 10, 0), [angle, angle + 70.0])}
        stretch = min(stretch, 3.0)
    foam = KNearestFoam(KNearestSettings(k=k, stretch=stretch, angle=angle, seed=seed, levels=1, density=0.5), fl)
    box = (0.0, 0.0, 1.0, 8.0, 6.0, 1.0)
    assert keyset(foam.edges(box)) == brute_edges(foam, box, foam.block(box).reach * 1.1)


def test_kernel_lists_match_numpy_bit_for_bit_on_the_block():
    """The kernel's k lists equal numpy on the block's own fixed-point sites and tensors (order and ties)."""
    foam = KNearestFoam(KNearestSettings(stretch=3.0, angle=10.0, levels=1, density=1.0, seed=2))
    b = foam.block((0, 0, 0, 6, 6, 0))
    m = b.metric
    fx = b.fixed[:, :3].astype(np.float64)
    from slicer.knearest import quad_form_2d
    for t, i in enumerate(b.query[::7]):
        d = fx - fx[i]
        dist = 0.5 * (np.sqrt(quad_form_2d(np.repeat(m[i:i + 1], len(d), 0), d)) + np.sqrt(quad_form_2d(m, d)))
        dist[i] = np.inf
        want = np.lexsort((b.sites.key, dist))[:foam.settings.k]
        assert np.array_equal(b.nbr[np.flatnonzero(b.query == i)[0]], want)


# ---- per-block evaluation (§4.2) ------------------------------------------------

def test_blocks_give_the_same_edges_whatever_their_size_order_and_overlap():
    st = KNearestSettings(seed=11, stretch=4.0)
    fl = {"angle": fields.Linear((0, 0, 0), (30, 30, 0), [0.0, 120.0]),
          "density": fields.Radial((15, 15, 0), 15.0, [1.0, 0.0], axis="z")}
    whole = keyset(KNearestFoam(st, fl).edges((0, 0, 0.3, 30, 30, 0.3)))
    foam = KNearestFoam(st, fl)
    blocks = [(x, y, 0.3, x + 10, y + 10, 0.3) for x in (0, 10, 20) for y in (0, 10, 20)]
    rng = np.random.default_rng(0)
    union = set()
    for i in rng.permutation(len(blocks)):
        union |= keyset(foam.edges(blocks[i]))
    assert union == whole
    # Two overlapping blocks agree on every edge with an end in the overlap.
    a = KNearestFoam(st, fl).edges((0, 0, 0.3, 20, 17, 0.3))
    b = foam.edges((7, 5, 0.3, 30, 30, 0.3))

    def touching(e, box):
        ins = lambda p: np.all((p[:, :2] >= box[:2]) & (p[:, :2] < box[2:]), axis=1)
        k = ins(e.a) | ins(e.b)
        return {(int(x), int(y)) for x, y in e.keys[k]}
    ov = np.array([7.0, 5.0, 20.0, 17.0])
    assert touching(a, ov) == touching(b, ov) and len(touching(a, ov)) > 100


def test_3d_blocks_tile_the_big_block():
    st = KNearestSettings(dim=3, stretch=2.0, angle=40.0, tilt=60.0, seed=3, levels=1)
    fl = {"density": fields.Linear((0, 0, 0), (0, 0, 12), [0.0, 1.0])}
    whole = keyset(KNearestFoam(st, fl).edges((0, 0, 0, 12, 8, 12)))
    foam = KNearestFoam(st, fl)
    union = set()
    for z0 in (6, 0):
        for x0 in (6, 0):
            union |= keyset(foam.edges((x0, 0, z0, x0 + 6, 8, z0 + 6)))
    assert union == whole and len(whole) > 500


# ---- connectivity (§4.1) -------------------------------------------------------

@pytest.mark.parametrize("stretch,angle", [(1.0, 0.0), (1.5, 10.0), (3.0, 45.0), (8.0, 0.0), (8.0, 60.0),
                                           (20.0, 30.0), (80.0, 0.0)])
def test_uniform_density_stays_connected_up_to_stretch_80(stretch, angle):
    """§4.1: a 32 x 32 jittered grid, attached to the boundary, shows no detached component."""
    foam = KNearestFoam(KNearestSettings(stretch=stretch, angle=angle, levels=0, seed=int(stretch * 7)))
    region = shapely.box(0, 0, 64, 64)                     # 32 x 32 cells of 2 mm
    rep = foam.connectivity(0.0, region)
    assert rep.ok and rep.beams > 1500                     # printed pieces: collinear beams merged (§5.4)
    e = foam.edges((0, 0, 0, 64, 64, 0))
    longest = e.lengths().max() / 64.0
    assert longest < 0.75                                  # the paper measured 0.7 at h_u = 80
    # The locality bound holds every edge and is no smaller than the paper's (§4.1 "Locality").
    reach = foam.block((0, 0, 0, 64, 64, 0)).reach
    assert e.lengths().max() <= reach
    assert reach >= paper_bound(2.0, 6, (stretch, 1.0), 2) * 0.99


class SquareRing(fields.Field):
    """Density 0 in a square ring of coarse cells (x, y in [lo - w, hi + w) minus [lo, hi)), 1 elsewhere."""

    def __init__(self, lo, hi, w):
        self.lo, self.hi, self.w = lo, hi, w

    def _eval(self, p):
        x, y = p[:, 0], p[:, 1]
        inner = (x >= self.lo) & (x < self.hi) & (y >= self.lo) & (y < self.hi)
        a, b = self.lo - self.w, self.hi + self.w
        outer = (x >= a) & (x < b) & (y >= a) & (y < b)
        return np.where(outer & ~inner, 0.0, 1.0)

    def bounds(self, box):
        return 0.0, 1.0

    def is_constant(self):
        return False

    def describe(self):
        return f"square ring {self.lo}..{self.hi} width {self.w}"


def test_fig5_density_trap_is_reported_and_can_be_dropped():
    """Fig. 5: a one-cell band of coarse sites between regions 64x denser (levels 3 in 2D) cuts the graph."""
    region = shapely.box(0, 0, 32, 32)
    foam = KNearestFoam(KNearestSettings(levels=3, seed=13), {"density": SquareRing(12, 20, 2)})
    rep = foam.connectivity(0.0, region)
    assert not rep.ok and len(rep.detached) == 1
    island = rep.detached[0]
    # Independently: a breadth-first search over the edges from the island never leaves the ring.
    e = foam.edges((0, 0, 0, 32, 32, 0))
    adj, pos = {}, {}
    for (ka, kb), pa, pb in zip(e.keys, e.a, e.b):
        adj.setdefault(int(ka), []).append(int(kb))
        adj.setdefault(int(kb), []).append(int(ka))
        pos[int(ka)], pos[int(kb)] = pa, pb
    seen, todo = {int(island[0])}, [int(island[0])]
    while todo:
        for n in adj[todo.pop()]:
            if n not in seen:
                seen.add(n)
                todo.append(n)
    assert seen == {int(k) for k in island} and len(seen) > 500
    cheb = np.array([np.abs(pos[k][:2] - 16.0).max() for k in seen])
    assert cheb.max() < 6.0                                 # inside the ring's outer edge
    # drop: the paths leave the island out; without drop it is printed.
    rep2, kept = foam.connectivity(0.0, region, drop=True)
    printed = sum(len(p) - 1 for p in foam.paths(0.0, region))
    assert sum(len(p) - 1 for p in kept) == printed - rep2.detached_beams
    drop = KNearestFoam(KNearestSettings(levels=3, seed=13, drop_islands=1), {"density": SquareRing(12, 20, 2)})
    inner = [p for p in drop.paths(0.0, region) if np.abs(p - 16.0).max() < 3.0]
    assert not inner
    # A band three cells wide does not trap (the paper: "as long as the band is not too narrow").
    wide = KNearestFoam(KNearestSettings(levels=3, seed=13), {"density": SquareRing(12, 20, 6)})
    assert wide.connectivity(0.0, region).ok


def test_3d_connectivity_in_a_box():
    foam = KNearestFoam(KNearestSettings(dim=3, stretch=4.0, tilt=90.0, levels=0, seed=1))
    rep = foam.connectivity(box=(0, 0, 0, 16, 16, 16))
    assert rep.ok and rep.components == 1 and rep.beams > 1000


# ---- FFF paths (§5.4) -----------------------------------------------------------

def _segset(segs):
    out = []
    for a, b in segs:
        a, b = tuple(np.round(a, 6)), tuple(np.round(b, 6))
        out.append((a, b) if a <= b else (b, a))
    return sorted(out)


def brute_split(keys, where, tol, rounds=4):
    """Independently of ``knearest.split_beams``: each edge (global keys) split at every node (``where``:
    key -> position) within tol of its inside and nearer to both ends than the edge is long, in their
    order along it, ``rounds`` times; the set of key pairs (smaller first)."""
    nk = np.array(sorted(where))
    npos = np.array([where[k][:2] for k in nk], dtype=float)
    todo, done = {tuple(sorted((int(a), int(b)))) for a, b in keys}, set()
    for _ in range(rounds):
        nxt = set()
        for ka, kb in todo:
            a, b = np.asarray(where[ka][:2], float), np.asarray(where[kb][:2], float)
            d = b - a
            t = (npos - a) @ d / (d @ d)
            off = np.abs((npos[:, 0] - a[0]) * d[1] - (npos[:, 1] - a[1]) * d[0]) / math.hypot(*d)
            near_a, near_b = np.hypot(*(npos - a).T) < math.hypot(*d), np.hypot(*(npos - b).T) < math.hypot(*d)
            on = (t > 0) & (t < 1) & (off <= tol) & (nk != ka) & (nk != kb) & near_a & near_b
            if not on.any():
                done.add((ka, kb))
                continue
            chain = [ka, *nk[on][np.argsort(t[on], kind="stable")].tolist(), kb]
            nxt |= {tuple(sorted((int(x), int(y)))) for x, y in zip(chain[:-1], chain[1:])}
        todo = nxt
    return done | todo


def test_paths_print_each_stretch_once_inside_the_region():
    region = shapely.Polygon([(0, 0), (40, 0), (40, 30), (20, 30), (20, 15), (0, 15)]).difference(
        shapely.Point(30, 12).buffer(5))
    foam = KNearestFoam(KNearestSettings(stretch=3.0, angle=25.0, seed=8))
    tol = foam.merge_tolerance()
    assert tol == 0.2                                      # half the 0.4 mm bead spacing a foam assumes
    paths = foam.paths(0.4, region)
    fat = region.buffer(1e-6)
    for p in paths:
        assert p.shape[1] == 2 and len(p) >= 2
        assert fat.covers(shapely.LineString(p))
    got = _segset([(p[i], p[i + 1]) for p in paths for i in range(len(p) - 1)])
    # Independently: every edge that can meet the region split at the nodes on it (a brute force over
    # all nodes near the region), each piece once, each clipped on its own.
    reach = foam.block((0, 0, 0.4, 40, 30, 0.4)).reach
    e = foam.edges((-reach - 1, -reach - 1, 0.4, 41 + reach, 31 + reach, 0.4))
    where = {int(k): p for ks, pa, pb in zip(e.keys, e.a, e.b) for k, p in zip(ks, (pa, pb))}
    near = region.buffer(reach)
    keys = [k for k, a, b in zip(e.keys, e.a, e.b) if near.intersects(shapely.LineString([a[:2], b[:2]]))]
    want = []
    for ka, kb in brute_split(keys, where, tol):
        cut = shapely.intersection(shapely.LineString([where[ka][:2], where[kb][:2]]), region)
        for g in shapely.get_parts(cut):
            if g.geom_type == "LineString" and g.length > 0:
                c = np.asarray(g.coords)
                want.extend((c[i], c[i + 1]) for i in range(len(c) - 1))
    raw = float(shapely.length(shapely.intersection(shapely.linestrings(np.stack([e.a[:, :2], e.b[:, :2]], 1)),
                                                    region)).sum())
    want = _segset(want)
    assert got == want and len(got) > 500                 # every stretch of beam, exactly once
    length = sum(math.dist(a, b) for a, b in got)
    assert length < raw - 10                              # nodes lay on beams: they were split, and merged
    # Chaining: far fewer extrusion starts than beams; never more than the odd-degree bound.
    assert len(paths) * 4 < len(want)
    again = KNearestFoam(KNearestSettings(stretch=3.0, angle=25.0, seed=8)).paths(0.4, region)
    assert len(again) == len(paths) and all(np.array_equal(a, b) for a, b in zip(paths, again))   # deterministic


# The tester's layers (seed 003 §5.4 "each beam is exactly one filament wide"): stretch 8 with the cell
# --infill-density 0.5 gives inside a 40 mm box, and the seed003-sheet specimen's (108 x 18 mm, --cell 4).
LAYERS = {"box40-s8": (KNearestSettings(stretch=8.0, cell=5.103), (1.0, 1.0, 39.0, 39.0)),
          "sheet-s8": (KNearestSettings(stretch=8.0, cell=4.0), (1.0, 1.0, 107.0, 17.0))}


def _segments(paths):
    return np.concatenate([np.stack([p[:-1], p[1:]], axis=1) for p in paths if len(p) > 1])


def _clipped_edges(foam, z, region):
    """The graph's edges that meet the region, each clipped on its own (as printed before beams were merged)."""
    x0, y0, x1, y1 = region.bounds
    r = foam.block((x0, y0, z, x1, y1, z)).reach
    e = foam.edges((x0 - r, y0 - r, z, x1 + r, y1 + r, z))
    out = []
    for g in shapely.get_parts(shapely.intersection(shapely.linestrings(np.stack([e.a[:, :2], e.b[:, :2]], 1)),
                                                    region)):
        for h in shapely.get_parts(g) if g.geom_type == "MultiLineString" else [g]:
            if h.geom_type == "LineString" and h.length > 0:
                c = np.asarray(h.coords)
                out.extend(np.stack([c[:-1], c[1:]], axis=1))
    return np.array(out), e


def _laid_twice(segs, nodes, tol):
    """What of a layer's segments (S, 2, 2) lies on one line twice (within a hair less than tol): the length of
    the segments between two nodes, longer than a bead (2 tol), that lie wholly within tol of another segment
    (an edge A-C along A-B, a beam printed twice), and the (segment, node) pairs with the node within tol of
    the segment's inside and farther than tol from its ends (A-C passing over B; a node within tol of an
    end is at that end, bead-wise: nodes that close meet in one blob)."""
    t = 0.999 * tol
    lines = shapely.linestrings(segs)
    i, j = shapely.STRtree(lines).query(lines, predicate="dwithin", distance=t)
    i, j = i[i != j], j[i != j]
    known = {tuple(p) for p in np.round(nodes, 9)}
    isnode = np.array([tuple(a) in known and tuple(b) in known for a, b in np.round(segs, 9)])
    isnode &= np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1) > 2 * tol
    along = ((shapely.distance(shapely.points(segs[i, 0]), lines[j]) <= t)
             & (shapely.distance(shapely.points(segs[i, 1]), lines[j]) <= t) & isnode[i])
    twice = np.unique(i[along])
    length = float(np.linalg.norm(segs[twice, 1] - segs[twice, 0], axis=1).sum())
    si, ni = shapely.STRtree(shapely.points(nodes)).query(lines, predicate="dwithin", distance=t)
    a, b, p = segs[si, 0], segs[si, 1], nodes[ni]
    d = b - a
    u = np.sum((p - a) * d, axis=1) / np.sum(d * d, axis=1)
    away = (np.linalg.norm(p - a, axis=1) > tol) & (np.linalg.norm(p - b, axis=1) > tol)
    return length, int(np.sum((u > 0) & (u < 1) & away))


@pytest.mark.parametrize("case", sorted(LAYERS))
def test_a_layer_lays_no_stretch_of_line_twice(case):
    """The tester's layers: no beam lies along another and none passes over a node; before, A-C was
    printed beside A-B and B-C (B on A-C), and near-collinear neighbours on one line, 2-3 beads deep."""
    st, box = LAYERS[case]
    foam, region = KNearestFoam(st), shapely.box(*box)
    tol = foam.merge_tolerance()
    nodes = foam.block((box[0], box[1], 0.2, box[2], box[3], 0.2)).pos[:, :2]
    segs = _segments(foam.paths(0.2, region))
    assert _laid_twice(segs, nodes, tol) == (0.0, 0)
    # The graph itself does lay them: what the printed layer no longer does.
    raw, _ = _clipped_edges(foam, 0.2, region)
    length, over = _laid_twice(raw, nodes, tol)
    assert length > 50 and over > 5
    # The beads (0.45 mm) cover more of the layer per mm of filament than the graph's would.
    w = 0.45

    def cover(s):
        area = shapely.union_all(shapely.buffer(shapely.linestrings(s), w / 2, cap_style="flat")).area
        return area / (np.linalg.norm(s[:, 1] - s[:, 0], axis=1).sum() * w)
    assert cover(segs) > cover(raw) + 0.02


@pytest.mark.parametrize("case", sorted(LAYERS))
def test_printed_beams_keep_the_lines_and_the_connectivity(case):
    """Splitting and merging moves no line by more than SPLIT_ROUNDS x the tolerance, keeps every node
    of the region and the same connected components, and lays less filament (each stretch once)."""
    from slicer.graph import components
    from slicer.knearest import SPLIT_ROUNDS

    st, box = LAYERS[case]
    foam, region = KNearestFoam(st), shapely.box(*box)
    tol = foam.merge_tolerance()
    segs = _segments(foam.paths(0.2, region))
    raw, e = _clipped_edges(foam, 0.2, region)

    def partition(s):
        u, inv = np.unique(np.round(s.reshape(-1, 2), 9), axis=0, return_inverse=True)
        lab = components(len(u), inv.reshape(-1, 2))
        return {tuple(p): int(c) for p, c in zip(u, lab)}
    nodes = np.unique(np.round(np.concatenate([e.a[:, :2], e.b[:, :2]]), 9), axis=0)
    nodes = [tuple(n) for n in nodes if region.contains(shapely.Point(n))]
    before, after = partition(raw), partition(segs)
    assert len(nodes) > 50 and all(n in after for n in nodes)
    pairs = {(before[n], after[n]) for n in nodes}
    assert len(pairs) == len({a for a, _ in pairs}) == len({b for _, b in pairs})      # the same components
    length = lambda s: float(np.linalg.norm(s[:, 1] - s[:, 0], axis=1).sum())
    assert length(segs) < 0.97 * length(raw)
    # The same lines within SPLIT_ROUNDS x tol (unclipped: near the boundary a line may move out of the region).
    x0, y0, x1, y1 = box
    pe = foam.printed_edges((x0, y0, 0.2, x1, y1, 0.2))
    printed = shapely.union_all(shapely.linestrings(np.stack([pe.a[:, :2], pe.b[:, :2]], 1)))
    graph = shapely.union_all(shapely.linestrings(np.stack([e.a[:, :2], e.b[:, :2]], 1)))
    g = SPLIT_ROUNDS * tol + 1e-6
    assert shapely.covers(graph.buffer(g), printed)
    assert shapely.covers(printed.buffer(g), shapely.intersection(graph, region))


def test_printed_beams_are_the_same_whatever_the_block():
    """§4.2 / Fig. 7 for the printed beams: two overlapping boxes give the same beams in their overlap,
    fields that change the blocks' reach included, and paths of overlapping regions agree inside both."""
    for sts, fl in [(KNearestSettings(stretch=8.0, cell=4.0, seed=5), {}),
                   (KNearestSettings(seed=11, stretch=4.0),
                    {"angle": fields.Linear((0, 0, 0), (30, 30, 0), [0.0, 120.0]),
                     "density": fields.Radial((15, 15, 0), 15.0, [1.0, 0.0], axis="z")})]:
        a = KNearestFoam(sts, fl).printed_edges((0, 0, 0.3, 20, 17, 0.3))
        b = KNearestFoam(sts, fl).printed_edges((7, 5, 0.3, 30, 30, 0.3))
        ov = shapely.box(7, 5, 20, 17)

        def meeting(e):
            lines = shapely.linestrings(np.stack([e.a[:, :2], e.b[:, :2]], 1))
            return {(int(x), int(y)) for x, y in e.keys[shapely.intersects(lines, ov)]}
        assert meeting(a) == meeting(b) and len(meeting(a)) > 30
        # And what is printed of two regions, inside both.
        f = KNearestFoam(sts, fl)
        pa, pb = f.paths(0.3, shapely.box(0, 0, 20, 17)), f.paths(0.3, shapely.box(7, 5, 30, 30))
        inner = shapely.box(7.5, 5.5, 19.5, 16.5)

        def inside(paths):
            cut = shapely.intersection(shapely.linestrings(_segments(paths)), inner)
            return _segset([tuple(map(tuple, np.asarray(g.coords))) for g in shapely.get_parts(cut)
                            if g.geom_type == "LineString" and g.length > 1e-9])
        assert inside(pa) == inside(pb)
        nodes = f.block((0, 0, 0.3, 30, 30, 0.3)).pos[:, :2]
        assert _laid_twice(_segments(pa), nodes, f.merge_tolerance()) == (0.0, 0)


def test_printed_beams_are_deterministic():
    """split_beams gives the same beams (by global key) whatever the order of the pairs and of the sites
    (blocks number their sites differently), and a fresh foam the same paths, bit for bit."""
    from slicer.knearest import split_beams

    st, box = LAYERS["box40-s8"]
    foam = KNearestFoam(st)
    b = foam.block((box[0], box[1], 0.2, box[2], box[3], 0.2))
    xy, key, pr = b.pos[:, :2], b.sites.key, b.pairs
    one = split_beams(xy, key, pr, 0.2)
    assert len(one) < len(pr)                              # collinear beams were merged
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(xy))                        # site i of the other numbering is perm[i]
    back = np.argsort(perm)
    pr2 = back[pr][rng.permutation(len(pr))]
    pr2[::2] = pr2[::2, ::-1]
    two = split_beams(xy[perm], key[perm], pr2, 0.2)
    ks = lambda p, k: {tuple(sorted((int(k[x]), int(k[y])))) for x, y in p}
    assert ks(one, key) == ks(two, key[perm])
    paths = foam.paths(0.2, shapely.box(*box))
    again = KNearestFoam(st).paths(0.2, shapely.box(*box))
    assert len(paths) == len(again) and all(np.array_equal(p, q) for p, q in zip(paths, again))


def test_the_fill_measured_counts_each_stretch_once(tmp_path, monkeypatch):
    """--infill-density picks the cell from the printed paths (each stretch once), probed at the cell it
    finds (the merging tolerance is in mm): a 40 mm layer gets the fill asked for, less than the graph's
    raw length would have given; and a cell larger than the part says so on stderr."""
    from slicer.foam import make_foam

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    spacing = 0.407                                        # the slicer's 0.45 mm beads at 0.2 mm layers
    foam = make_foam("knearest", {"stretch": "8"}, density=0.5, spacing=spacing)
    assert foam.spacing == spacing and foam.merge_tolerance() == spacing / 2
    region = shapely.box(0, 0, 60, 60)
    fill = lambda s: float(np.linalg.norm(s[:, 1] - s[:, 0], axis=1).sum()) * spacing / region.area
    got = fill(_segments(foam.paths(0.2, region)))
    assert abs(got - 0.5) < 0.03
    raw, _ = _clipped_edges(foam, 0.2, region)
    assert fill(raw) > got + 0.02


def test_a_cell_larger_than_the_part_is_warned_about(tmp_path, monkeypatch, capsys):
    from slicer.foam import make_foam

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    big = make_foam("knearest", {"stretch": "8"}, density=0.05, spacing=0.407)
    capsys.readouterr()
    big.check((0.0, 0.0, 0.0, 40.0, 40.0, 10.0))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "larger than the part (40 x 40 mm)" in err[0]
    assert f"cell {big.settings.cell:g} mm chosen for 5% sparse infill" in err[0]
    big.paths(0.2, shapely.box(1, 1, 39, 39))              # a layer's own block says nothing
    assert capsys.readouterr().err == ""
    make_foam("knearest", {"stretch": "8"}, density=0.5, spacing=0.407).check((0.0, 0.0, 0.0, 40.0, 40.0, 10.0))
    assert capsys.readouterr().err == ""


def test_layers_repeat_the_graph_unless_a_field_varies_with_z():
    region = shapely.box(0, 0, 20, 20)
    foam = KNearestFoam(KNearestSettings(stretch=2.0, seed=1))
    a, b = foam.paths(0.2, region), foam.paths(7.4, region)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    c = KNearestFoam(KNearestSettings(stretch=2.0, seed=1)).paths(7.4, region)     # no cache: built afresh
    assert len(a) == len(c) and all(np.array_equal(x, y) for x, y in zip(a, c))
    b[0][0, 0] += 1.0                                       # callers may change what they get
    assert not np.array_equal(b[0], foam.paths(9.0, region)[0])
    zf = KNearestFoam(KNearestSettings(seed=1), {"stretch": fields.Linear((0, 0, 0), (0, 0, 10), [1.0, 6.0])})
    a, b = zf.paths(0.2, region), zf.paths(7.4, region)
    assert _segset([(p[i], p[i + 1]) for p in a for i in range(len(p) - 1)]) != \
        _segset([(p[i], p[i + 1]) for p in b for i in range(len(p) - 1)])


# ---- parameters ------------------------------------------------------------------

@pytest.mark.parametrize("kw,word", [({"k": 1}, "k"), ({"stretch": 0.5}, "stretch"), ({"density": 1.5}, "density"),
                                     ({"dim": 4}, "dim"), ({"stretch_v": 2.0, "stretch": 3.0}, "stretch_v"),
                                     ({"dim": 3, "stretch": 2.0, "stretch_v": 3.0}, "stretch_v"),
                                     ({"levels": 7}, "levels"), ({"cell": 0.0}, "cell"),
                                     ({"angle": float("nan")}, "angle"), ({"tilt": 10.0}, "tilt"),
                                     ({"seed": -1}, "seed"), ({"drop_islands": 2}, "drop_islands")])
def test_settings_are_validated_with_one_line_messages(kw, word):
    with pytest.raises(UserError) as exc:
        KNearestFoam(KNearestSettings(**kw))
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"knearest foam: {word} =")


def test_fields_are_checked_over_the_box():
    name, f = fields.parse_field_arg("stretch=linear from=0,0,0 to=50,0,0 values=0.5,8")
    foam = KNearestFoam(KNearestSettings(), {name: f})
    with pytest.raises(UserError, match="field 'stretch' ranges 0.5..8"):
        foam.check((0, 0, 0, 50, 50, 10))
    foam.check((30, 0, 0, 50, 50, 10))                    # 4.4..8 there: fine
    with pytest.raises(UserError, match="cell cannot be a field"):
        KNearestFoam(KNearestSettings(), {"cell": fields.constant(2.0)})
    with pytest.raises(UserError, match="unknown field"):
        KNearestFoam(KNearestSettings(), {"mu": fields.constant(0.5)})
    with pytest.raises(UserError, match="3D foams only"):
        KNearestFoam(KNearestSettings(), {"tilt": fields.constant(5.0)})
    with pytest.raises(UserError, match="dim = 2"):
        KNearestFoam(KNearestSettings(dim=3)).paths(0.0, shapely.box(0, 0, 5, 5))
    d = KNearestFoam(KNearestSettings(stretch=3.0), {name: f}).describe()
    assert d["foam"] == "knearest" and d["k"] == 6 and "field stretch" in d


# ---- unsupported local minima w.r.t. the build direction (§7) --------------------

def _brute_minima(foam, box, theta_star=0.0):
    """Keys of the box's nodes with no edge descending at >= theta* (from the per-block edges)."""
    e = foam.edges(box)
    lo, hi = np.array(box[:3]), np.array(box[3:])
    tan_t = math.tan(math.radians(theta_star))
    nodes, supported = set(), set()
    for (ka, kb), pa, pb in zip(e.keys.tolist(), e.a, e.b):
        for k, p, q in ((ka, pa, pb), (kb, pb, pa)):
            if np.all((p >= lo) & (p < hi)):
                nodes.add(k)
                dz, run = p[2] - q[2], math.hypot(*(p[:2] - q[:2]))
                if dz > 0 and dz >= tan_t * run:
                    supported.add(k)
    return sorted(nodes - supported), len(nodes)


@pytest.mark.parametrize("stretch,tilt", [(1.0, 0.0), (4.0, 0.0), (4.0, 90.0)])
def test_local_minima_equal_a_brute_count_and_are_rare(stretch, tilt):
    foam = KNearestFoam(KNearestSettings(dim=3, stretch=stretch, tilt=tilt, levels=0, seed=2))
    box = (0.0, 0.0, 0.0, 16.0, 16.0, 16.0)
    m = foam.minima(box)
    want, nodes = _brute_minima(foam, box)
    assert m.strict.tolist() == want and m.nodes == nodes == 512
    assert m.unsupported.tolist() == want                  # theta* = 0: any descent supports
    assert m.fraction < 0.02                               # §7: 0.57% on average
    steep = foam.minima(box, theta_star=45.0)
    want45, _ = _brute_minima(foam, box, 45.0)
    assert steep.unsupported.tolist() == want45 and set(want) <= set(want45)
    assert len(steep.edges) == m.beams and not len(steep.trimmed)


def test_trimming_minima_once_and_until_none_is_left():
    foam = KNearestFoam(KNearestSettings(dim=3, stretch=4.0, levels=0, seed=1))
    box = (0.0, 0.0, 0.0, 30.0, 30.0, 30.0)
    m0 = foam.minima(box)
    assert len(m0.strict) > 0
    once = foam.minima(box, trim="once")
    assert once.trimmed.tolist() == m0.strict.tolist() and once.rounds == 1
    assert not np.isin(once.edges.keys, m0.strict).any()
    full = foam.minima(box, trim="iterate")
    assert set(m0.strict) <= set(full.trimmed) and full.rounds >= 1
    # What is kept: every kept node of the box has a kept beam going down (or none at all).
    lo, hi = np.array(box[:3]), np.array(box[3:])
    down, seen = set(), set()
    for (ka, kb), pa, pb in zip(full.edges.keys.tolist(), full.edges.a, full.edges.b):
        for k, p, q in ((ka, pa, pb), (kb, pb, pa)):
            if np.all((p >= lo) & (p < hi)):
                seen.add(k)
                if p[2] > q[2]:
                    down.add(k)
    assert seen == down
    # Trimming at theta* = 45 degrees removes far more (near-horizontal beams do not support).
    assert len(foam.minima(box, theta_star=45.0, trim="once").trimmed) > 10 * len(once.trimmed)


def test_minima_refuse_2d_foams_and_bad_options():
    with pytest.raises(UserError, match="3D foams"):
        KNearestFoam().minima((0, 0, 0, 10, 10, 10))
    foam = KNearestFoam(KNearestSettings(dim=3, levels=0))
    with pytest.raises(UserError, match="trim"):
        foam.minima((0, 0, 0, 4, 4, 4), trim="all")
    with pytest.raises(UserError, match="theta"):
        foam.minima((0, 0, 0, 4, 4, 4), theta_star=90.0)
    with pytest.raises(UserError, match="theta_star"):
        KNearestFoam(KNearestSettings(theta_star=95.0))


# ---- layer to layer support of 2D foams whose fields vary with z (§5.4) ----------

def test_layer_support_flags_beams_of_a_turning_foam_only():
    region = shapely.box(0, 0, 20, 20)
    still = KNearestFoam(KNearestSettings(seed=3, stretch=4.0))
    rep = still.layer_support(0.0, 0.2, region)
    assert rep.ok and rep.beams > 100
    assert rep.tolerance == pytest.approx(0.2)             # 0.2 mm / tan 45 degrees
    turn = fields.parse_field_arg("angle=linear from=0,0,0 to=0,0,2 values=0,90")[1]
    foam = KNearestFoam(KNearestSettings(seed=3, stretch=4.0), {"angle": turn})
    rep = foam.layer_support(0.0, 0.2, region)
    assert not rep.ok and 0 < len(rep.unsupported) < rep.beams
    lower = shapely.MultiLineString([shapely.LineString(p) for p in foam.paths(0.0, region)])
    for a, b in rep.unsupported:                            # each flagged piece really sticks out
        assert shapely.LineString([a, b]).difference(lower.buffer(rep.tolerance)).length > 0
    # A looser overhang limit (a thinner theta*) tolerates more.
    loose = foam.layer_support(0.0, 0.2, region, theta_star=10.0)
    assert len(loose.unsupported) < len(rep.unsupported)


# ---- 3D connectivity by a sweep of slabs (§4.1) -----------------------------------

@pytest.mark.parametrize("k,stretch,slab", [(2, 1.0, 2.0), (2, 6.0, 8.0), (3, 1.0, 2.0), (6, 4.0, 5.0)])
def test_3d_sweep_finds_the_same_components_as_one_block(k, stretch, slab):
    """k = 2 leaves small components inside the box: the sweep, one slab at a time, reports the same ones."""
    foam = KNearestFoam(KNearestSettings(dim=3, k=k, stretch=stretch, tilt=30.0, levels=0, seed=5))
    box = (0.0, 0.0, 0.0, 24.0, 24.0, 24.0)
    whole = foam.connectivity(box=box)
    sweep = foam.connectivity_sweep(box, slab=slab)
    assert (sweep.components, sweep.detached_beams, sweep.beams) == (whole.components, whole.detached_beams,
                                                                     whole.beams)
    assert sorted(d.tolist() for d in sweep.detached) == sorted(d.tolist() for d in whole.detached)
    if k == 2:
        assert len(sweep.detached) >= 5
    else:
        assert sweep.ok
    with pytest.raises(UserError, match="3D"):
        KNearestFoam().connectivity_sweep(box)


def test_knearest_foam_in_the_post_processor(tmp_path):
    # --foam knearest through `foamslicer postprocess` on PrusaSlicer's G-code: foam in, each beam once.
    from prusaslicer import slice_mesh

    from slicer import cli
    from slicer.gcodeparse import read_moves
    from slicer.mesh import box_mesh

    src = slice_mesh(box_mesh((20, 20, 4)), tmp_path, "box", "--fill-density", "20%")
    dst = tmp_path / "box-kn.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), "--foam", "knearest", "--cell", "3", "-q"]) == 0
    text = dst.read_text()
    assert "foam=knearest" in text.splitlines()[1]
    segs: dict[int, list] = {}
    with open(dst) as fh:
        for mv in read_moves(fh):
            if getattr(mv, "feature", "") == "Internal infill" and mv.e > mv.e0 and (mv.x, mv.y) != (mv.x0, mv.y0):
                key = tuple(sorted(((round(mv.x0, 2), round(mv.y0, 2)), (round(mv.x, 2), round(mv.y, 2)))))
                segs.setdefault(mv.layer, []).append(key)
    assert segs
    for layer, keys in segs.items():
        assert len(keys) == len(set(keys)), layer             # no beam extruded twice in a layer
