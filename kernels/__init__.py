"""OpenCL C 1.2 sources of foamslicer's kernels (package data only).

Each ``*.cl`` file holds one foam or one shared helper; ``slicer.runtime``
loads them by name.
"""
