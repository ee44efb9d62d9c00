"""Slice a model into Marlin G-code with foam infill, one layer at a time.

model -> placed on the bed -> cross-sections at each layer's mid-height
(``slicer.layers``) -> per island perimeters, solid skins and the sparse
region (``slicer.shells``) -> the foam's paths in the sparse region, in the
part's own coordinates (origin at the corner of its bounding box, so a fields
file describes the part wherever it sits on the bed; fields drawn on the model
before --scale/--rotate are read through ``fields.Mapped``, docs/fields.md
"The frame") -> order and travel
(``slicer.planner``) -> moves (``slicer.gcode``).  Cross-sections are kept
only for the window of layers that the skins look at: memory stays flat as
the part grows.  Each layer is planned from its own section and skin mask
alone (it starts at the seam point and ends retracted), so worker processes
(``slicer.layerpool``) plan layers in parallel and this process joins them in
order.  The body is written to a temporary file, estimated
(``slicer.estimate``), and the final file (header + body) replaces the
output atomically.
"""

from __future__ import annotations

import bisect
import io
import itertools
import math
import re
import shutil
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import shapely
from shapely import affinity

from . import (
    __version__,
    anchors,
    graph,
    layerpool,
    planner,
    remaining,
    shells,
    thumbnail,
)
from .durations import format_duration
from .errors import UserError
from .files import atomic_output, temporary_beside
from .gcode import (
    Writer,
    comment_text,
    end_position,
    filament_area,
    machine_limits,
    planner_limits,
    render_template,
    retract_length,
)
from .profiles import theta_star
from .progress import Progress

SEAMS = ("rear", "random")
FOAM_ORDERS = ("trails", "nearest")
MERGE_SPREAD = 4.0     # Slicer.foam_walls: islands evaluated together where their box is at most this times theirs


@dataclass(frozen=True)
class SliceSettings:
    """Slicing options (lengths in mm; 0 for extrusion_width: 1.125 x the nozzle)."""

    layer_height: float = 0.2
    first_layer_height: float = 0.2
    extrusion_width: float = 0.0
    perimeters: int = 2
    top_layers: int = 4
    bottom_layers: int = 3
    infill_density: float = 0.2          # rectilinear sparse infill (--foam none); 0: none at all
    infill_overlap: float = 0.15         # of the extrusion width
    infill_anchor_max: float = 50.0      # mm: infill ends joined along the perimeter up to this (0: never)
    infill_angle: float = 45.0
    infill_smoothing: float = planner.SMOOTHING   # mm: the foam's corners rounded within this (0: exact)
    skirt_loops: int = 1
    skirt_distance: float = 3.0
    brim_width: float = 0.0
    max_unretracted: float = 20.0
    gap_fill: bool = True                # single beads of their own width where loops do not fit
    seam: str = "rear"                   # where each layer starts: "rear" (lined up) or "random" (scattered)
    foam_order: str = "trails"           # "trails": Euler trails, 2-opt; "nearest": seed 002's next closest wall
    resolution: float = 0.0125           # mm: the sections simplified within this (0: the mesh's own detail)
    arcs: bool | None = None             # the foam's rounded corners as G2/G3 arcs (None: the printer's arc_fitting)
    bridges: bool = True                 # skins over air or over the sparse infill printed as bridges

    def width(self, nozzle: float) -> float:
        return self.extrusion_width or round(1.125 * nozzle, 4)

    def validate(self, nozzle: float) -> None:
        def bad(name, why):
            raise UserError(f"slice: --{name.replace('_', '-')} {getattr(self, name)} {why}")
        w = self.width(nozzle)

        def within(v, lo, hi):          # the bounds as the message prints them (0.05 x 0.4 is 0.020000000000000004)
            return float(f"{lo:g}") <= v <= float(f"{hi:g}")

        for name in ("layer_height", "first_layer_height"):
            v = getattr(self, name)
            if not (math.isfinite(v) and within(v, 0.05 * nozzle, 0.8 * nozzle)):
                bad(name, f"is out of range for a {nozzle:g} mm nozzle ({0.05 * nozzle:g}..{0.8 * nozzle:g} mm)")
        if self.extrusion_width and not within(self.extrusion_width, 0.6 * nozzle, 3 * nozzle):
            bad("extrusion_width", f"is out of range for a {nozzle:g} mm nozzle ({0.6 * nozzle:g}..{3 * nozzle:g} mm)")
        if w < max(self.layer_height, self.first_layer_height):
            bad("extrusion_width", "is thinner than the layer height")
        for name, hi in (("perimeters", 20), ("top_layers", 100), ("bottom_layers", 100), ("skirt_loops", 20)):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 <= v <= hi):
                bad(name, f"is out of range (an integer 0..{hi})")
        if not 0.0 <= self.infill_density <= 1.0:
            bad("infill_density", "is out of range (0 <= density <= 1, e.g. 0.2 for 20%; 0: none)")
        if not 0.0 <= self.infill_overlap <= 0.5:
            bad("infill_overlap", "is out of range (a fraction of the extrusion width, 0..0.5)")
        if not (math.isfinite(self.infill_anchor_max) and self.infill_anchor_max >= 0):
            bad("infill_anchor_max", "must be a length of 0 mm or more")
        for name in ("skirt_distance", "brim_width", "max_unretracted"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1000):
                bad(name, "is out of range (mm, 0..1000)")
        if not (math.isfinite(self.infill_smoothing) and 0.0 <= self.infill_smoothing <= w / 2):
            bad("infill_smoothing", f"is out of range (mm, 0..{w / 2:g}: half the extrusion width)")
        if self.seam not in SEAMS:
            bad("seam", f"is not one of {', '.join(SEAMS)}")
        if not (math.isfinite(self.resolution) and 0.0 <= self.resolution <= 0.1):
            bad("resolution", "is out of range (mm, 0..0.1)")
        if self.foam_order not in FOAM_ORDERS:
            bad("foam_order", f"is not one of {', '.join(FOAM_ORDERS)}")
        if not math.isfinite(self.infill_angle):
            bad("infill_angle", "is not a number")


@dataclass
class SliceReport:
    """What a slice produced (also written into the G-code header)."""
    layers: int = 0
    estimated_s: float = 0.0
    filament_mm: float = 0.0
    filament_g: float = 0.0
    length_by_feature: dict = field(default_factory=dict)
    layer_filament: list = field(default_factory=list)     # mm of filament per layer
    layer_length: list = field(default_factory=list)       # mm of extruded path per layer
    layer_heights: list = field(default_factory=list)      # (z, thickness) per layer
    foam_paths: int = 0
    retractions: int = 0
    combed: int = 0                          # travels routed around holes inside the part, unretracted
    unsupported_layers: list = field(default_factory=list)  # layers whose foam overhangs the layer below
    unsupported_mm: float = 0.0                              # length of those beams beyond the limit
    overhang_layers: list = field(default_factory=list)     # layers of the part that need support
    overhang_mm2: float = 0.0                                # their area beyond the limit, in all
    overhang_reach: float = 0.0                              # mm: the farthest it reaches out
    floating_layers: list = field(default_factory=list)     # layers where an island starts in mid-air
    min_wall_slope: float = 45.0                             # degrees: theta* of the profiles, for those
    slowed_layers: int = 0                   # layers slowed down for the material's min_layer_time
    min_layer_time: float = 0.0


