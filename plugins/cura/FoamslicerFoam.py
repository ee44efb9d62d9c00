"""Cura post-processing script: replace Cura's sparse infill (``;TYPE:FILL``) with a foamslicer foam.

Install: copy this file into Cura's ``scripts`` folder (Help -> Show Configuration Folder, then
``scripts/``; or the PostProcessingPlugin's own ``scripts`` folder) and restart Cura; then
Extensions -> Post Processing -> Modify G-Code -> Add a script -> "Foamslicer foam".

The script runs the same engine as ``foamslicer postprocess`` (docs/postprocess.md), as a
subprocess on a temporary file: the field "foamslicer executable" is its path (default
``foamslicer``, found on PATH; spaces in a path are kept; it may carry arguments, e.g. ``/path/python
-m slicer.cli``, quoting a path with spaces then). Cura's own settings (layer height, infill layer
thickness, line widths, infill density, retraction, z-hop, travel speed, the nozzles' offsets) are
passed to it as ``CURA_<SETTING>`` environment variables, read from the active machine when Cura is
there; one the extruders differ in as a list, a value per extruder (``0,18``). A cell size of 0 (the
default) has the engine choose the foam's cell for Cura's infill density.
When foamslicer cannot edit the G-code it leaves it unchanged and the reason goes to Cura's log.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import tempfile

from ..Script import Script

HEADER = "; foamslicer postprocess:"
LAYER = ";LAYER:"
END = ";End of Gcode"          # CuraEngine's last line; foamslicer takes a file without it as truncated
# Cura settings the engine reads (slicer/postprocess.py, cura_config); the foam extrudes as much per mm
# as Cura's own infill lines do, so their flow and the filament's diameter are not among them.
CURA_KEYS = ("layer_height", "layer_height_0", "infill_sparse_thickness", "line_width", "infill_line_width",
             "wall_line_width_0", "wall_line_width_x", "infill_overlap", "infill_overlap_mm", "retraction_enable",
             "retraction_amount", "retraction_retract_speed", "retraction_prime_speed", "retraction_min_travel",
             "retraction_hop_enabled", "retraction_hop", "retraction_combing", "speed_travel", "machine_firmware_retract",
             "zig_zaggify_infill", "infill_sparse_density", "machine_nozzle_offset_x", "machine_nozzle_offset_y",
             "machine_use_extruder_offset_to_offset_coords", "gradual_infill_steps")


def _log(message: str) -> None:
    try:
        from UM.Logger import Logger
        Logger.log("w", "FoamslicerFoam: %s", message)
    except ImportError:
        import sys
        print(f"FoamslicerFoam: {message}", file=sys.stderr)


def _cura_environment() -> dict[str, str]:
    """``CURA_<KEY>`` for the active machine's settings, or nothing outside Cura: each extruder's value
    (T0, T1, ... as Cura numbers them), as one where they agree, else as a list (``0,18``), which the
    engine reads in the column of the tool that prints each block."""
    try:
        from cura.CuraApplication import CuraApplication
    except ImportError:
        return {}
    try:
        stack = CuraApplication.getInstance().getGlobalContainerStack()
        sources = (stack.extruderList if stack is not None else []) or [stack]
        out = {}
        for key in CURA_KEYS:
            values = [str(v) for v in (source.getProperty(key, "value") for source in sources) if v is not None]
            if len(values) != len(sources):           # not every extruder's: the first one's for all
                values = values[:1]
            if values:
                out["CURA_" + key.upper()] = values[0] if len(set(values)) == 1 else ",".join(values)
        return out
    except Exception as exc:  # noqa: BLE001  (a settings API change must not break the slice)
        _log(f"could not read Cura's settings ({exc}); the engine uses its defaults")
        return {}


def executable_words(text: str) -> list[str]:
    """The "foamslicer executable" field as a command's words: a path to a file as it is, spaces and
    all (C:\\Users\\John Doe\\...\\foamslicer.exe); else split as a shell would, a word in double
    quotes on Windows losing its quotes ("C:\\Program Files\\Python\\python.exe" -m slicer.cli)."""
    text = text.strip()
    if os.path.isfile(text):
        return [text]
    if os.name != "nt":
        return shlex.split(text)
    return [w[1:-1] if len(w) >= 2 and w[0] == w[-1] == '"' else w for w in shlex.split(text, posix=False)]


def split_like(data: list[str], text: str) -> list[str] | None:
    """``text`` (the edited join of ``data``) cut into a list shaped like ``data``: the elements
    before the first ``;LAYER:`` element and after the last one by their line counts (they are
    unchanged), the layers at their ``;LAYER:`` lines; foamslicer's header line goes into the element
    that holds the line before it. None when the shapes do not match."""
    lines = text.splitlines(keepends=True)
    header = next((k for k, ln in enumerate(lines[:200]) if ln.startswith(HEADER)), None)
    head_line = lines.pop(header) if header is not None else None
    is_layer = [d.startswith(LAYER) for d in data]
    if True not in is_layer:
        return None
    first = is_layer.index(True)
    last = len(data) - 1 - is_layer[::-1].index(True)
    n_pre = sum(len(d.splitlines(keepends=True)) for d in data[:first])
    n_post = sum(len(d.splitlines(keepends=True)) for d in data[last + 1:])
    if n_pre + n_post > len(lines):
        return None
    pre, mid, post = lines[:n_pre], lines[n_pre:len(lines) - n_post], lines[len(lines) - n_post:]
    out: list[list[str]] = []
    for d in data[:first]:
        k = len(d.splitlines(keepends=True))
        out.append(pre[:k])
        pre = pre[k:]
    layers: list[list[str]] = []
    for ln in mid:
        if ln.startswith(LAYER) or not layers:
            layers.append([])
        layers[-1].append(ln)
    if len(layers) != last - first + 1 or not all(c[0].startswith(LAYER) for c in layers):
        return None
    out += layers
    for d in data[last + 1:]:
        k = len(d.splitlines(keepends=True))
        out.append(post[:k])
        post = post[k:]
    if head_line is not None:
        seen = 0
        for chunk in out:                       # after the line that preceded it
            if seen + len(chunk) >= header:
                chunk.insert(header - seen, head_line)
                break
            seen += len(chunk)
    return ["".join(c) for c in out]


class FoamslicerFoam(Script):
    """Cura's sparse infill replaced by foam, with foamslicer's engine."""

    def getSettingDataString(self) -> str:
        return json.dumps({
            "name": "Foamslicer foam",
            "key": "FoamslicerFoam",
            "metadata": {},
            "version": 2,
            "settings": {
                "foam": {"label": "Foam", "description": "cone: cone-Voronoi foam; knearest: k-nearest foam",
                         "type": "enum", "options": {"cone": "Cone-Voronoi", "knearest": "k-nearest"},
                         "default_value": "cone"},
                "mu": {"label": "Stiffness mu", "description": "Cone foam's mu, in (0, 1)", "type": "float",
                       "default_value": 0.6, "minimum_value": "0.01", "maximum_value": "0.99",
                       "enabled": "foam == 'cone'"},
                "theta": {"label": "Slope theta", "description": "Cone foam's wall slope", "unit": "°",
                          "type": "float", "default_value": 45.0, "minimum_value": "1", "maximum_value": "89",
                          "enabled": "foam == 'cone'"},
                "cell": {"label": "Cell size", "description": "Coarse site cell; 0: chosen so that the foam"
                         " uses about as much filament as Cura's Infill Density", "unit": "mm", "type": "float",
                         "default_value": 0.0, "minimum_value": "0"},
                "label": {"label": "Label square", "description": "Cone foam's label square size", "unit": "mm",
                          "type": "float", "default_value": 0.1, "minimum_value": "0",
                          "enabled": "foam == 'cone'"},
                "fields": {"label": "Fields file", "description": "TOML file of parameter fields (optional)",
                           "type": "str", "default_value": ""},
                "executable": {"label": "foamslicer executable",
                               "description": "Path of the foamslicer command (arguments allowed)",
                               "type": "str", "default_value": "foamslicer"},
            },
        })

    def _command(self, src: str, dst: str) -> list[str]:
        foam = str(self.getSettingValueByKey("foam") or "cone")
        cmd = executable_words(str(self.getSettingValueByKey("executable") or "foamslicer"))
        cmd += ["postprocess", src, "-o", dst, "--quiet", "--foam", foam]
        cell = float(self.getSettingValueByKey("cell") or 0.0)
        if cell > 0:                                   # else the engine's choice, for the infill density
            cmd += ["--cell", str(cell)]
        if foam == "cone":
            # mu and theta at the engine's defaults are left to it: Cura cannot say whether they were
            # set, and a fields file's constant mu or theta would then meet a second value of it
            # (refused: "--mu 0.6 and the field mu of f.toml (0.5 everywhere) both set the foam's mu").
            for key, default in (("mu", 0.6), ("theta", 45.0)):
                value = float(self.getSettingValueByKey(key))
                if value != default:
                    cmd += [f"--{key}", str(value)]
            cmd += ["--label", str(self.getSettingValueByKey("label"))]
        fields = str(self.getSettingValueByKey("fields") or "").strip()
        if fields:
            cmd += ["--fields", fields]
        return cmd

    def execute(self, data: list[str]) -> list[str]:
        with tempfile.TemporaryDirectory(prefix="foamslicer-cura-") as tmp:
            src, dst = os.path.join(tmp, "cura.gcode"), os.path.join(tmp, "foam.gcode")
            text = "".join(data)
            tail = [ln for ln in text[-4096:].splitlines() if ln.strip()]
            added = not tail or not tail[-1].startswith((END, ";SETTING_3"))
            if added:                                  # a list that does not end as CuraEngine's does
                text += ("" if text.endswith("\n") else "\n") + END + "\n"
            with open(src, "w", encoding="utf-8", newline="") as fh:
                fh.write(text)
            env = dict(os.environ)
            env.update(_cura_environment())
            try:
                run = subprocess.run(self._command(src, dst), capture_output=True, text=True, env=env,
                                     timeout=3600, check=False)
            except (OSError, subprocess.SubprocessError) as exc:
                _log(f"could not run foamslicer: {exc}; G-code left unchanged")
                return data
            if run.returncode != 0 or not os.path.exists(dst):
                _log(f"foamslicer exit {run.returncode}: {run.stderr.strip()[-500:]}; G-code left unchanged")
                return data
            with open(dst, encoding="utf-8", newline="") as fh:
                text = fh.read()
        if added:
            text = text[:text.rindex(END)]
            if not "".join(data).endswith("\n"):
                text = text[:-1]
        out = split_like(data, text)
        if out is None:
            _log("foamslicer's output does not split into Cura's layers; G-code left unchanged")
            return data
        return out
