"""OpenCL C 1.2 sources of foamslicer's kernels (package data only).

Each ``*.cl`` file holds one foam, one shared helper or the G-code move
lines (``gcode.cl``); ``slicer.runtime`` loads them by name.
"""