@dataclass
class LayerOut:
    """One layer's G-code and what the report counts of it (``Slicer.layer``)."""
    text: str
    filament: float = 0.0            # mm fed, net of this layer's retractions
    extruded: float = 0.0            # mm of filament in its extrusions
    length: float = 0.0
    by_feature: dict = field(default_factory=dict)
    foam_paths: int = 0
    retractions: int = 0
    combed: int = 0
    fill: list | None = None         # the foam's paths and sparse region, for a foam that checks support
    region: object = None
    runs: list = field(default_factory=list)   # (length, full speed, speed cap, 1 if slowed for cooling) of each run
    moves: list = field(default_factory=list)  # its lines written in OpenCL: (first, end character, MoveWords)
    slowed: float = 1.0              # the factor on its speeds for the material's min_layer_time
    overhang: shells.Overhang | None = None     # what it needs support for (shells.unsupported)
    end: tuple | None = None         # where the nozzle is at the layer's end (x, y)
    # A never-retracted material's layer change, combed where the layer below ended (Slicer._layers):
    # (character in text where its first travel is written, its first point, the part a quarter
    # width in from its edge)
    entry: tuple | None = None


FEATURE_SPEED = {"WALL-OUTER": "external_perimeter_speed", "WALL-INNER": "perimeter_speed",
                 "GAP-FILL": "perimeter_speed",
                 "SKIN": "solid_infill_speed", "FILL": "infill_speed", "SKIRT": "first_layer_speed",
                 "BRIDGE": "bridge_speed", "OVERHANG": "bridge_speed", "SKIN-TOP": "top_solid_infill_speed"}
BRIDGED = ("BRIDGE", "OVERHANG")        # printed through the air: round strands, the bridge fan
TYPE_NAMES = {"SKIN-TOP": "SKIN"}        # ;TYPE: as written, for the viewers that read Cura's names
FEATURE_ACCELERATION = {"WALL-OUTER": "perimeter_acceleration", "WALL-INNER": "perimeter_acceleration",
                        "GAP-FILL": "perimeter_acceleration", "SKIN": "infill_acceleration",
                        "SKIN-TOP": "infill_acceleration",
                        "FILL": "infill_acceleration", "BRIDGE": "bridge_acceleration",
                        "OVERHANG": "bridge_acceleration"}
ACCELERATION_KEYS = (*dict.fromkeys(FEATURE_ACCELERATION.values()), "first_layer_acceleration")


def _translate(paths, dx, dy):
    """The paths moved by (dx, dy), in one array (a foam layer has a hundred)."""
    if not paths:
        return []
    lens = np.array([len(p) for p in paths])
    return graph.split_rows(np.concatenate(paths) + np.array([dx, dy]), np.cumsum(lens)[:-1])


