"""Print time of a G-code file as Marlin 2's planner would run it.

:func:`estimate` streams the moves of :func:`slicer.gcodeparse.read_moves` through a model of
Marlin 2's motion planner (``Marlin/src/module/planner.cpp``):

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
  "safe speed" a block may start from at rest).
- Look-ahead: each block runs with the trapezoid planned when it starts, when the ring buffer holds
  it and the blocks behind it (BLOCK_BUFFER_SIZE − 2 in all: one slot is always free and the slot it
  freed is not yet refilled); the last block of the plan ends at MINIMUM_PLANNER_SPEED. Entry speeds
  are the optimum of Marlin's reverse and forward passes, found in amortised constant time per block
  from a sliding-window minimum. Memory is the buffer, whatever the file's length.
- G4 dwells, G28 homing, M400 and the heat-and-wait M109/M190 empty the planner (the last block
  stops); dwells add their time, homing and heating count as zero. Arcs are split into chords as
  ``plan_arc`` does (1 mm, at least 72 per turn, none under 0.1 mm). G10/G11 take no time.

The planner is assumed never to starve (the file arrives faster than it prints).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from .gcodeparse import Command, arc_geometry, flatten_arc, read_moves

__all__ = ["Estimate", "MachineLimits", "estimate"]

MINIMUM_PLANNER_SPEED = 0.05        # mm/s, Configuration_adv.h
MIN_STEPS_PER_SEGMENT = 6           # Configuration_adv.h
MAX_ARC_SEGMENT_MM = 1.0            # Configuration_adv.h (ARC_SUPPORT)
MIN_ARC_SEGMENT_MM = 0.1
MIN_CIRCLE_SEGMENTS = 72
_SYNC = frozenset(("M400", "M109", "M190"))
_SETTINGS = frozenset(("M92", "M201", "M203", "M204", "M205", "M220", "M221"))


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
    feedrate_percent: float = 100.0          # M220
    flow_percent: float = 100.0              # M221


@dataclass(frozen=True)
class Estimate:
    """Seconds in all, per layer index (``;LAYER`` markers; time before the first is only in the
    total) and per ``;TYPE:`` feature; motion commands read; filament fed (mm, net of retracts)."""
    total_s: float
    per_layer_s: list[float] = field(default_factory=list)
    per_feature_s: dict[str, float] = field(default_factory=dict)
    moves: int = 0
    filament_mm: float = 0.0


def _block_time(length: float, accel: float, vn2: float, v02: float, v12: float) -> float:
    """Seconds of a trapezoidal block: accelerate from v0, cruise at vn, decelerate to v1 (squares
    given; an entry or exit above vn runs at vn, as Marlin's stepper clamps it)."""
    vn = math.sqrt(vn2)
    v0 = math.sqrt(v02) if v02 < vn2 else vn
    v1 = math.sqrt(v12) if v12 < vn2 else vn
    cruise = length - (vn2 - v0 * v0 + vn2 - v1 * v1) / (2.0 * accel)
    if cruise >= 0.0:
        return (2.0 * vn - v0 - v1) / accel + cruise / vn
    vp = math.sqrt(max(v0 * v0, v1 * v1, accel * length + 0.5 * (v0 * v0 + v1 * v1)))
    return (2.0 * vp - v0 - v1) / accel


class _Planner:
    """The block buffer: blocks in, block times out (into the totals), Marlin's rules in between."""

    def __init__(self, lim: MachineLimits):
        self.lim = lim
        self.window = max(1, lim.block_buffer_size - 2)
        self.total = 0.0
        self.per_layer: list[float] = []
        self.per_feature: dict[str, float] = {}
        self.pos = (0.0, 0.0, 0.0, 0.0)          # where the planner thinks the axes are (E scaled by flow)
        self._reset()

    def _reset(self):
        self.blocks: deque = deque()             # [length, accel, vn2, max_entry2, S, index, layer, feature]
        self.minq: deque = deque()               # (max_entry2 + S, index), increasing values
        self.s = 0.0                             # S of the next block: sum of 2 a L of blocks since the sync
        self.count = 0                           # blocks since the sync
        self.entry2 = math.inf                   # the locked entry of the head block (inf: none yet)
        self.prev_unit = None                    # JD: unit vector of the last block
        self.prev_speed = None                   # classic: per-axis speeds of the last block
        self.prev_vn2 = 0.0
        self.prev_safe = 0.0

    def add_time(self, secs: float, layer: int, feature: str) -> None:
        self.total += secs
        if layer >= 0:
            while len(self.per_layer) <= layer:
                self.per_layer.append(0.0)
            self.per_layer[layer] += secs
        self.per_feature[feature] = self.per_feature.get(feature, 0.0) + secs

    # ------------------------------------------------------------ one block
    def line(self, x: float, y: float, z: float, e: float, fr: float, layer: int, feature: str) -> None:
        """Plan a straight move to (x, y, z, e) at ``fr`` mm/s (Marlin's ``_populate_block``)."""
        lim = self.lim
        px, py, pz, pe = self.pos
        dx, dy, dz, de = x - px, y - py, z - pz, e - pe
        ax, ay, az, ae = abs(dx), abs(dy), abs(dz), abs(de)
        sx, sy, sz, se = lim.steps_per_mm
        if (ax * sx < MIN_STEPS_PER_SEGMENT and ay * sy < MIN_STEPS_PER_SEGMENT
                and az * sz < MIN_STEPS_PER_SEGMENT and ae * se < MIN_STEPS_PER_SEGMENT):
            return                                   # too short: Marlin keeps the old position
        self.pos = (x, y, z, e)
        e_only = dx == 0.0 and dy == 0.0 and dz == 0.0
        length = ae if e_only else math.sqrt(dx * dx + dy * dy + dz * dz)
        floor = lim.minimum_feedrate if de else lim.min_travel_feedrate
        inv_secs = (fr if fr > floor else floor) / length
        queued = self.count if self.count < self.window else self.window
        if 2 <= queued <= lim.block_buffer_size // 2 - 1:          # SLOWDOWN
            seg = 1.0 / inv_secs
            if seg < lim.min_segment_time:
                inv_secs = 1.0 / (seg + 2.0 * (lim.min_segment_time - seg) / queued)
        # The fastest axis relative to its limit sets the speed.
        fx, fy, fz, fe = lim.max_feedrate
        over = max(ax / fx, ay / fy, az / fz, ae / fe) * inv_secs
        if over > 1.0:
            inv_secs /= over
        vn2 = (length * inv_secs) ** 2
        if e_only:
            accel = lim.retract_acceleration
        else:
            accel = lim.acceleration if de else lim.travel_acceleration
            mx, my, mz, me = lim.max_acceleration
            over = max(ax / mx, ay / my, az / mz, ae / me) * accel / length
            if over > 1.0:
                accel /= over
        if lim.junction_deviation is not None:
            max_entry2 = self._junction_deviation(dx, dy, dz, de, length, accel, vn2, queued)
        else:
            max_entry2 = self._classic_jerk((dx * inv_secs, dy * inv_secs, dz * inv_secs, de * inv_secs),
                                            vn2, queued)
        self.prev_vn2 = vn2
        # Into the buffer; the oldest block runs first when it is full.
        if len(self.blocks) >= self.window:
            self._run_head()
        s, idx = self.s, self.count
        self.blocks.append((length, accel, vn2, max_entry2, s, idx, layer, feature))
        key = max_entry2 + s
        q = self.minq
        while q and q[-1][0] >= key:
            q.pop()
        q.append((key, idx))
        self.s = s + 2.0 * accel * length
        self.count = idx + 1

    def _junction_deviation(self, dx, dy, dz, de, length, accel, vn2, queued) -> float:
        """Marlin's junction deviation: v² = a δ sin(θ/2) / (1 − sin(θ/2)) for the angle θ between the
        reversed last direction and the new one, a the acceleration along the junction vector; for a
        segment under 1 mm turning less than 45°, also v² ≤ a L / turn (the arc it approximates)."""
        n = math.sqrt(dx * dx + dy * dy + dz * dz + de * de) if de else length
        ux, uy, uz, ue = dx / n, dy / n, dz / n, de / n
        prev, self.prev_unit = self.prev_unit, (ux, uy, uz, ue)
        if not queued or prev is None or self.prev_vn2 < 1e-12:
            return 0.0
        qx, qy, qz, qe = prev
        cos = -(qx * ux + qy * uy + qz * uz + qe * ue)
        if cos > 0.999999:                               # a full reversal
            return MINIMUM_PLANNER_SPEED ** 2
        if cos < -0.999999:                              # straight on: only the nominal speeds limit
            return min(vn2, self.prev_vn2)
        jx, jy, jz, je = abs(ux - qx), abs(uy - qy), abs(uz - qz), abs(ue - qe)
        jn = math.sqrt(jx * jx + jy * jy + jz * jz + je * je)
        mx, my, mz, me = self.lim.max_acceleration
        over = max(jx / mx, jy / my, jz / mz, je / me) * accel / jn
        ja = accel / over if over > 1.0 else accel
        sin_half = math.sqrt(0.5 * (1.0 - cos))
        v2 = ja * self.lim.junction_deviation * sin_half / (1.0 - sin_half)
        if length < 1.0 and cos < -0.7071067812:          # JD_HANDLE_SMALL_SEGMENTS
            v2 = min(v2, length * ja / max(math.acos(-cos), 0.033))
        return min(v2, vn2, self.prev_vn2)

    def _classic_jerk(self, speed, vn2, queued) -> float:
        """Marlin's CLASSIC_JERK junction: the largest common speed at which no axis changes its speed
        by more than its jerk (coasting vs reversal told apart), or each block's own safe speed when
        both exceed it; from rest, the safe speed."""
        jerk = self.lim.jerk
        vn = math.sqrt(vn2)
        over = max(abs(v) / j for v, j in zip(speed, jerk))
        safe = vn / over if over > 1.0 else vn
        prev, self.prev_speed = self.prev_speed, speed
        prev_safe, self.prev_safe = self.prev_safe, safe
        if not queued or prev is None or self.prev_vn2 < 1e-12:
            return safe * safe
        prev_vn = math.sqrt(self.prev_vn2)
        if vn < prev_vn:
            vmax, smaller = vn, vn / prev_vn
        else:
            vmax, smaller = prev_vn, 1.0
        v_factor = 1.0
        limited = False
        for v_exit, v_entry, j in zip(prev, speed, jerk):
            v_exit *= smaller
            if limited:
                v_exit *= v_factor
                v_entry *= v_factor
            if v_exit > v_entry:
                dv = v_exit - v_entry if (v_entry > 0.0 or v_exit < 0.0) else max(v_exit, -v_entry)
            else:
                dv = v_entry - v_exit if (v_entry < 0.0 or v_exit > 0.0) else max(-v_exit, v_entry)
            if dv > j:
                v_factor *= j / dv
                limited = True
        if limited:
            vmax *= v_factor
        if prev_safe > 0.99 * vmax and safe > 0.99 * vmax:
            vmax = safe
        return vmax * vmax

    # ------------------------------------------------------------ look-ahead
    def _run_head(self) -> None:
        """Run the oldest block with the plan of the blocks now behind it: its exit is the least of
        what it can reach accelerating and what the blocks behind can brake from (reverse pass)."""
        length, accel, vn2, max_entry2, s, idx, layer, feature = self.blocks.popleft()
        q = self.minq
        while q and q[0][1] <= idx:
            q.popleft()
        ramp = 2.0 * accel * length
        back = min(q[0][0] if q else math.inf, MINIMUM_PLANNER_SPEED ** 2 + self.s) - s - ramp
        entry2 = min(self.entry2, max_entry2, back + ramp)
        exit2 = min(entry2 + ramp, back)
        self.entry2 = exit2
        self.add_time(_block_time(length, accel, vn2, entry2, exit2), layer, feature)

    def sync(self) -> None:
        """Empty the buffer (G4, M400, ...): every block runs, the last one stops."""
        while self.blocks:
            self._run_head()
        self._reset()


def _apply(lim: MachineLimits, cmd: Command, backup: list[float]) -> None:
    """Change ``lim`` as Marlin's M92/M201/M203/M204/M205/M220/M221 handlers do (a steps/mm, maximum
    acceleration or feedrate of 0 or less is left out)."""
    p = {k: v for k, v in cmd.params.items() if v is not None}

    def axes(old, positive=True):
        return tuple(p[a] if a in p and (p[a] > 0 or not positive) else v for a, v in zip("XYZE", old))

    c = cmd.code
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
        if lim.junction_deviation is not None and 0.01 <= p.get("J", 0.0) <= 0.3:
            lim.junction_deviation = p["J"]
    elif c == "M220":
        if "B" in cmd.params:
            backup[:] = [lim.feedrate_percent]
        if "R" in cmd.params and backup:
            lim.feedrate_percent = backup[0]
        lim.feedrate_percent = p.get("S", lim.feedrate_percent)
    elif c == "M221":
        lim.flow_percent = p.get("S", lim.flow_percent)


def _arc_segments(m) -> int:
    """How many chords Marlin 2.1's ``plan_arc`` cuts an arc into."""
    r, _, sweep, _ = arc_geometry(m)
    flat = r * abs(sweep)
    n = max(math.floor(flat / MAX_ARC_SEGMENT_MM), math.ceil(abs(sweep) / (2.0 * math.pi / MIN_CIRCLE_SEGMENTS)))
    return max(1, min(n, math.floor(flat / MIN_ARC_SEGMENT_MM)))


def estimate(lines: Iterable[str], limits: MachineLimits | None = None) -> Estimate:
    """Seconds Marlin 2 takes to run the G-code ``lines`` (see the module's docstring).

    ``limits``: the firmware's settings before the file changes any (default: Marlin's defaults).
    """
    lim = dataclasses.replace(limits) if limits is not None else MachineLimits()
    plan = _Planner(lim)
    backup: list[float] = []
    moves = 0
    filament = 0.0
    target_e = 0.0                                   # E the planner is sent to: G-code E times M221 flow
    for m in read_moves(lines, _SETTINGS | _SYNC):
        if type(m) is Command:
            if m.code in _SYNC:
                plan.sync()
            else:
                _apply(lim, m, backup)
            continue
        kind = m.kind
        flow = lim.flow_percent * 0.01
        if kind == "G1" or kind == "G0":
            moves += 1
            target_e += (m.e - m.e0) * flow
            plan.line(m.x, m.y, m.z, target_e, m.f * lim.feedrate_percent / 6000.0, m.layer, m.feature)
        elif kind == "G2" or kind == "G3":
            moves += 1
            fr = m.f * lim.feedrate_percent / 6000.0
            e_prev = m.e0
            for x, y, z, e in flatten_arc(m, _arc_segments(m)):
                target_e += (e - e_prev) * flow
                plan.line(x, y, z, target_e, fr, m.layer, m.feature)
                e_prev = e
        elif kind == "G4":
            plan.sync()
            plan.add_time(m.dwell, m.layer, m.feature)
        elif kind == "G28":
            plan.sync()
            plan.pos = (m.x, m.y, m.z, plan.pos[3])
        filament = m.e
    plan.sync()
    return Estimate(total_s=plan.total, per_layer_s=plan.per_layer, per_feature_s=plan.per_feature,
                    moves=moves, filament_mm=filament)
