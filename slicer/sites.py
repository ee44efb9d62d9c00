"""Point sites: a deterministic, multi-resolution jittered grid.

Seed 002 §4.3.1 (after Martínez et al. 2016): one site per cell of a grid of
side ``cell``; where a density field asks for more sites a cell is split into
8 children, recursively, up to ``levels`` times.  A cell at level l is split
when round(density(center) * levels) > l, with density in [0, 1] (0: the
coarse cell, 1: cells of side cell / 2**levels).  Each leaf holds one site,
jittered inside it by an integer hash of its integer coordinates at its level,
its level and the seed.  The hash uses only 32-bit unsigned arithmetic, so
numpy here and ``kernels/hash.cl`` compute the same bits.

Every coarse cell keeps at least one site however it is split, so the
nearest-site bound of supplemental §3.2 (computed on the coarse grid) stays
conservative under subdivision.

Sites come out sorted by (iz, iy, ix) of their coarse cell and then by their
path in the subdivision tree: a global order that does not depend on which
window was asked for; ties in the labeling are broken by this order (eq. 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import UserError

MAX_INDEX = (1 << 15) - 2        # |coarse cell coordinate| the ids hold (16 bits per axis: _key)
MASK = np.uint32(0xFFFFFFFF)
_M1 = np.uint32(0x9E3779B1)
_M2 = np.uint32(0x85EBCA77)
_M3 = np.uint32(0xC2B2AE3D)


def hash_u32(*words) -> np.ndarray:
    """Mix integer words (arrays, any int dtype; taken mod 2**32) into uint32 hashes.

    Same operations, in the same order, as ``fs_hash`` in kernels/hash.cl.
    """
    with np.errstate(over="ignore"):
        h = np.full(np.broadcast_shapes(*(np.shape(w) for w in words)), 0x2545F491, np.uint32)
        for w in words:
            w = np.asarray(w).astype(np.int64).astype(np.uint64) & np.uint64(0xFFFFFFFF)
            h = h ^ (w.astype(np.uint32) * _M1)
            h = (h << np.uint32(13)) | (h >> np.uint32(19))
            h = h * np.uint32(5) + np.uint32(0xE6546B64)
        h ^= h >> np.uint32(16)
        h *= _M2
        h ^= h >> np.uint32(13)
        h *= _M3
        h ^= h >> np.uint32(16)
    return h


def unit_float(h) -> np.ndarray:
    """Map a uint32 hash to [0, 1) with 24 bits: exact in float32 on host and device."""
    return (np.asarray(h, dtype=np.uint32) >> np.uint32(8)).astype(np.float64) * (1.0 / 16777216.0)


def jitter(ix, iy, iz, level, seed):
    """Jitter (N, 3) in [0, 1)^3 of leaf cells given by integer coordinates at their level."""
    return np.stack([unit_float(hash_u32(ix, iy, iz, level, seed, axis)) for axis in range(3)], axis=1)


@dataclass(frozen=True)
class SiteGrid:
    """The rule that places sites: coarse cell side (mm), subdivision levels, seed."""

    cell: float = 2.0
    levels: int = 3
    seed: int = 0


@dataclass
class Sites:
    """Sites of a window of coarse cells, in CSR order by coarse cell.

    ``pos`` (N, 3) float64 mm; ``key`` (N,) int64 global ids; ``level`` (N,);
    ``cell_start`` (ncells + 1,) offsets into the site arrays for coarse cells
    ordered (iz, iy, ix) over ``lo``..``lo + shape - 1`` (shape = (nx, ny, nz)).
    """

    pos: np.ndarray
    key: np.ndarray
    level: np.ndarray
    cell_start: np.ndarray
    lo: np.ndarray
    shape: np.ndarray

    def __len__(self):
        return len(self.pos)


def level_of(density, levels: int):
    """The level a density asks for (§4.3.1): round(density * levels), 0 for a density of 0, ``levels``
    for 1 (a cell at level l is split while this is above l).  Also what the densest value of a
    density field over a part asks for (``slicer.foam.check_fill``)."""
    return np.floor(np.clip(density, 0.0, 1.0) * levels + 0.5)


def _key(ix, iy, iz, path, level):
    """Pack coarse cell coordinates (|i| <= MAX_INDEX: ``generate`` refuses others) and the subdivision
    path into one int64 id."""
    off = 1 << 15
    return (((iz + off) << 48) | ((iy + off) << 32) | ((ix + off) << 16) | (path << 3) | level).astype(np.int64)


def _check_range(cell: float, lo, hi) -> None:
    """Refuse coarse cells lo..hi (cell units, floats or integers) beyond the +/-MAX_INDEX the ids hold,
    in one line naming the coordinates (mm) that a grid of this cell covers."""
    worst = float(np.max(np.abs(np.concatenate([np.ravel(lo), np.ravel(hi)]).astype(np.float64))))
    if not worst <= MAX_INDEX:
        span = MAX_INDEX * cell
        raise UserError(f"site grid: the sites of cell {cell:g} mm cover coordinates -{span:g}..{span:g} mm "
                        f"(x, y and z; their ids hold +/-{MAX_INDEX} cells), and these reach {worst * cell:g} mm: "
                        "place the part nearer the origin, or use a larger cell")


def cell_span(cell: float, lo_mm, hi_mm):
    """Corners (lo, hi) of the coarse cells that hold the box lo_mm..hi_mm (mm), as float64 cell
    coordinates (unbounded: :func:`cells_of` gives them as integers)."""
    return (np.floor(np.asarray(lo_mm, dtype=np.float64) / cell),
            np.floor(np.asarray(hi_mm, dtype=np.float64) / cell))


def cells_of(cell: float, lo_mm, hi_mm):
    """:func:`cell_span` as int64, refused beyond the coordinates the ids hold (before any integer
    of such a box can overflow)."""
    lo, hi = cell_span(cell, lo_mm, hi_mm)
    _check_range(cell, lo, hi)
    return lo.astype(np.int64), hi.astype(np.int64)


def generate(grid: SiteGrid, lo, hi, density=None) -> Sites:
    """All sites of coarse cells lo..hi (inclusive integer corners), deterministic.

    ``density`` is None (uniform) or a callable (N, 3) mm -> (N,) in [0, 1].
    """
    if not 0 <= grid.levels <= 4:
        raise ValueError("site grids have 0 to 4 subdivision levels (the ids pack 3 bits per level)")
    lo = np.asarray(lo, dtype=np.int64)
    hi = np.asarray(hi, dtype=np.int64)
    _check_range(grid.cell, lo, hi)
    shape = hi - lo + 1
    iz, iy, ix = np.meshgrid(*(np.arange(lo[a], hi[a] + 1) for a in (2, 1, 0)), indexing="ij")
    coarse = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1)      # ordered (iz, iy, ix)
    ncell = len(coarse)
    # Leaves: rows of (coarse cell index, integer coords at level, level, path bits).
    cur_cell = np.arange(ncell)
    cur_ijk = coarse.copy()
    cur_path = np.zeros(ncell, dtype=np.int64)
    leaves = []
    for level in range(grid.levels + 1):
        size = grid.cell / (1 << level)
        if density is None or level == grid.levels:
            split = np.zeros(len(cur_cell), dtype=bool)
        else:
            center = (cur_ijk + 0.5) * size
            split = level_of(np.nan_to_num(np.asarray(density(center), dtype=np.float64)), grid.levels) > level
        keep = ~split
        leaves.append((cur_cell[keep], cur_ijk[keep], np.full(keep.sum(), level), cur_path[keep]))
        if not split.any():
            break
        child = np.array([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
        cur_cell = np.repeat(cur_cell[split], 8)
        cur_ijk = (np.repeat(cur_ijk[split] * 2, 8, axis=0) + np.tile(child, (split.sum(), 1)))
        cur_path = np.repeat(cur_path[split] * 8, 8) + np.tile(np.arange(8), split.sum())
    cell_idx = np.concatenate([lf[0] for lf in leaves])
    ijk = np.concatenate([lf[1] for lf in leaves])
    level = np.concatenate([lf[2] for lf in leaves]).astype(np.int64)
    path = np.concatenate([lf[3] for lf in leaves])
    # Sort by coarse cell, then by the path read as digits from the root (depth-first order).
    path_full = path << (3 * (grid.levels - level))
    order = np.lexsort((level, path_full, cell_idx))
    cell_idx, ijk, level, path_full = cell_idx[order], ijk[order], level[order], path_full[order]
    jit = jitter(ijk[:, 0], ijk[:, 1], ijk[:, 2], level, grid.seed)
    size = grid.cell / (1 << level)
    pos = (ijk + jit) * size[:, None]
    c = coarse[cell_idx]
    key = _key(c[:, 0], c[:, 1], c[:, 2], path_full, level)
    cell_start = np.zeros(ncell + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell_idx, minlength=ncell), out=cell_start[1:])
    return Sites(pos=pos, key=key, level=level, cell_start=cell_start, lo=lo, shape=shape)