class Slicer:
    def __init__(self, mesh, printer, material, settings: SliceSettings, foam=None, quiet=False, *,
                 solid_regions=None, header_extra: dict | None = None, threads: int = 1):
        """``solid_regions``: polygons in the part's own frame printed solid on every layer (e.g. the
        grips of a tensile specimen); ``header_extra``: more ``; foamslicer:`` key/values; ``threads``:
        worker processes planning layers (``slicer.layerpool``; 1: all in this process)."""
        from .layers import layer_heights

        settings.validate(printer.nozzle_diameter)
        self.mesh, self.printer, self.material, self.s, self.foam = mesh, printer, material, settings, foam
        self.quiet = quiet
        self.threads = threads
        self.width = settings.width(printer.nozzle_diameter)
        self.arcs = printer.arc_fitting if settings.arcs is None else settings.arcs
        lo, hi = mesh.bounds
        self.origin = (float(lo[0]), float(lo[1]))          # the part's own frame: its bounding box corner
        self.centre = (np.asarray(lo[:2], float) + np.asarray(hi[:2], float)) / 2.0
        self.rear = np.array([self.centre[0], float(hi[1])])
        self.reach = float(np.hypot(*(hi[:2] - lo[:2]))) / 2.0 + 1.0       # beyond the part from its centre
        self.solid_regions = (affinity.translate(shells.as_multipolygon(solid_regions), *self.origin)
                              if solid_regions is not None and not solid_regions.is_empty else None)
        self.header_extra = dict(header_extra or {})
        self.sparse_regions: list = []             # the layer being planned: each island's sparse region
        self._islands: dict = {}                   # the shells of the islands last used (see island())
        self._layer_limits = None                  # the limits machine_limits sets, for _layer_seconds
        self._outlines = None                      # write(): the sections for the thumbnails
        self.size = tuple(float(v) for v in (hi - lo))
        self._top = float(hi[2])
        self.heights = layer_heights(self._top, settings.layer_height, settings.first_layer_height)
        if not self.heights:
            raise UserError(f"{mesh.name or 'model'}: the part is thinner than the first layer "
                            f"({settings.first_layer_height:g} mm)")
        self.footprint = None                      # the first layer's beads' bounds, skirt and brim too
        self._skirt_fits()
        self._start = render_template(printer.start_gcode, printer, material, self.heights[-1][0], self.footprint)
        # Where the start template leaves the nozzle (None: it does not say), for layer 0's first travel.
        self.start_xy = end_position(self._start)
        if foam is not None:
            foam.check((0.0, 0.0, 0.0, self.size[0], self.size[1], self.size[2]))

    def _skirt_fits(self) -> None:
        """Refuse (UserError) a skirt or brim that would be printed off the bed: the first layer's
        section grown by what ``skirt_and_brim`` lays around it, to the beads' outer edges (kept as
        ``footprint``, which the default purge line keeps clear of)."""
        from .layers import section_bounds

        s, w = self.s, self.width
        z, h = self.heights[0]
        sp = shells.bead_spacing(w, h)
        grow = [w / 2 + max(0, round(s.brim_width / sp) - 1) * sp + w / 2 if s.brim_width > 0 else 0.0]
        if s.skirt_loops > 0:
            grow.append(s.skirt_distance + s.brim_width + w / 2 + (s.skirt_loops - 1) * sp + w / 2)
        bounds = section_bounds(self.mesh, z - h / 2)
        if bounds is None:
            return
        x0, y0, x1, y1 = bounds
        g = max(grow)
        self.footprint = (x0 - g, y0 - g, x1 + g, y1 + g)
        bed = self.printer.bed_size
        over = max(g - x0, g - y0, x1 + g - bed[0], y1 + g - bed[1])
        if g > 0 and over > 1e-6:
            what = "brim" if grow[0] >= grow[-1] else "skirt"
            raise UserError(f"the {what} would reach {over:.1f} mm beyond the bed ({bed[0]:g} x {bed[1]:g} mm) around "
                            f"the first layer ({x1 - x0:.1f} x {y1 - y0:.1f} mm): lessen --brim-width, --skirt-distance "
                            "or --skirt-loops (0: none), or scale the part down")

    def __getstate__(self):
        """Pickled for ``slicer.layerpool``'s workers: everything a layer needs, not the mesh nor the
        start template (this process writes it), nor the layers' heights, which the worker works
        out again (20 bytes a layer: a part of 4000 layers sent 80 KB with each layer)."""
        return {**self.__dict__, "mesh": None, "_islands": {}, "_outlines": None, "heights": None,
                "_start": None}

    def __setstate__(self, state):
        from .layers import layer_heights

        self.__dict__.update(state)
        self.heights = layer_heights(self._top, self.s.layer_height, self.s.first_layer_height)

    # -- per layer ---------------------------------------------------------
    def e_per_mm(self, h: float, width: float | None = None, feature: str = "") -> float:
        """Filament per mm of a bead ``width`` wide (default the extrusion width) and h high; of a
        round strand of the nozzle's diameter for a ``feature`` printed through the air (BRIDGE, and
        OVERHANG: a perimeter over air)."""
        return self._bead(h, width, feature) / filament_area(self.printer) * self.material.extrusion_multiplier

    def _bead(self, h: float, width: float | None = None, feature: str = "") -> float:
        if feature in BRIDGED:
            return shells.round_bead_area(self.printer.nozzle_diameter)
        return shells.bead_area(self.width if width is None else width, h)

    def speed(self, feature: str, index: int, h: float, slow: float = 1.0) -> float:
        """mm/s of a feature's extrusions on layer ``index``, h high, ``slow`` times as fast
        (:meth:`_slower`)."""
        v = self.printer.first_layer_speed if index == 0 else getattr(self.printer, FEATURE_SPEED[feature])
        return self._slower(min(v, self._volumetric_cap(self._bead(h, feature=feature))), slow)

    def _volumetric_cap(self, bead: float) -> float:
        """The fastest mm/s at which a bead of cross-section ``bead`` (mm²) keeps the filament fed,
        the extrusion multiplier counted (what the hotend melts), within ``max_volumetric_speed``.
        PrusaSlicer divides by the bead alone, so a material with a multiplier of 1.05 went 5% over."""
        return self.material.max_volumetric_speed / (bead * self.material.extrusion_multiplier)

    def acceleration(self, feature: str, index: int) -> float | None:
        """The acceleration of ``feature``'s moves on layer ``index``: the printer's
        first_layer_acceleration on the first layer, its perimeter, infill or bridge one, or
        print_acceleration where that is 0; None where the profile sets none of them (no M204 in
        the layers)."""
        p = self.printer
        if not any(getattr(p, k) for k in ACCELERATION_KEYS):
            return None
        if index == 0 and p.first_layer_acceleration:
            return p.first_layer_acceleration
        key = FEATURE_ACCELERATION.get(feature)
        return (getattr(p, key) if key else 0.0) or p.print_acceleration

    def _slower(self, v, slow: float):
        """Speeds v (mm/s; a number or an array) times ``slow`` <= 1 (:meth:`_slowed`), to no less than
        the material's ``min_print_speed``, nor more than v."""
        return v if slow >= 1.0 else np.maximum(v * slow, np.minimum(v, self.material.min_print_speed))

    def foam_walls(self, z_mid: float, regions) -> list:
        """The foam's walls at height z_mid in each of the layer's sparse ``regions`` (one per island),
        from one evaluation over them all where their bounding box is at most ``MERGE_SPREAD`` times
        their own boxes' area (a plate of parts: each evaluation has a fixed cost, a few ms), each
        wall given to the island it lies in (a foam whose walls depend on the point alone,
        ``Foam.pointwise``); None for each where they are worked out one by one."""
        live = [k for k, r in enumerate(regions) if not r.is_empty]
        none = [None] * len(regions)
        if self.foam is None or not self.foam.pointwise or self.s.infill_density <= 0 or len(live) < 2:
            return none
        boxes = np.array([regions[k].bounds for k in live])
        lo, hi = boxes[:, :2].min(axis=0), boxes[:, 2:].max(axis=0)
        if np.prod(hi - lo) > MERGE_SPREAD * np.prod(boxes[:, 2:] - boxes[:, :2], axis=1).sum():
            return none
        ox, oy = self.origin
        union = shapely.union_all([regions[k] for k in live])
        paths = _translate(self.foam.paths(z_mid, affinity.translate(union, -ox, -oy)), ox, oy)
        out = [[] if not r.is_empty else None for r in regions]
        if paths:                                       # a wall's first point: in (or on) its island's region
            first = shapely.points(np.array([p[0] for p in paths]))
            owner = np.argmin([shapely.distance(regions[k], first) for k in live], axis=0)
            for p, k in zip(paths, owner.tolist()):
                out[live[k]].append(p)
        return out

    def sparse_paths(self, index: int, z_mid: float, region, rim=None, walls=None) -> list[np.ndarray]:
        """The sparse infill of one island's sparse region: the foam's walls (``walls``, where
        :meth:`foam_walls` has them), or rectilinear lines (no foam), or nothing at
        ``infill_density`` 0 (a hollow part, its top skin bridged); ends on the region's boundary
        joined along it (``anchors.connect``; rim: where the boundary runs along the perimeters, None
        where all of it does), unless there are no perimeters."""
        if region.is_empty or self.s.infill_density <= 0:
            return []
        if walls is not None:
            paths = walls
        elif self.foam is None:
            spacing = shells.bead_spacing(self.width, self.heights[index][1]) / self.s.infill_density
            angle = self.s.infill_angle + 90.0 * (index % 2)
            paths = shells.hatch(region, spacing, angle)
        else:
            ox, oy = self.origin
            local = affinity.translate(region, -ox, -oy)
            paths = _translate(self.foam.paths(z_mid, local), ox, oy)
        # Without perimeters there is nothing to bond to: a join would be a wall of its own.
        return anchors.connect(paths, region, self.s.infill_anchor_max if self.s.perimeters else 0.0, rim)

    def plan(self, index: int, z: float, h: float, section, solid_mask, pos, below=None,
             above=None) -> list[planner.Extrusion]:
        """The layer's extrusions in print order, starting from nozzle position pos. ``below``: the
        layer below's (cross-section, skin mask), for a layer with skins whose bridges it decides;
        ``above``: the layer above's cross-section (None for the last), for its top surface."""
        s, w = self.s, self.width
        items: list[planner.Extrusion] = []
        over_air, over_sparse, support = self._beneath(section, h, below)
        held = (shells.as_multipolygon(shapely.buffer(below[0], w / 2, quad_segs=4))
                if over_air is not None and not over_air.is_empty else None)
        if index == 0:
            items += self.skirt_and_brim(section, h, pos)
            if items:
                pos = items[-1].points[-1]
        polys = list(section.geoms)
        centres = np.array([p.representative_point().coords[0] for p in polys]) if polys else np.zeros((0, 2))
        z_mid = z - h / 2
        keep = max(8, 2 * len(polys))
        shelled = [self.island(p, h, shapely.intersection(solid_mask, p), keep=keep) for p in polys]
        walls = self.foam_walls(z_mid, [sp for _, _, sp, _ in shelled])
        for k in planner.order_islands(centres, pos):
            isl, solid, sparse, rim = shelled[k]
            for feat, ring in isl.loops:
                ring = planner.start_loop_near(ring, pos)
                if held is None:
                    items.append(planner.Extrusion(ring, feat))
                else:                           # perimeters over air: overhangs, printed as bridges
                    items += [planner.Extrusion(run, "OVERHANG" if over else feat)
                              for run, over in shells.overhang_runs(ring, held, w)]
                pos = ring[-1]
            if isl.gaps:
                order, flip = planner.open_order([p for p, _ in isl.gaps], pos)
                for i, f in zip(order, flip):
                    p, wd = isl.gaps[i]
                    items.append(planner.Extrusion(p[::-1] if f else p, "GAP-FILL", wd[::-1] if f else wd))
                pos = items[-1].points[-1]
            self.sparse_regions.append(sparse)
            spacing = shells.bead_spacing(w, h)
            angle = s.infill_angle + 90.0 * (index % 2)
            if over_air is not None and not solid.is_empty:
                air, inner = shells.bridge_regions(solid, over_air, over_sparse, w)
                strands = self.printer.nozzle_diameter + shells.BRIDGE_GAP
                for region, held in ((air, support), (inner, None)):
                    if region.is_empty:
                        continue
                    solid = shells.as_multipolygon(shapely.difference(solid, region))
                    at = angle if held is None else shells.bridge_angle(region, held, strands)
                    for p in planner.order_open(shells.hatch(region, strands, at), pos):
                        items.append(planner.Extrusion(p, "BRIDGE"))
                        pos = p[-1]
            top = self._top_surface(solid, polys[k], above)
            for region, feat in ((shells.as_multipolygon(shapely.difference(solid, top)), "SKIN"), (top, "SKIN-TOP")):
                for p in planner.order_open(shells.hatch(region, spacing, angle), pos):
                    items.append(planner.Extrusion(p, feat))
                    pos = p[-1]
            for p, c in self.order_fill(self.sparse_paths(index, z_mid, sparse, rim, walls[k]), pos):
                items.append(planner.Extrusion(p, "FILL", centres=c))
                pos = p[-1]
        return items

    def _top_surface(self, solid, island, above):
        """The part of an island's skin ``solid`` that is the top surface (nothing of the layer
        above, ``above``, over it; None: this is the last layer), without slivers narrower than a
        bead, printed at the printer's top_solid_infill_speed (PrusaSlicer's "top solid infill");
        empty where that speed is the solid infill's (0)."""
        v = self.printer.top_solid_infill_speed
        if not v or v == self.printer.solid_infill_speed or solid.is_empty:
            return shells.as_multipolygon(None)
        exposed = island if above is None else shapely.difference(island, above)
        return shells.opening(shells.as_multipolygon(shapely.intersection(solid, exposed)), self.width / 2)

    def _beneath(self, section, h: float, below):
        """(over air, over the sparse infill, support): where this layer's section lies beyond the
        layer below's, and over its sparse region (inside its perimeters, away from its skins, as
        :meth:`island` makes them), and what a strand over air can land on (the layer below; without
        its sparse region in a hollow part, whose inside counts as air); (None, None, None) without
        bridges, or without the layer below."""
        if below is None or not self.s.bridges:
            return None, None, None
        under, mask = below
        air = shells.as_multipolygon(shapely.difference(section, under) if section != under else None)
        inner = shells.inset(under, self.s.perimeters * shells.bead_spacing(self.width, h))
        sparse = shells.as_multipolygon(shapely.difference(inner, shapely.buffer(mask, self.width, quad_segs=4))
                                        if not mask.is_empty else inner)
        if self.s.infill_density <= 0:         # hollow: nothing below the inside either, and nothing to land on
            return (shells.as_multipolygon(shapely.union(air, sparse)), shells.as_multipolygon(None),
                    shells.as_multipolygon(shapely.difference(under, sparse)))
        return air, sparse, under

    def order_fill(self, paths: list[np.ndarray], pos) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """The sparse infill, its corners rounded (``infill_smoothing``), in print order from pos: as
        it comes (a foam's Euler trails, or hatch lines) by nearest neighbour and 2-opt; with
        ``foam_order = "nearest"`` a foam as seed 002 §7's baseline printed it, each wall between
        junctions on its own and the closest one next.  Each path comes with the centres of its
        fillets' chords (``planner.round_corners``) when they are to be written as arcs, else None."""
        nearest = self.s.foam_order == "nearest" and self.foam is not None
        if nearest and paths:
            paths = graph.walls_of(paths)
        if not paths:
            return []
        # All the paths in one array, from the fillets to the order (a foam layer has a hundred).
        flat, centres, lens = planner.round_corners_gathered(
            np.concatenate(paths), [len(p) for p in paths], self.s.infill_smoothing,
            centres=self.arcs and self.foam is not None)        # hatch lines have no corners to round
        last = np.cumsum(lens) - 1
        starts, ends = flat[last + 1 - lens], flat[last]
        order, flip = (planner.nearest_neighbour(starts, ends, pos) if nearest
                       else planner.ends_order(starts, ends, pos))
        paths, centres = planner.ordered(flat, lens, order, flip, centres)
        return list(zip(paths, centres if centres is not None else [None] * len(paths)))

    def island(self, poly, h: float, solid_part, keep: int = 8):
        """(perimeters, solid region, sparse region, rim) of one island of height h whose skin mask
        is solid_part; rim: the boundary of both regions together (lines), which runs along the
        innermost perimeter (``anchors.connect`` joins the sparse infill there), None without a
        solid region (the sparse region's whole boundary is the rim).  Most layers of a part repeat
        the islands of the layer below (the same coordinates): the ``keep`` last used are kept (the
        layer's caller: twice its islands, at least 8; a plate of 16 parts has 16 islands a layer),
        so their insets and overlays are worked out once."""
        key = (poly, h, solid_part)
        hit = self._islands.pop(key, None)              # put back last: the order is the order of use
        if hit is None:
            s = self.s
            isl = shells.island_perimeters(poly, self.width, h, s.perimeters, gap_fill=s.gap_fill)
            inner = isl.inner if s.perimeters else shells.as_multipolygon(poly)
            solid, sparse, clip = shells.split_infill(inner, solid_part, self.width, s.infill_overlap)
            hit = (isl, solid, sparse, None if solid.is_empty else shapely.boundary(clip))
        self._islands[key] = hit
        while len(self._islands) > keep:
            self._islands.pop(next(iter(self._islands)))
        return hit

    def skirt_and_brim(self, section, h, pos) -> list[planner.Extrusion]:
        s, w = self.s, self.width
        sp = shells.bead_spacing(w, h)
        out = self.brim(section, h, pos) if s.brim_width > 0 else []
        if s.skirt_loops > 0:
            base = section.convex_hull
            reach = s.skirt_distance + s.brim_width + w / 2
            for i in reversed(range(s.skirt_loops)):
                for ring in shells.rings(shells.inset(base, -(reach + i * sp))):
                    out.insert(0, planner.Extrusion(planner.start_loop_near(ring, pos), "SKIRT"))
        return out

    def brim(self, section, h, pos) -> list[planner.Extrusion]:
        """The brim's loops on the first layer, outermost first, each started near pos: around the
        islands' outlines only (PrusaSlicer's ``brim_type = outer_only``), never inside a hole. An
        island inside another's hole gets its own brim, within the hole, as far as there is room:
        its loops are cut where their beads would overlap the island around it (pieces shorter than
        a bead left out). Loops of islands side by side, in the same hole or on the bed, merge where
        they meet, as the islands' outlines grown together."""
        s, w = self.s, self.width
        sp = shells.bead_spacing(w, h)
        polys = list(shells.as_multipolygon(section).geoms)
        holes = [(shapely.Polygon(ring), k) for k, p in enumerate(polys) for ring in p.interiors]
        groups: dict = {}                       # the hole each island lies in (None: none): their outlines
        for j, p in enumerate(polys):
            at = p.representative_point()
            around = [(hole.area, i) for i, (hole, k) in enumerate(holes) if k != j and hole.contains(at)]
            groups.setdefault(min(around)[1] if around else None, []).append(shapely.Polygon(p.exterior))
        keys = sorted(groups, key=lambda key: -1 if key is None else key)
        clips = {key: shells.inset(holes[key][0], w / 2) for key in keys if key is not None}
        outlines = {key: shapely.union_all(groups[key]) for key in keys}
        out = []
        for i in reversed(range(max(1, int(round(s.brim_width / sp))))):      # loop 0 touches the part
            for key in keys:
                for ring in shells.rings(shells.inset(outlines[key], -(w / 2 + i * sp))):
                    if key is None or clips[key].covers(shapely.LineString(ring)):
                        out.append(planner.Extrusion(planner.start_loop_near(ring, pos), "SKIRT"))
                        continue
                    cut = shapely.intersection(shapely.LineString(ring), clips[key])
                    cut = shapely.line_merge(cut) if cut.geom_type == "MultiLineString" else cut
                    for piece in shapely.get_parts(cut):
                        if piece.geom_type != "LineString" or piece.length < w:
                            continue
                        c = np.asarray(piece.coords)[:, :2]
                        flip = np.hypot(*(c[-1] - pos)) < np.hypot(*(c[0] - pos))
                        out.append(planner.Extrusion(c[::-1] if flip else c, "SKIRT"))
        return out

    # -- the whole part ----------------------------------------------------
    def sections(self):
        from .layers import cross_sections

        mids = [z - h / 2 for z, h in self.heights]
        tol = self.s.resolution
        last = simple = None
        for sec in cross_sections(self.mesh, mids):
            # A curved surface's facets cut each section into points a fraction of a millimetre apart
            # (two per facet: its edges and its diagonal), more than a printer renders; simplified
            # within the resolution (Douglas-Peucker, keeping the topology; PrusaSlicer's
            # gcode_resolution is the same 0.0125 mm), every offset and overlay after is cheaper and
            # the walls' G-code has chords of a millimetre instead of 0.2 mm.  Equal sections stay equal
            # (a prism's repeated section, which cross_sections gives back as it is, simplified once).
            if sec is not last:
                last, simple = sec, shells.as_multipolygon(shapely.simplify(sec, tol) if tol > 0 else sec)
            yield simple

    def write(self, out_path: str) -> SliceReport:
        p, m = self.printer, self.material
        rep = SliceReport(layers=len(self.heights), layer_heights=list(self.heights),
                          min_layer_time=self.material.min_layer_time,
                          min_wall_slope=theta_star(p, m))
        max_z = self.heights[-1][0]
        self._outlines = thumbnail.Outlines(len(self.heights)) if p.thumbnails else None
        pictures: list[str] = []
        with temporary_beside(out_path) as body:
            sink = _EstimatedFile(body, planner_limits(p), marks=p.remaining_times)
            wr = Writer(sink, p, m)
            wr.begin(self._start)
            bar = Progress(len(self.heights), "slicing", self.quiet)
            try:
                self._layers(wr, rep, bar, self._jobs_then_pictures(pictures))
            finally:
                bar.close()
            if not any(v > 0 for k, v in rep.length_by_feature.items() if k != "SKIRT"):
                raise UserError(f"{self.mesh.name or 'model'}: nothing to print: no layer has a wall, skin or "
                                f"infill (the part is narrower than a bead, {self.width:g} mm, everywhere); "
                                "scale it up, or give a finer nozzle or --extrusion-width")
            end = sink.written                  # where the end template starts
            wr.end(max_z)
            est = sink.estimate()
            rep.estimated_s = est.total_s
            # Every extrusion of the file, the start and end templates' too (a purge line): the
            # filament the estimate reads in it, as `foamslicer estimate` of the file reads it.
            rep.filament_mm = est.filament_mm
            rep.filament_g = rep.filament_mm * filament_area(p) * m.density / 1000.0
            body.flush()
            body.seek(0)
            with atomic_output(out_path) as fh:
                for line in self.header(rep, pictures):
                    fh.write(line + "\n")
                if p.remaining_times:
                    _copy_with_lines(body, fh, *remaining.progress_lines(est, sink.marks, sink.at_layer, end))
                else:
                    shutil.copyfileobj(body, fh)
        return rep

    def _jobs_then_pictures(self, pictures: list[str]):
        """:meth:`jobs`, then the header's thumbnail blocks added to ``pictures``: drawn once the last
        job is out, when every outline is in, while the workers plan the last layers (30 ms that
        were the slice's last otherwise).  Pillow is imported once the first job is out, when the
        workers have started (forked from this process, they would otherwise each carry it, and
        start 10-16 ms later)."""
        jobs = self.jobs()
        for job in itertools.islice(jobs, 1):
            yield job
        if self.printer.thumbnails:
            thumbnail.load_drawing()
        yield from jobs
        for size in self.printer.thumbnails:
            pictures += thumbnail.gcode_lines(thumbnail.render(self._outlines, size), size)

    def jobs(self):
        """(layer index, cross-section, skin mask, below, above) of each layer, in order: the input of
        :meth:`layer`; ``below`` is the layer below's (cross-section, skin mask), None for the first;
        ``above`` the layer above's cross-section, None for the last.
        The first layer's section is the part's shrunk by the printer's elephant_foot_compensation
        (:func:`shells.elephant_foot`); the layer above it sees the part's own.

        Cross-sections are kept for the window of layers the skins look at.
        """
        s = self.s
        B, T = s.bottom_layers, s.top_layers
        window: deque = deque()                 # sections of layers i - B .. i + T (i + 1 at least)
        gen = self.sections()
        n = len(self.heights)
        first = 0                                # layer index of window[0]
        prev = None                              # the layer below's (section, mask)
        for i in range(n):
            while len(window) < (i - first) + max(T, 1) + 1 and first + len(window) < n:
                window.append(next(gen))
            here = window[i - first]
            below = [window[j - first] if j >= 0 else None for j in range(i - B, i)]
            above = [window[j - first] if j - first < len(window) else None for j in range(i + 1, i + 1 + T)]
            mask = shells.skin_masks(below, here, above)
            if self.solid_regions is not None:
                mask = shells.as_multipolygon(shapely.union(mask, shapely.intersection(here, self.solid_regions)))
            if self._outlines is not None:
                self._outlines.add(i, self.heights[i][0], here)
            printed = here
            if i == 0 and self.printer.elephant_foot_compensation > 0:
                printed = shells.elephant_foot(here, self.printer.elephant_foot_compensation)
                mask = shells.as_multipolygon(shapely.intersection(mask, printed))
            yield i, printed, mask, prev, (window[i + 1 - first] if i + 1 < n else None)
            prev = (here, mask)
            while first < i + 1 - B:
                window.popleft()
                first += 1

    def seam_point(self, index: int) -> np.ndarray:
        """Where layer ``index`` starts (its first loop at the vertex nearest this point).

        Each layer starts on its own, not from where the layer below ended, so that layers can be
        planned apart: with ``rear`` at the middle of the part's back edge (largest y), so the seams
        line up there (a rear corner, on a box); with ``random`` at a point around the part at an
        angle drawn from the layer index (the same every run), so the seams scatter.
        """
        if self.s.seam == "random":
            angle = np.random.default_rng(index).uniform(0.0, 2.0 * math.pi)
            return self.centre + self.reach * np.array([math.cos(angle), math.sin(angle)])
        return self.rear

    def fan(self, index: int) -> float:
        return self.material.fan_speed if index >= self.material.disable_fan_first_layers else 0.0

    def layer(self, index: int, here, mask, below=None, above=None) -> LayerOut:
        """Layer ``index``'s G-code from its cross-section and skin mask alone, the layer below's
        (``below``: for the bridges of its skins, and for what it needs support for) and the layer
        above's section (``above``: for its top surface); ``slicer.layerpool`` runs these in
        parallel. It starts from the seam point and ends retracted (a retraction on every layer
        change), and absolute E restarts at 0 (G92), so layers join in any order of work. A layer
        quicker than the material's ``min_layer_time`` is slowed down (:meth:`_slowed`)."""
        z, h = self.heights[index]
        self.sparse_regions = []
        items = (self.plan(index, z, h, here, mask, self.seam_point(index), below if not mask.is_empty else None,
                           above) if not here.is_empty else [])
        out = self._slowed(index, here, items, self._write_layer(index, here, items, 1.0))
        out.runs = []                           # not sent back from a worker
        if below is not None and not here.is_empty:
            out.overhang = shells.unsupported(here, below[0], self.support_step(index), self.width)
        if self.foam is not None and hasattr(self.foam, "layer_support"):
            out.fill = [it.points for it in items if it.feature == "FILL"]
            out.region = (shells.as_multipolygon(shapely.union_all(self.sparse_regions))
                          if self.sparse_regions else None)
        return out

    def support_step(self, index: int) -> float:
        """How far layer ``index`` (> 0) may reach beyond the layer below's section unsupported: the
        rise between their mid-heights over tan(theta*), the stricter of the profiles' min_wall_slope
        (the angle constraint's theta* of seed 002 §4: the flattest wall the printer prints without
        support), plus twice the sections' resolution (a wall exactly as flat as that, simplified)."""
        (z0, h0), (z1, h1) = self.heights[index - 1], self.heights[index]
        rise = (z1 - h1 / 2) - (z0 - h0 / 2)
        theta = math.radians(theta_star(self.printer, self.material))
        return rise / math.tan(theta) + max(2.0 * self.s.resolution, 0.01)

    def _write_layer(self, index: int, here, items, slow: float) -> LayerOut:
        """The G-code of the layer's planned ``items``, every extrusion at ``slow`` times its speed
        (:meth:`speed`)."""
        z, h = self.heights[index]
        buf = io.StringIO()
        wr = Writer(buf, self.printer, self.material)
        wr.moves = []                           # for the estimate: lines it need not read (_EstimatedFile)
        wr.retracted = index > 0 and wr.retract_len > 0     # the layer below ended retracted
        fan = self.fan(index)
        wr.layer(index, z, h, first_layer_temps=(index == 1),
                 fan=None if index > 0 and self.fan(index - 1) == fan else fan)
        out = LayerOut("", slowed=slow, moves=wr.moves)
        if index > 0 and wr.retract_len <= 0 and items:     # its first travel strings: combed in _layers
            out.entry = (buf.tell(), tuple(items[0].points[0]),
                         shells.as_multipolygon(here.buffer(-self.width / 4)))
        self._write_items(wr, items, here, index, h, out, slow)
        wr.retract()
        out.text, out.filament, out.extruded, out.length = buf.getvalue(), wr.filament, wr.layer_filament, wr.layer_length
        out.end = None if wr.x is None else (wr.x, wr.y)
        return out

    def _entry(self, out: LayerOut, end) -> str:
        """The travels that take a never-retracted material (``LayerOut.entry``) from ``end``, where
        the layer below ended, to the layer's first point inside the part (``planner.Combing``, however
        long the way around), as the layer's own travels go; '' where the straight way stays inside,
        or none does (another island)."""
        at, first, inside = out.entry
        route = planner.Combing(inside, math.inf).route(end, first)
        if route is None or len(route) < 2:
            return ""
        buf = io.StringIO()
        wr = Writer(buf, self.printer, self.material)
        for x, y in route[:-1]:
            wr.travel(float(x), float(y), retract=False)
        return buf.getvalue()

    def _slowed(self, index: int, here, items, out: LayerOut) -> LayerOut:
        """The layer written again slower while it takes less than the material's ``min_layer_time``,
        so that it cools before the next one goes on top (PrusaSlicer's "slow down if layer print time
        is below", ``slowdown_below_layer_time``): every extrusion's speed times one factor, never
        below ``min_print_speed`` (nor above its own speed), travels as they were, and bridges and
        overhangs at their own speed (strands in the air, which PrusaSlicer's cooling leaves alone too).

        The layer's time t is Marlin's (``slicer.estimate``) from its seam point on; a layer whose
        extrusions alone, each at its full speed, take ``min_layer_time`` is not estimated.  Each
        round splits t into the travels' (with retracts and primes, which keep their speed), the
        extrusions' length / speed, and the rest, their ramps (speeding up and slowing down at the
        corners), picks the factor at which the three make up the target (the extrusions at their
        floor speed included), writes the layer at that factor and estimates it again: until it takes
        99% of the target, or gets no slower (every extrusion at its floor).  A ramp between corner
        speeds v_c on a block at speed v costs (v - v_c)² / (a v) beyond L / v: as v where the corners
        stop, faster where they only slow down, and nothing once v is down to v_c.  The first round
        takes the ramps as the factor to the power 1.5, between the two: on 20 mm boxes and the tee
        on the four printers, the layers then land at 99-103% of the target, done in one round, but
        for half of the tee's on the Ender-3 (98%), which take another; the next rounds take the
        ramps on the line through the last two rounds.  A layer written with every extrusion at its
        floor is not estimated again: it can get no slower.
        """
        target = self.material.min_layer_time
        runs = np.array(out.runs, dtype=float).reshape(-1, 4)       # length, full speed, cap, slowed?
        adjustable = runs[:, 3] > 0

        def cruise(slow):
            """The extrusions' length / speed at ``slow``: what the layer takes at least."""
            v = np.where(adjustable, self._slower(runs[:, 1], slow), runs[:, 1])
            return float((runs[:, 0] / np.minimum(v, runs[:, 2])).sum())

        if target <= 0 or not items or cruise(1.0) >= target:
            return out
        t, travel = self._layer_seconds(index, out, items[0].points[0])
        floor = self.material.min_print_speed
        quick = adjustable & (runs[:, 1] > floor)
        if not quick.any():
            return out
        lowest = float((floor / runs[quick, 1]).min())               # every extrusion at its floor
        before = None                                   # the round before: (factor, the ramps' seconds)
        for _ in range(4):
            if t >= 0.99 * target or out.slowed <= lowest:
                break
            now = (out.slowed, max(t - travel - cruise(out.slowed), 0.0))

            def ramps(slow, now=now, before=before):
                if before is None:
                    return now[1] * (slow / now[0]) ** 1.5
                return now[1] + (slow - now[0]) * (now[1] - before[1]) / (now[0] - before[0])

            lo, hi = lowest, out.slowed                 # cruise() + ramps() fall as the factor rises
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if cruise(mid) + ramps(mid) > target - travel else (lo, mid)
            before = now
            slower = self._write_layer(index, here, items, lo)
            if lo == lowest and cruise(lo) > 1.001 * t:
                return slower                   # all at the floor: slower, and it can get no slower
            t_slower, travel_slower = self._layer_seconds(index, slower, items[0].points[0])
            if t_slower <= t * 1.001:
                break
            out, t, travel = slower, t_slower, travel_slower
        return out

    def _layer_seconds(self, index: int, out: LayerOut, start) -> tuple[float, float]:
        """Seconds Marlin takes over layer ``index``'s G-code (``out``), from its first point ``start``
        at the layer's height on (the layer below's end is another layer's), and of those, the
        travels' (with retracts and primes)."""
        from .estimate import Estimator

        p = self.printer
        if self._layer_limits is None:
            first = Estimator(planner_limits(p))
            first.feed_text("\n".join(machine_limits(p)) + "\n")
            self._layer_limits = first.lim
        est = Estimator(self._layer_limits)
        est.start_at(*(float(f"{v:.3f}") for v in (start[0], start[1], self.heights[index][0])))
        head = ("M83" if p.relative_e else "M82") + "\n"
        est.feed_text(head + out.text, [(a + len(head), b + len(head), m.words()) for a, b, m in out.moves])
        res = est.result()
        return res.per_layer_s[index], res.per_layer_travel_s[index]

    def _layers(self, wr: Writer, rep: SliceReport, bar: Progress, jobs) -> None:
        below_fill, end = None, None
        for i, out in enumerate(layerpool.map_layers(self, jobs, self.threads)):
            way = self._entry(out, end) if out.entry is not None and end is not None else ""
            if way:                             # the layer change combed: its travels before the first
                at = out.entry[0]
                wr.fh.write(out.text[:at])
                wr.fh.write(way)
                wr.fh.write(out.text[at:], [(a - at, b - at, m) for a, b, m in out.moves])
                rep.combed += 1
            else:
                wr.fh.write(out.text, out.moves)
            end = out.end if out.end is not None else end
            wr.filament += out.filament
            for k, v in out.by_feature.items():
                rep.length_by_feature[k] = rep.length_by_feature.get(k, 0.0) + v
            rep.foam_paths += out.foam_paths
            rep.retractions += out.retractions
            rep.combed += out.combed
            if out.fill is not None:
                self._check_support(i, self.heights[i][1], out.fill, below_fill, rep)
                below_fill = out.fill, out.region
            rep.slowed_layers += out.slowed < 1.0
            if out.overhang is not None:
                rep.overhang_layers.append(i)
                rep.overhang_mm2 += out.overhang.area
                rep.overhang_reach = max(rep.overhang_reach, out.overhang.reach)
                if out.overhang.floating:
                    rep.floating_layers.append(i)
            rep.layer_filament.append(out.extruded)
            rep.layer_length.append(out.length)
            bar.step(f"z={self.heights[i][0]:.2f}")
        wr.retracted = wr.retract_len > 0       # every layer ends retracted (a material that retracts)

    def _check_support(self, index, h, fill, below, rep: SliceReport):
        """Graph foams printed as 2D layers (seed 003 §5.4): beams of this layer farther than
        h / tan(theta*) from the foam of the layer below, inside that layer's sparse region, overhang;
        only a field that varies with z makes them.  ``below``: (foam paths, sparse region) of the
        layer below, or None."""
        from .conefoam import clip_polylines
        from .knearest import unsupported_beams

        if below is not None and fill and below[1] is not None and not below[1].is_empty:
            if len(fill) == len(below[0]) and all(np.array_equal(a, b) for a, b in zip(fill, below[0])):
                return                  # the very beams of the layer below (a foam that does not vary in z)
            ts = getattr(self.foam.settings, "theta_star", 45.0)
            pts = np.concatenate(fill)
            ids = np.repeat(np.arange(len(fill)), [len(p) for p in fill])
            upper = clip_polylines(pts, ids, below[1])
            sup = unsupported_beams(below[0], upper, h / math.tan(math.radians(ts)))
            if not sup.ok:
                rep.unsupported_layers.append(index)
                rep.unsupported_mm += sup.unsupported_length

    def _write_items(self, wr: Writer, items, section, index, h, out: LayerOut, slow: float = 1.0) -> None:
        if not items:
            return
        starts = np.array([it.points[0] for it in items])
        # A layer starts from no known position (the layer below ended retracted): its first travel is
        # free. The first layer's comes from where the start template left the nozzle, unretracted
        # (off the part, a purge line's end): retracted as any travel is that is longer than
        # retract_min_travel, and where the template does not say where it left it.
        prev = np.array([items[0].points[0]] + [it.points[-1] for it in items[:-1]])
        if index == 0 and self.start_xy is not None:
            prev[0] = self.start_xy
        flags = planner.retract_flags(prev, starts, section, self.printer.retract_min_travel, self.s.max_unretracted)
        if index == 0:
            flags[0] = self.start_xy is None or bool(np.hypot(*(starts[0] - prev[0])) > self.printer.retract_min_travel)
        combing = None
        routes: list = [None] * len(items)
        # A material that is never retracted (soft TPU) would string across a hole on any travel that
        # is not combed: its travels comb however long the way around.
        comb_max = self.s.max_unretracted if retract_length(self.printer, self.material) > 0 else math.inf
        for k in np.flatnonzero(flags):
            if index == 0 and k == 0:
                continue                        # from the start template, off the part: never combed
            # Comb: a travel that would cross a hole or leave the outline goes around inside the part
            # (a quarter width in from its edge) instead of retracting, when that stays short.
            if np.hypot(*(starts[k] - prev[k])) > comb_max:
                continue
            if combing is None:
                inside = shells.as_multipolygon(section.buffer(-self.width / 4))
                combing = planner.Combing(inside, comb_max)
            routes[k] = combing.route(prev[k], starts[k])
            if routes[k] is not None:
                flags[k] = False
                out.combed += 1
        out.retractions += int(flags.sum())
        e_mm = {f: self.e_per_mm(h, feature=f) for f in {it.feature for it in items}}
        layer_fan = self.fan(index)
        bridge_fan = self.material.bridge_fan_speed if index >= self.material.disable_fan_first_layers else layer_fan
        feature = None
        k = 0
        while k < len(items):
            it, flag, route = items[k], flags[k], routes[k]
            for x, y in (route[:-1] if route is not None else ()):
                wr.travel(float(x), float(y), retract=False)
            wr.travel(float(it.points[0][0]), float(it.points[0][1]), retract=bool(flag))
            if it.feature != feature:
                if bridge_fan != layer_fan and (feature in BRIDGED) != (it.feature in BRIDGED):
                    wr.fan(bridge_fan if it.feature in BRIDGED else layer_fan)
                wr.feature(TYPE_NAMES.get(it.feature, it.feature))
                accel = self.acceleration(it.feature, index)
                if accel is not None:
                    wr.acceleration(accel)
                feature = it.feature
            j = k + 1
            cap = math.inf
            if it.widths is not None:           # gap fill: E per mm of each point's own bead width
                cap = self._volumetric_cap(shells.bead_area(float(it.widths.max()), h))
                speed = min(float(self.speed(it.feature, index, h, slow)), cap)
                length = wr.extrude(it.points, [self.e_per_mm(h, float(wd)) for wd in it.widths], speed)
            else:
                # It and the paths after it of the same feature, reached by a plain travel: in one go.
                while (j < len(items) and items[j].feature == feature and items[j].widths is None
                       and routes[j] is None and not flags[j]):
                    j += 1
                speed = float(self.speed(it.feature, index, h, 1.0 if feature in BRIDGED else slow))
                length = wr.extrude_chain([items[m].points for m in range(k, j)], e_mm[feature], speed,
                                          centres=[items[m].centres for m in range(k, j)])
            out.runs.append((length, self.speed(it.feature, index, h), cap, float(it.feature not in BRIDGED)))
            out.by_feature[it.feature] = out.by_feature.get(it.feature, 0.0) + length
            if it.feature == "FILL":
                out.foam_paths += j - k
            k = j
        if feature in BRIDGED and bridge_fan != layer_fan:
            wr.fan(layer_fan)                   # the next layer starts with the layer's own fan

    def header(self, rep: SliceReport, pictures: Sequence[str] = ()) -> list[str]:
        """The header's comment lines: foamslicer's settings and figures, the summary other programs
        read (PrusaSlicer's and Cura's), and ``pictures``, the thumbnail blocks."""
        p, m = self.printer, self.material
        vals = {"version": __version__, "model": self.mesh.name or "model", "printer": p.name, "material": m.name,
                "part_size": "x".join(f"{v:.3f}" for v in self.size),
                "part_origin": f"{self.origin[0]:.3f},{self.origin[1]:.3f}",
                "filament_diameter": f"{p.filament_diameter:g}", "filament_density": f"{m.density:g}",
                "extrusion_width": f"{self.width:g}"}
        vals.update({k: v for k, v in asdict(self.s).items() if k != "extrusion_width"})
        vals["arcs"] = self.arcs                # as written: the printer's arc_fitting unless the settings say
        vals["min_layer_time"] = f"{m.min_layer_time:g}"
        vals["min_print_speed"] = f"{m.min_print_speed:g}"
        if self.foam is None:
            vals["foam"] = "none"
        else:
            vals.update(self.foam.describe())
        vals.update(self.header_extra)
        vals["needs_support"] = needs_support(rep)
        vals.update({"layers": rep.layers, "slowed_layers": rep.slowed_layers,
                     "estimated_time_s": f"{rep.estimated_s:.0f}",
                     "filament_mm": f"{rep.filament_mm:.1f}", "filament_g": f"{rep.filament_g:.2f}"})
        out = [f"; generated by foamslicer {__version__}"]
        out += [f"; foamslicer: {comment_text(k)} = {comment_text(v)}" for k, v in vals.items()]
        out += [f"; estimated printing time (normal mode) = {format_duration(rep.estimated_s)}",
                f"; filament used [mm] = {rep.filament_mm:.2f}",
                f"; filament used [g] = {rep.filament_g:.2f}",
                f";Filament used: {rep.filament_mm / 1000:.5f}m", *pictures, ""]
        return out


