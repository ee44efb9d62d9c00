"""Print time of a G-code file as Marlin 2's planner would run it.

:func:`estimate` (or :class:`Estimator`, fed a file a part at a time as it is written) streams the moves
of :func:`slicer.gcodeparse.read_move_batches` through a model of Marlin 2's motion planner
(``Marlin/src/module/planner.cpp``):

- Each line becomes a block. Its nominal speed is the feedrate (times M220's percentage, at least
  M205 S, or T for travel), cut so that no axis (E scaled by M221's flow) exceeds its M203 limit;
  its acceleration is M204 P for extrusions, T for travel, R for E-only moves (retracts), cut so no
  axis exceeds its M201 limit. Blocks of fewer than ``MIN_STEPS_PER_SEGMENT`` (6) steps on every
  axis are dropped and their distance joins the next block, as Marlin does.
- Right after a planner sync, blocks whose duration is under M205 B slow down as SLOWDOWN does
  (while 2 to BLOCK_BUFFER_SIZE / 2 − 1 blocks are queued).
- The speed at a junction is the junction-deviation limit (``junction_deviation`` in mm, Marlin's
  default, with JD_HANDLE_SMALL_SEGMENTS' arc estimate for sub-millimetre segments) or, when it is
  None, the classic-jerk limit (CLASSIC_JERK: per-axis speed changes within M205 X/Y/Z/E, the
  "safe speed" a block may start from at rest). With ``junction_from_file`` (the firmware's kind
  unknown) the file's M205 lines choose, from where they stand: X/Y jerk without J, classic jerk;
  J, junction deviation. With ``reprapfirmware``, M203 and M566 (its jerk) are read in mm/min.
- Look-ahead: each block runs with the trapezoid planned when it starts, when the ring buffer holds
  it and the blocks behind it (BLOCK_BUFFER_SIZE − 2 in all: one slot is always free and the slot it
  freed is not yet refilled); the last block of the plan ends at MINIMUM_PLANNER_SPEED. Entry speeds
  are the optimum of Marlin's reverse and forward passes (below).
- G4 dwells, G28 homing, M400 and the heat-and-wait M109/M190 empty the planner (the last block
  stops); dwells add their time, homing and heating count as zero. Arcs are split into chords as
  ``plan_arc`` does (``MachineLimits.arc_*``: Marlin 2.1's 1 mm, at least 72 per turn, none under
  0.1 mm by default; a printer profile gives its firmware's). G10/G11 take no time.

The planner is assumed never to starve (the file arrives faster than it prints).

The blocks are worked out with numpy, up to ``BATCH`` at a time, from the file read ``CHUNK`` lines at
a time, so memory stays bounded whatever the file's length. Squared speeds throughout, J_j the
junction limit of block j and R_j = 2 a_j L_j what it gains or loses:

- reverse pass: block i may exit at most at back_i = v after v ← min(J_j, v + R_j) for j from the last
  block of its plan back to i + 1, v starting at MINIMUM_PLANNER_SPEED² (the plan holds W =
  BLOCK_BUFFER_SIZE − 2 blocks, fewer before a sync): W − 1 steps, each for all the blocks at once;
- forward pass: entry_i = min(entry_{i−1} + R_{i−1}, back_{i−1}, J_i, back_i + R_i), exit_i =
  min(entry_i + R_i, back_i): a prefix scan in the (min, +) algebra, by doubling spans;
- a short segment is measured from the last block kept: after each move that a short one follows,
  the moves up to the first that leaves the 6-step box around its end are found all at once (one
  move further each round); a scan of those spans keeps the ones that start at a move kept.

Against the block-by-block planner of the tests, times agree to rounding (1e-13 relative).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .gcodeparse import (
    BatchReader,
    Command,
    MoveBatch,
    arc_geometry,
    arc_sweeps,
    flatten_arc,
)

__all__ = ["Estimate", "Estimator", "MachineLimits", "estimate"]

MINIMUM_PLANNER_SPEED = 0.05        # mm/s, Configuration_adv.h
MIN_STEPS_PER_SEGMENT = 6           # Configuration_adv.h
CHUNK = 16384                       # lines read at a time
BATCH = 8192                        # blocks worked out at a time
ARC_POINTS = 1 << 17                # arcs' chords planned at a time
_SYNC = frozenset(("M400", "M109", "M190"))
_SETTINGS = frozenset(("M92", "M201", "M203", "M204", "M205", "M220", "M221", "M566"))


@dataclass
class MachineLimits:
    """What the firmware allows, defaults from Marlin 2.1's Configuration.h / Configuration_adv.h.

    Per-axis tuples are (X, Y, Z, E). The G-code's M92, M201, M203, M204, M205 and M220/M221
    override them from where they stand in the file.
    """
    max_feedrate: tuple[float, float, float, float] = (300.0, 300.0, 5.0, 25.0)      # DEFAULT_MAX_FEEDRATE, mm/s
    max_acceleration: tuple[float, float, float, float] = (3000.0, 3000.0, 100.0, 10000.0)  # DEFAULT_MAX_ACCELERATION
    acceleration: float = 3000.0             # DEFAULT_ACCELERATION (printing), mm/s²
    retract_acceleration: float = 3000.0     # DEFAULT_RETRACT_ACCELERATION
    travel_acceleration: float = 3000.0      # DEFAULT_TRAVEL_ACCELERATION
    jerk: tuple[float, float, float, float] = (10.0, 10.0, 0.3, 5.0)   # DEFAULT_XJERK .. DEFAULT_EJERK, mm/s
    junction_deviation: float | None = 0.013  # JUNCTION_DEVIATION_MM; None: a CLASSIC_JERK firmware
    minimum_feedrate: float = 0.0            # DEFAULT_MINIMUMFEEDRATE, mm/s
    min_travel_feedrate: float = 0.0         # DEFAULT_MINTRAVELFEEDRATE, mm/s
    min_segment_time: float = 0.02           # DEFAULT_MINSEGMENTTIME (20000 µs), s
    steps_per_mm: tuple[float, float, float, float] = (80.0, 80.0, 400.0, 500.0)  # DEFAULT_AXIS_STEPS_PER_UNIT
    block_buffer_size: int = 16              # BLOCK_BUFFER_SIZE
    arc_max_segment: float = 1.0             # MAX_ARC_SEGMENT_MM (ARC_SUPPORT), mm
    arc_min_segment: float = 0.1             # MIN_ARC_SEGMENT_MM, mm (0: none)
    arc_circle_segments: int = 72            # MIN_CIRCLE_SEGMENTS: at least this many a full turn
    feedrate_percent: float = 100.0          # M220
    flow_percent: float = 100.0              # M221
    # The firmware's kind not known (no printer profile): from an M205 that sets X or Y jerk without J
    # (before any J) on, junctions are planned with classic jerk (junction_deviation None), as the
    # file's writer meant (PrusaSlicer's own estimate plans so); from an M205 J on, with that junction
    # deviation, and the file's M205 lines no longer switch it.
    junction_from_file: bool = False
    # RepRapFirmware's G-code: M203 and M566 (its jerk, "instantaneous speed changes") in mm/min; M205 J
    # is left out (set junction_deviation None: RRF plans with jerk, as PrusaSlicer times it).
    reprapfirmware: bool = False


@dataclass(frozen=True)
class Estimate:
    """Seconds in all, per layer index (``;LAYER`` markers; time before the first is only in the
    total) and per ``;TYPE:`` feature; motion commands read; filament fed (mm, net of retracts);
    each feature's seconds per layer; of each layer's seconds, those of the moves that lay no filament
    along a path (travels, retracts and primes) and of dwells."""
    total_s: float
    per_layer_s: list[float] = field(default_factory=list)
    per_feature_s: dict[str, float] = field(default_factory=dict)
    moves: int = 0
    filament_mm: float = 0.0
    per_layer_feature_s: dict[str, list[float]] = field(default_factory=dict)
    per_layer_travel_s: list[float] = field(default_factory=list)   # of per_layer_s: travels, retracts, dwells


def _block_times(length, accel, vn2, v02, v12):
    """Seconds of trapezoidal blocks: accelerate from v0, cruise at vn, decelerate to v1 (squares
    given; an entry or exit above vn runs at vn, as Marlin's stepper clamps it)."""
    vn = np.sqrt(vn2)
    v0 = np.where(v02 < vn2, np.sqrt(np.maximum(v02, 0.0)), vn)
    v1 = np.where(v12 < vn2, np.sqrt(np.maximum(v12, 0.0)), vn)
    cruise = length - (vn2 - v0 * v0 + vn2 - v1 * v1) / (2.0 * accel)
    peak = np.sqrt(np.maximum(np.maximum(v0 * v0, v1 * v1), accel * length + 0.5 * (v0 * v0 + v1 * v1)))
    return np.where(cruise >= 0.0, (2.0 * vn - v0 - v1) / accel + cruise / vn, (2.0 * peak - v0 - v1) / accel)


def _min_plus_scan(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``x[0] = b[0]``, ``x[i] = min(b[i], x[i - 1] + a[i - 1])``, as a prefix scan (Hillis-Steele) of
    the maps x -> min(B, x + A) over spans doubling in length; done when every span's A exceeds all
    of x. A term from far back wins only when its sum of a is small, so rounding stays that of x."""
    x = b.copy()
    span = np.concatenate(([math.inf], a))      # A of the span ending at each i (inf: from the first)
    d = 1
    while d < len(x) and span[d:].min() <= x.max():
        np.minimum(x[d:], x[:-d] + span[d:], out=x[d:])
        span[d:] = span[:-d] + span[d:]
        d *= 2
    return x


def _max4(a, b, c, d):
    return np.maximum(np.maximum(a, b), np.maximum(c, d))


# Columns of the settings that a block is planned with (one row per change in the file).
_STEPS, _FEED, _ACC = slice(0, 4), slice(4, 8), slice(8, 12)
_PRINT, _RETRACT, _TRAVEL = 12, 13, 14
_JERK = slice(15, 19)
_JD, _MIN_FEED, _MIN_TRAVEL, _MIN_SEGMENT = 19, 20, 21, 22


class _Planner:
    """The block buffer: points in, block times out (into the totals), Marlin's rules in between."""

    def __init__(self, lim: MachineLimits):
        self.lim = lim
        self.window = max(1, lim.block_buffer_size - 2)
        self.total = 0.0
        self.layer_s = np.zeros(0)
        self.travel_s = np.zeros(0)             # of layer_s: travels, retracts, primes, dwells
        self.feature_s = np.zeros(0)
        self.layer_feature_s: dict[int, np.ndarray] = {}   # feature -> its seconds per layer
        self.features: dict[str, int] = {}
        self.touched: dict[int, None] = {}       # features in the order they first had time
        self.pos = (0.0, 0.0, 0.0, 0.0)          # where the planner thinks the axes are (E scaled by flow)
        self.pending: list[tuple] = []           # (x, y, z, e, fr, layer, feature, settings row) arrays
        self.points: list[tuple] = []            # single points, to join ``pending``
        self.n_pending = 0
        self.settings: list[tuple] = []          # rows of the settings the pending points are planned with
        self.settings_changed()
        self._reset()

    def _reset(self):
        self.count = 0                           # blocks since the sync
        self.exit2 = math.inf                    # exit of the last block run (inf: none yet)
        self.tail = None                         # blocks not run yet: their window is not complete
        self.prev_vn2 = 0.0                      # the last block's nominal speed², direction, speeds
        self.prev_unit = (0.0, 0.0, 0.0, 0.0)
        self.prev_speed = (0.0, 0.0, 0.0, 0.0)
        self.prev_safe = 0.0

    def feature_id(self, name: str) -> int:
        if name not in self.features:
            self.features[name] = len(self.features)
        return self.features[name]

    def settings_changed(self) -> None:
        self._join_points()                      # the points so far keep the settings they had
        lim = self.lim
        row = (*lim.steps_per_mm, *lim.max_feedrate, *lim.max_acceleration, lim.acceleration,
               lim.retract_acceleration, lim.travel_acceleration, *lim.jerk, lim.junction_deviation or 0.0,
               lim.minimum_feedrate, lim.min_travel_feedrate, lim.min_segment_time)
        if self.settings and not self.pending or self.pending and self.pending[-1][7] < len(self.settings) - 1:
            self.settings[-1] = row              # no point planned with the last row
        else:
            self.settings.append(row)

    def add_time(self, secs: float, layer: int, feature: int) -> None:
        self.add_times(np.array([secs]), np.array([layer]), np.array([feature]), np.array([False]))

    def add_times(self, secs: np.ndarray, layer: np.ndarray, feature: np.ndarray, lays: np.ndarray) -> None:
        """Blocks' seconds into the totals; ``lays``: whether each lays filament along a path (not a
        travel, a retract or prime, a dwell)."""
        self.total += float(secs.sum())
        on = layer >= 0
        if on.any():
            per = np.bincount(layer[on], weights=secs[on])
            idle = np.bincount(layer[on], weights=np.where(lays[on], 0.0, secs[on]), minlength=len(per))
            if len(per) > len(self.layer_s):
                grow = np.zeros(len(per) - len(self.layer_s))
                self.layer_s = np.concatenate((self.layer_s, grow))
                self.travel_s = np.concatenate((self.travel_s, grow))
            self.layer_s[:len(per)] += per
            self.travel_s[:len(per)] += idle
            lo, w, fl = layer[on], secs[on], feature[on]
            n = len(per)
            if fl.min() == fl.max():
                parts = [(int(fl[0]), per)]
            else:                              # one bincount over (feature, layer): no sort, no masks
                grid = np.bincount(fl * n + lo, weights=w)
                parts = [(f, grid[f * n:(f + 1) * n]) for f in np.flatnonzero(np.bincount(fl)).tolist()]
            for f, part in parts:
                have = self.layer_feature_s.get(f, np.zeros(0))
                if len(part) > len(have):
                    have = np.concatenate((have, np.zeros(len(part) - len(have))))
                have[:len(part)] += part
                self.layer_feature_s[f] = have
        per = np.bincount(feature, weights=secs, minlength=len(self.features))
        if len(per) > len(self.feature_s):
            self.feature_s = np.concatenate((self.feature_s, np.zeros(len(per) - len(self.feature_s))))
        self.feature_s[:len(per)] += per
        new = [i for i in np.flatnonzero(np.bincount(feature)).tolist() if i not in self.touched]
        self.touched.update(dict.fromkeys(sorted(new, key=lambda i: int(np.argmax(feature == i)))))

    # ------------------------------------------------------------ points in
    def add(self, x, y, z, e, fr, layer, feature) -> None:
        """Plan straight moves to the points (x, y, z, e) at ``fr`` mm/s (Marlin's ``_populate_block``)."""
        self._join_points()
        self.pending.append((x, y, z, e, fr, layer, feature, len(self.settings) - 1))
        self.n_pending += len(x)
        if self.n_pending >= BATCH:
            self.flush(final=False)

    def add_point(self, x, y, z, e, fr, layer, feature) -> None:
        self.points.append((x, y, z, e, fr, layer, feature))
        if len(self.points) >= BATCH:
            self._join_points()

    def _join_points(self) -> None:
        if self.points:
            cols = [np.array(c) for c in zip(*self.points)]
            self.points = []
            self.add(*cols)

    def sync(self) -> None:
        """Empty the buffer (G4, M400, ...): every block runs, the last one stops."""
        self.flush(final=True)
        self._reset()

    def flush(self, final: bool) -> None:
        self._join_points()
        if self.pending:
            x, y, z, e, fr, layer, feature = (np.concatenate(c) for c in zip(*(p[:7] for p in self.pending)))
            rows = [p[7] for p in self.pending]
            table = np.array(self.settings)
            if rows[0] == rows[-1]:
                prm = table[rows[0]].tolist()
            else:                       # a column for each setting that changes, a number for the rest
                used = table[rows]
                varies = (used != used[0]).any(axis=0).tolist()
                per_move = np.repeat(rows, [len(p[0]) for p in self.pending])
                prm = [table[per_move, k] if v else float(used[0, k]) for k, v in enumerate(varies)]
            self.pending, self.n_pending = [], 0
            self.settings = self.settings[-1:]
            with np.errstate(divide="ignore", invalid="ignore"):   # in the branches not taken
                blocks = self._blocks(x, y, z, e, fr, layer, feature, prm)
        else:
            blocks = None
        self._look_ahead(blocks, final)

    # ------------------------------------------------------------ blocks
    def _blocks(self, x, y, z, e, fr, layer, feature, prm):
        """The blocks of moves to the points: length, acceleration, nominal speed², junction limit
        (entry speed²), 2 a L (the speed² a block gains or loses), layer, feature and whether it lays
        filament (extrudes along a path)."""
        xs, ys, zs, es = (np.concatenate(([p], c)) for p, c in zip(self.pos, (x, y, z, e)))
        dx, dy, dz, de = np.diff(xs), np.diff(ys), np.diff(zs), np.diff(es)
        sx, sy, sz, se = prm[_STEPS]
        short = ((np.abs(dx) * sx < MIN_STEPS_PER_SEGMENT) & (np.abs(dy) * sy < MIN_STEPS_PER_SEGMENT)
                 & (np.abs(dz) * sz < MIN_STEPS_PER_SEGMENT) & (np.abs(de) * se < MIN_STEPS_PER_SEGMENT))
        if short.any():                          # too short: Marlin keeps the old position
            kept, start = _drop_short(xs, ys, zs, es, short, prm[_STEPS])
            if not len(kept):
                return None
            dx, dy, dz, de = xs[kept + 1] - xs[start], ys[kept + 1] - ys[start], zs[kept + 1] - zs[start], \
                es[kept + 1] - es[start]
            fr, layer, feature = fr[kept], layer[kept], feature[kept]
            prm = [c[kept] if isinstance(c, np.ndarray) else c for c in prm]
            last = kept[-1] + 1
        else:
            last = len(x)
        self.pos = (float(xs[last]), float(ys[last]), float(zs[last]), float(es[last]))
        n = len(dx)
        ax, ay, az, ae = np.abs(dx), np.abs(dy), np.abs(dz), np.abs(de)
        e_only = (dx == 0.0) & (dy == 0.0) & (dz == 0.0)
        has_e = de != 0.0
        length = np.where(e_only, ae, np.sqrt(dx * dx + dy * dy + dz * dz))
        floor = np.where(has_e, prm[_MIN_FEED], prm[_MIN_TRAVEL])
        inv_secs = np.where(fr > floor, fr, floor) / length
        count = self.count + np.arange(n)
        queued = np.minimum(count, self.window)
        k = min(n, max(0, self.lim.block_buffer_size // 2 - self.count))    # SLOWDOWN: queued <= BBS / 2 - 1
        if k:
            seg, mst, q = 1.0 / inv_secs[:k], prm[_MIN_SEGMENT], queued[:k]
            if isinstance(mst, np.ndarray):
                mst = mst[:k]
            slow = (q >= 2) & (seg < mst)
            inv_secs[:k] = np.where(slow, 1.0 / (seg + 2.0 * (mst - seg) / np.maximum(q, 1)), inv_secs[:k])
        # The fastest axis relative to its limit sets the speed.
        fx, fy, fz, fe = prm[_FEED]
        over = _max4(ax / fx, ay / fy, az / fz, ae / fe) * inv_secs
        inv_secs = np.where(over > 1.0, inv_secs / over, inv_secs)
        vn2 = (length * inv_secs) ** 2
        mx, my, mz, me = prm[_ACC]
        accel = np.where(has_e, prm[_PRINT], prm[_TRAVEL])
        over = _max4(ax / mx, ay / my, az / mz, ae / me) * accel / length
        accel = np.where(e_only, prm[_RETRACT], np.where(over > 1.0, accel / over, accel))
        prev_vn2 = np.concatenate(([self.prev_vn2], vn2[:-1]))
        start = (count == 0) | (prev_vn2 < 1e-12)                 # from rest
        if self.lim.junction_deviation is not None:
            max_entry2 = self._junction_deviation(dx, dy, dz, de, length, accel, vn2, prev_vn2, prm)
            max_entry2[start] = 0.0
        else:
            max_entry2 = self._classic_jerk([d * inv_secs for d in (dx, dy, dz, de)], vn2, prev_vn2, start, prm)
        if self.lim.junction_from_file:         # the file may switch: the other kind's last block too
            self._note_last(dx[-1], dy[-1], dz[-1], de[-1], float(length[-1]), float(inv_secs[-1]), prm)
        self.prev_vn2 = float(vn2[-1])
        self.count += n
        return length, accel, vn2, max_entry2, 2.0 * accel * length, layer, feature, has_e & ~e_only

    def _note_last(self, dx, dy, dz, de, length, inv_secs, prm) -> None:
        """What the junction kind not in use keeps of the last block (its direction, or its axes'
        speeds and safe speed), for the block after a switch (``MachineLimits.junction_from_file``)."""
        d = (float(dx), float(dy), float(dz), float(de))
        if self.lim.junction_deviation is not None:
            speed = tuple(v * inv_secs for v in d)
            jerk = [float(j[-1]) if isinstance(j, np.ndarray) else j for j in prm[_JERK]]
            over = max(abs(v) / j if j > 0 else (math.inf if v else 0.0) for v, j in zip(speed, jerk))
            self.prev_speed = speed
            self.prev_safe = length * inv_secs / over if over > 1.0 else length * inv_secs
        else:
            norm = math.sqrt(sum(v * v for v in d)) if d[3] != 0.0 else length
            self.prev_unit = tuple(v / norm for v in d)

    def _junction_deviation(self, dx, dy, dz, de, length, accel, vn2, prev_vn2, prm):
        """Marlin's junction deviation: v² = a δ sin(θ/2) / (1 − sin(θ/2)) for the angle θ between the
        reversed last direction and the new one, a the acceleration along the junction vector; for a
        segment under 1 mm turning less than 45°, also v² ≤ a L / turn (the arc it approximates)."""
        norm = np.where(de != 0.0, np.sqrt(dx * dx + dy * dy + dz * dz + de * de), length)
        unit = [d / norm for d in (dx, dy, dz, de)]
        prev = [np.concatenate(([p], u[:-1])) for p, u in zip(self.prev_unit, unit)]
        self.prev_unit = tuple(float(u[-1]) for u in unit)
        (ux, uy, uz, ue), (qx, qy, qz, qe) = unit, prev
        cos = -(qx * ux + qy * uy + qz * uz + qe * ue)
        jx, jy, jz, je = np.abs(ux - qx), np.abs(uy - qy), np.abs(uz - qz), np.abs(ue - qe)
        jn = np.sqrt(jx * jx + jy * jy + jz * jz + je * je)
        mx, my, mz, me = prm[_ACC]
        over = _max4(jx / mx, jy / my, jz / mz, je / me) * accel / jn
        ja = np.where(over > 1.0, accel / over, accel)
        sin_half = np.sqrt(0.5 * (1.0 - cos))
        v2 = ja * prm[_JD] * sin_half / (1.0 - sin_half)
        small = (length < 1.0) & (cos < -0.7071067812)             # JD_HANDLE_SMALL_SEGMENTS
        v2 = np.where(small, np.minimum(v2, length * ja / np.maximum(np.arccos(-cos), 0.033)), v2)
        limit = np.minimum(vn2, prev_vn2)
        return np.where(cos > 0.999999, MINIMUM_PLANNER_SPEED ** 2,        # a full reversal
                        np.where(cos < -0.999999, limit, np.minimum(v2, limit)))   # straight on: nominal speeds

    def _classic_jerk(self, speed, vn2, prev_vn2, start, prm):
        """Marlin's CLASSIC_JERK junction: the largest common speed at which no axis changes its speed
        by more than its jerk (coasting vs reversal told apart), or each block's own safe speed when
        both exceed it; from rest, the safe speed."""
        jerk = prm[_JERK]
        vn = np.sqrt(vn2)
        over = _max4(*(np.abs(v) / j for v, j in zip(speed, jerk)))
        safe = np.where(over > 1.0, vn / over, vn)
        prev = [np.concatenate(([p], v[:-1])) for p, v in zip(self.prev_speed, speed)]
        prev_safe = np.concatenate(([self.prev_safe], safe[:-1]))
        self.prev_speed = tuple(float(v[-1]) for v in speed)
        self.prev_safe = float(safe[-1])
        prev_vn = np.sqrt(prev_vn2)
        slower = vn < prev_vn
        vmax = np.where(slower, vn, prev_vn)
        smaller = np.where(slower, vn / prev_vn, 1.0)
        factor = np.ones(len(vn))
        for v_exit, v_entry, j in zip(prev, speed, jerk):
            v_exit = v_exit * smaller * factor                     # factor is 1 until an axis limits
            v_entry = v_entry * factor
            coast = np.where((v_entry > 0.0) | (v_exit < 0.0), v_exit - v_entry, np.maximum(v_exit, -v_entry))
            rise = np.where((v_entry < 0.0) | (v_exit > 0.0), v_entry - v_exit, np.maximum(-v_exit, v_entry))
            dv = np.where(v_exit > v_entry, coast, rise)
            factor = np.where(dv > j, factor * (j / dv), factor)
        vmax = vmax * factor
        both = (prev_safe > 0.99 * vmax) & (safe > 0.99 * vmax)
        vmax = np.where(both, safe, vmax)
        return np.where(start, safe * safe, vmax * vmax)

    # ------------------------------------------------------------ look-ahead
    def _look_ahead(self, blocks, final: bool) -> None:
        """Run the blocks whose window is complete (all at a sync), each with the plan of the blocks
        behind it: its exit is the least of what it can reach accelerating and what the blocks behind
        can brake from (the module's docstring)."""
        if self.tail is not None:
            blocks = self.tail if blocks is None else [np.concatenate(p) for p in zip(self.tail, blocks)]
        if blocks is None:
            return
        length, accel, vn2, max_entry2, ramp, layer, feature, lays = blocks
        n, w = len(length), self.window
        run = n if final else n - (w - 1)
        if run <= 0:
            self.tail = blocks
            return
        # Reverse pass: from the last block of each block's plan (its exit at MINIMUM_PLANNER_SPEED)
        # back to the block after it, one distance at a time for all the blocks.
        back = np.full(run, MINIMUM_PLANNER_SPEED ** 2)
        for d in range(min(w, n) - 1, 0, -1):
            m = min(run, n - d)                  # the blocks with a block d further in the buffer
            back[:m] = np.minimum(max_entry2[d:d + m], back[:m] + ramp[d:d + m])
        # Forward pass: entry_i = min(entry_{i-1} + 2 a L, exit cap of i - 1, junction, back_i + 2 a L).
        ramp = ramp[:run]
        cap = np.minimum(max_entry2[:run], back + ramp)
        cap[1:] = np.minimum(back[:-1], cap[1:])
        cap[0] = min(self.exit2, cap[0])
        entry2 = _min_plus_scan(cap, ramp[:-1])
        exit2 = np.minimum(entry2 + ramp, back)
        self.exit2 = float(exit2[-1])
        self.add_times(_block_times(length[:run], accel[:run], vn2[:run], entry2, exit2), layer[:run], feature[:run],
                       lays[:run])
        self.tail = [b[run:] for b in blocks] if run < n else None

    def result(self, moves: int, filament: float) -> Estimate:
        names = list(self.features)
        n = len(self.layer_s)
        by_layer = {names[i]: self.layer_feature_s[i].tolist() + [0.0] * (n - len(self.layer_feature_s[i]))
                    for i in self.touched if i in self.layer_feature_s}
        return Estimate(total_s=self.total, per_layer_s=self.layer_s.tolist(),
                        per_feature_s={names[i]: float(self.feature_s[i]) for i in self.touched},
                        per_layer_feature_s=by_layer, per_layer_travel_s=self.travel_s.tolist(),
                        moves=moves, filament_mm=filament)


def _drop_short(xs, ys, zs, es, short, steps):
    """The moves kept (indices) and, for each, the point it starts from (an index into xs..es, whose
    first element is where the planner was). A move under 6 steps on every axis from the last point
    kept is dropped: after a move that ends in a short one, the moves up to the first that leaves the
    box of steps around its end would go if it is kept (found for all at once, one move further each
    round)."""
    n = len(short)
    c = np.flatnonzero(short)                # under 6 steps from the point before (xs[c])
    end = np.full(len(c), n)                 # the first move from c on that leaves xs[c]'s box
    todo, k = np.arange(len(c)), c + 1
    while len(todo):
        inside = k < n
        todo, k = todo[inside], k[inside]
        r = c[todo]
        out = np.zeros(len(k), bool)
        for ps, st in zip((xs, ys, zs, es), steps):
            out |= np.abs(ps[k + 1] - ps[r]) * (st[k] if isinstance(st, np.ndarray) else st) >= MIN_STEPS_PER_SEGMENT
        end[todo[out]] = k[out]
        todo, k = todo[~out], k[~out] + 1
    # A move is dropped when a span skipped from a move kept covers it. The spans that count are a
    # chain: the first, then each time the first span to start at or after the last one's end.
    nxt = np.searchsorted(c - 1, end).tolist()
    counts = np.zeros(len(c), bool)
    j, m = 0, len(c)
    while j < m:
        counts[j] = True
        j = nxt[j]
    spans = c[counts], end[counts]
    skipped = np.cumsum(np.bincount(spans[0], minlength=n + 1) - np.bincount(spans[1], minlength=n + 1))[:n] > 0
    kept = np.flatnonzero(~skipped)
    return kept, np.concatenate(([0], kept[:-1] + 1))


def _apply(lim: MachineLimits, cmd: Command, backup: list[float]) -> None:
    """Change ``lim`` as Marlin's M92/M201/M203/M204/M205/M220/M221 handlers do (a steps/mm, maximum
    acceleration or feedrate, an acceleration or a feedrate percentage of 0 or less, a negative jerk
    or flow is left out: the firmware would divide by it or run backwards); M205 switches the
    junctions' kind as :func:`_junction_after` says; with ``reprapfirmware``, M203 and M566 (jerk) are
    in mm/min, and M566 is otherwise ignored, as Marlin ignores it."""
    p = _words(cmd)

    def axes(old, positive=True):
        return tuple(p[a] if a in p and (p[a] > 0 or not positive) else v for a, v in zip("XYZE", old))

    c = cmd.code
    if lim.reprapfirmware and c in ("M203", "M566"):       # mm/min
        p = {k: v / 60.0 for k, v in p.items()}
    if c == "M92":
        lim.steps_per_mm = axes(lim.steps_per_mm)
    elif c == "M201":
        lim.max_acceleration = axes(lim.max_acceleration)
    elif c == "M203":
        lim.max_feedrate = axes(lim.max_feedrate)
    elif c == "M204":
        if "S" in p:                                   # legacy: printing and travel
            lim.acceleration = lim.travel_acceleration = p["S"]
        lim.acceleration = p.get("P", lim.acceleration)
        lim.retract_acceleration = p.get("R", lim.retract_acceleration)
        lim.travel_acceleration = p.get("T", lim.travel_acceleration)
    elif c == "M205":
        lim.jerk = axes(lim.jerk, positive=False)
        lim.minimum_feedrate = p.get("S", lim.minimum_feedrate)
        lim.min_travel_feedrate = p.get("T", lim.min_travel_feedrate)
        if "B" in p:
            lim.min_segment_time = p["B"] * 1e-6
        jd = _junction_after(lim, cmd)
        if lim.junction_from_file and jd is not None and jd == p.get("J"):
            lim.junction_from_file = False             # a J taken: a junction-deviation firmware's file
        lim.junction_deviation = jd
    elif c == "M566":                                  # RepRapFirmware's jerk (mm/min, made mm/s above)
        if lim.reprapfirmware:
            lim.jerk = axes(lim.jerk, positive=False)
    elif c == "M220":
        if "B" in cmd.params:
            backup[:] = [lim.feedrate_percent]
        if "R" in cmd.params and backup:
            lim.feedrate_percent = backup[0]
        lim.feedrate_percent = p.get("S", lim.feedrate_percent)
    elif c == "M221":
        lim.flow_percent = p.get("S", lim.flow_percent)


def _words(cmd: Command) -> dict[str, float]:
    """A settings command's words that its handler takes (:func:`_apply`)."""
    p = {k: v for k, v in cmd.params.items() if v is not None}
    if cmd.code in ("M204", "M220"):
        p = {k: v for k, v in p.items() if v > 0}
    elif cmd.code in ("M205", "M221", "M566"):
        p = {k: v for k, v in p.items() if v >= 0}
    return p


def _junction_after(lim: MachineLimits, cmd: Command) -> float | None:
    """The junction deviation (None: classic jerk) after the M205 ``cmd``: its J where the firmware
    plans with junction deviation (or may: ``junction_from_file``) and J is within Marlin's 0.01 to
    0.3 mm; classic jerk where it sets X or Y jerk without J and the firmware's kind is the file's."""
    p = _words(cmd)
    j = p.get("J")
    if lim.reprapfirmware:
        return lim.junction_deviation
    if j is not None and 0.01 <= j <= 0.3 and (lim.junction_deviation is not None or lim.junction_from_file):
        return j
    if lim.junction_from_file and j is None and ("X" in p or "Y" in p):
        return None
    return lim.junction_deviation


def _arc_segments(m, lim: MachineLimits) -> int:
    """How many chords Marlin 2.1's ``plan_arc`` cuts an arc into: one a ``arc_max_segment`` of its
    length, at least ``arc_circle_segments`` a turn, none shorter than ``arc_min_segment``. Prusa's
    firmware (``mc_arc``: ``mm_per_arc_segment`` 1, ``min_arc_segments`` 24, no minimum length) cuts
    them the same way but for rounding (it rounds the length over the longest segment up)."""
    r, _, sweep, _ = arc_geometry(m)
    return int(_segment_counts(np.array([r]), np.array([sweep]), lim)[0])


def _segment_counts(r: np.ndarray, sweep: np.ndarray, lim: MachineLimits) -> np.ndarray:
    """:func:`_arc_segments` of arcs of radii r and signed sweeps (radians), all at once."""
    flat = r * np.abs(sweep)
    n = np.maximum(np.floor(flat / lim.arc_max_segment),
                   np.ceil(np.abs(sweep) / (2.0 * math.pi / max(lim.arc_circle_segments, 1))))
    if lim.arc_min_segment > 0:
        n = np.minimum(n, np.floor(flat / lim.arc_min_segment))
    return np.maximum(1, n).astype(np.intp)


def _flatten_arcs(m: MoveBatch, lim: MachineLimits) -> MoveBatch:
    """The batch with each arc cut into the chords of :func:`_arc_segments` (as
    :func:`slicer.gcodeparse.flatten_arc` cuts one: Z and E in proportion to the angle, the last
    point the arc's exact end; the sweep as :func:`slicer.gcodeparse.arc_geometry` has it), all at
    once."""
    return next(_arc_windows(m, lim, None))


def _arc_windows(m: MoveBatch, lim: MachineLimits, size: int | None) -> Iterator[MoveBatch]:
    """:func:`_flatten_arcs` of the batch, ``size`` points at a time (None: all at once): a batch of
    full circles (16,384 of 100 mm radius are 10 million chords; the reader lets an arc's radius be
    up to 100 m, 630,000 chords a turn) is planned in pieces, its memory that of a piece."""
    n = len(m.x)
    x0, y0, z0, e0 = (np.concatenate(([s], v[:-1])) for s, v in zip(m.start, (m.x, m.y, m.z, m.e)))
    a = np.flatnonzero(m.arc > 0)
    ci, cj = m.i[a], m.j[a]
    cx, cy = x0[a] + ci, y0[a] + cj
    r = np.hypot(ci, cj)
    a0 = np.arctan2(-cj, -ci)
    sweep = arc_sweeps(-ci, -cj, m.x[a] - cx, m.y[a] - cy, m.arc[a] == 3)
    segs = _segment_counts(r, sweep, lim)
    count = np.ones(n, np.intp)
    count[a] = segs
    ends = np.cumsum(count)                                     # each move's points end before this
    arc_of = np.full(n, -1)
    arc_of[a] = np.arange(len(a))
    total = int(ends[-1])
    step = total if size is None else size
    for lo in range(0, total, step):
        at = np.arange(lo, min(lo + step, total))
        move = np.searchsorted(ends, at, side="right")
        k = at - (ends[move] - count[move]) + 1                  # 1 .. count per move
        x, y, z, e = m.x[move], m.y[move], m.z[move], m.e[move]
        w = arc_of[move]
        mid = np.flatnonzero((w >= 0) & (k < count[move]))      # chord ends before the arc's own end
        wm = w[mid]
        t = k[mid] / segs[wm]
        ang = a0[wm] + sweep[wm] * t
        mm = move[mid]
        x[mid], y[mid] = cx[wm] + r[wm] * np.cos(ang), cy[wm] + r[wm] * np.sin(ang)
        z[mid] = z0[mm] + (m.z[mm] - z0[mm]) * t
        e[mid] = e0[mm] + (m.e[mm] - e0[mm]) * t
        yield MoveBatch(x, y, z, e, m.f[move], m.layer[move], m.feature[move], m.features, m.start)


def estimate(lines: Iterable[str], limits: MachineLimits | None = None) -> Estimate:
    """Seconds Marlin 2 takes to run the G-code ``lines`` (see the module's docstring).

    ``limits``: the firmware's settings before the file changes any (default: Marlin's defaults).
    """
    est = Estimator(limits)
    est.feed(lines)
    return est.result()


class Estimator:
    """:func:`estimate` of a file fed a part at a time (``feed``, each part whole lines), as it is
    written: ``result()`` is estimate() of all the parts together."""

    def __init__(self, limits: MachineLimits | None = None):
        self.lim = dataclasses.replace(limits) if limits is not None else MachineLimits()
        self.plan = _Planner(self.lim)
        self.reader = BatchReader(_SETTINGS | _SYNC, CHUNK)
        self.backup: list[float] = []
        self.moves = 0
        self.filament = 0.0                              # E of the last move: where the next one starts
        self.target_e = 0.0                              # E the planner is sent to: G-code E times M221 flow
        self.names: list[int] = []                       # the reader's feature indices -> the planner's

    def feed(self, lines: Iterable[str]) -> None:
        self._run(self.reader.read(lines))

    def start_at(self, x: float, y: float, z: float) -> None:
        """Start with the axes at (x, y, z), at rest, as ``G0 X Y Z`` then ``M400`` would leave them,
        before any line is fed (a layer's estimate from its first point: the layer below is
        another's), without planning that move."""
        st = self.reader.st
        st.x, st.y, st.z = x, y, z
        self.plan.pos = (x, y, z, self.plan.pos[3])

    def feed_text(self, text: str, known=(), marks=None, first_mark: int = 0) -> None:
        """:meth:`feed` of the lines of ``text`` (whole lines; universal newlines, as a file in text
        mode reads), without cutting it into a string a line; ``known``: runs of its plain lines with
        their words, not read again; ``marks``: where its layers start instead of its own layer lines,
        the first numbered ``first_mark`` (``BatchReader.read_text``)."""
        self._run(self.reader.read_text(text, known, marks, first_mark))

    def _run(self, read) -> None:
        lim, plan, names = self.lim, self.plan, self.names
        moves, filament, target_e = self.moves, self.filament, self.target_e
        for m in read:
            if type(m) is MoveBatch:
                moves += len(m.x)
                names += [plan.feature_id(f) for f in m.features[len(names):]]
                for p in (m,) if m.arc is None else _arc_windows(m, lim, ARC_POINTS):
                    e = np.cumsum(np.concatenate(([target_e],
                                                  np.diff(p.e, prepend=filament) * (lim.flow_percent * 0.01))))
                    plan.add(p.x, p.y, p.z, e[1:], p.f * lim.feedrate_percent / 6000.0, p.layer,
                             np.array(names)[p.feature])
                    target_e, filament = float(e[-1]), float(p.e[-1])
                continue
            if type(m) is Command:
                if m.code in _SYNC:
                    plan.sync()
                else:
                    if m.code == "M205" and lim.junction_from_file and (
                            (_junction_after(lim, m) is None) != (lim.junction_deviation is None)):
                        plan.flush(final=False)      # the points so far are planned with the old kind
                    _apply(lim, m, self.backup)
                    plan.settings_changed()
                continue
            kind = m.kind
            flow = lim.flow_percent * 0.01
            if kind == "G1" or kind == "G0":
                moves += 1
                target_e += (m.e - m.e0) * flow
                plan.add_point(m.x, m.y, m.z, target_e, m.f * lim.feedrate_percent / 6000.0, m.layer,
                               plan.feature_id(m.feature))
            elif kind == "G2" or kind == "G3":
                moves += 1
                fr = m.f * lim.feedrate_percent / 6000.0
                feature = plan.feature_id(m.feature)
                e_prev = m.e0
                for x, y, z, e in flatten_arc(m, _arc_segments(m, lim)):
                    target_e += (e - e_prev) * flow
                    plan.add_point(x, y, z, target_e, fr, m.layer, feature)
                    e_prev = e
            elif kind == "G4":
                plan.sync()
                plan.add_time(m.dwell, m.layer, plan.feature_id(m.feature))
            elif kind == "G28":
                plan.sync()
                plan.pos = (m.x, m.y, m.z, plan.pos[3])
            filament = m.e
        self.moves, self.filament, self.target_e = moves, filament, target_e

    def result(self) -> Estimate:
        """The estimate of all the lines fed (the planner emptied as at the end of the file)."""
        self.plan.sync()
        return self.plan.result(self.moves, self.filament)