class _EstimatedFile:
    """The body's file, estimated as it is written (``slicer.estimate.Estimator``, fed a few layers at
    a time) for the header that goes before it: the estimate runs while the layer workers work,
    instead of reading the whole file back after them on one core.

    With ``marks``, for the M73 lines (``remaining.progress_lines``): each ``;LAYER:`` and ``;TYPE:``
    line is a mark, and between them a line start every ``EVERY`` characters or so (a long run of one
    feature takes minutes). The estimator's layers are the marks instead of the file's own
    ``;LAYER:`` lines (``Estimator.feed_text``), so that its per-layer times are the times between
    marks."""

    FEED = 1 << 18                              # characters held before they are estimated
    EVERY = 1024

    def __init__(self, fh, limits, marks: bool = False):
        from .estimate import Estimator

        self.fh, self.est, self.marking = fh, Estimator(limits), marks
        self.held: list[str] = []
        self.size = 0
        self.written = 0                        # characters in all
        self.marks: list[int] = []              # character offset of each mark
        self.at_layer: list[bool] = []          # whether it is a layer's start
        self.fed = 0                            # characters fed to the estimator
        self.count = 0                          # marks fed to the estimator
        self.runs: list = []                    # runs of the lines held with known words: (first, end, MoveWords)

    def write(self, text: str, moves=()) -> None:
        """Whole lines; ``moves``: runs of them written with known words (``Writer.moves``: first and
        end character in text, ``gcode.MoveWords``), which the estimator then need not read."""
        if self.marking:
            self._mark(text)
        self.fh.write(text)
        base = self.written - self.fed
        self.runs += [(base + a, base + b, m) for a, b, m in moves]
        self.held.append(text)
        self.size += len(text)
        self.written += len(text)
        if self.size >= self.FEED:
            self._feed()

    def _mark(self, text: str) -> None:
        base, last = self.written, self.marks[-1] - self.written if self.marks else -self.EVERY
        for m in _MARK.finditer("\n" + text):        # "\n;" is searched for as a literal: 6x quicker than ^;
            last = self._between(text, base, last, m.start())
            self.marks.append(base + m.start())
            self.at_layer.append(m.group(1) == "L")
            last = m.start()
        self._between(text, base, last, len(text))

    def _between(self, text: str, base: int, last: int, stop: int) -> int:
        """Marks at line starts every EVERY characters after ``last`` and before ``stop`` (offsets in
        text, which starts at ``base`` in the file); the last mark's offset."""
        while True:
            at = text.find("\n", max(0, last + self.EVERY), stop) + 1
            if at <= 0 or at >= stop:
                return last
            self.marks.append(base + at)
            self.at_layer.append(False)
            last = at

    def _feed(self) -> None:
        text = "".join(self.held)
        known = [(a, b, moves.words()) for a, b, moves in self.runs]
        if self.marking:
            k = self.count
            end = bisect.bisect_left(self.marks, self.fed + len(text), lo=k)
            self.est.feed_text(text, known, [off - self.fed for off in self.marks[k:end]], k)
            self.count = end
        else:
            self.est.feed_text(text, known)
        self.fed += len(text)
        self.held, self.size, self.runs = [], 0, []

    def estimate(self):
        """The estimate of everything written."""
        self._feed()
        return self.est.result()


_MARK = re.compile(r"\n;(L|T)(?:AYER|YPE):")       # in "\n" + text: the match's start is the line's in text


def _copy_with_lines(src, dst, offsets: list[int], lines: list[str], chunk: int = 1 << 20) -> None:
    """Copy text file ``src`` to ``dst``, writing ``lines[k]`` and a newline at character
    ``offsets[k]`` of it (offsets ascending; each at the start of a line)."""
    pos = 0
    for off, line in zip(offsets, lines):
        while pos < off:
            piece = src.read(min(chunk, off - pos))
            if not piece:
                break
            dst.write(piece)
            pos += len(piece)
        dst.write(line + "\n")
    shutil.copyfileobj(src, dst)


def needs_support(rep: SliceReport) -> str:
    """The header's ``needs_support``: "no", or how many layers need support the slice did not print,
    from which height, and how much of them (``shells.unsupported``)."""
    if not rep.overhang_layers:
        return "no"
    n = len(rep.overhang_layers)
    return (f"{n} layer{'s' * (n > 1)} from z {rep.layer_heights[rep.overhang_layers[0]][0]:.2f} mm, "
            f"{rep.overhang_mm2:.0f} mm2")


def summary(rep: SliceReport, out_path: str) -> str:
    out = (f"wrote {out_path}: {rep.layers} layers, estimated {format_duration(rep.estimated_s)}, "
           f"{rep.filament_mm / 1000:.2f} m of filament ({rep.filament_g:.1f} g)")
    if rep.slowed_layers:
        n = rep.slowed_layers
        out += (f"\nfoamslicer: {n} layer{'s' * (n > 1)} slowed down to cool, towards the material's "
                f"min_layer_time of {rep.min_layer_time:g} s (min_print_speed the floor)")
    if rep.unsupported_layers:
        out += (f"\nfoamslicer: warning: in {len(rep.unsupported_layers)} layers (first: layer "
                f"{rep.unsupported_layers[0]}) foam beams overhang the layer below beyond theta* "
                f"({rep.unsupported_mm:.1f} mm in all): a field varies too fast with z")
    empty = [i for i, f in enumerate(rep.layer_filament) if f <= 0.0]
    if empty:                       # the part is thinner than a bead there: its sections print nothing
        n, first = len(empty), empty[0]
        above = any(f > 0.0 for f in rep.layer_filament[first:])
        out += (f"\nfoamslicer: warning: {n} layer{'s' * (n > 1)} print{'s' * (n == 1)} nothing (first: layer "
                f"{first}, z {rep.layer_heights[first][0]:.2f} mm): the part is thinner than a bead there"
                + (", and what is above has nothing under it" if above else ""))
    if rep.overhang_layers:
        n, first = len(rep.overhang_layers), rep.overhang_layers[0]
        what = (f"first: layer {first}, z {rep.layer_heights[first][0]:.2f} mm; {rep.overhang_mm2:.0f} mm² in all, "
                f"up to {rep.overhang_reach:.1f} mm beyond the layer below")
        if rep.floating_layers:
            f = rep.floating_layers[0]
            what += f"; an island starts in mid-air at layer {f}, z {rep.layer_heights[f][0]:.2f} mm"
        out += (f"\nfoamslicer: warning: {n} layer{'s' * (n > 1)} overhang{'s' * (n == 1)} the layer below "
                f"flatter than min_wall_slope {rep.min_wall_slope:g}° with nothing to bridge to ({what}): "
                "the part needs support, which foamslicer does not print; turn it (--rotate), or slice it "
                "with supports elsewhere and `foamslicer postprocess` that G-code")
    return out



