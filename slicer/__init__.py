"""foamslicer's slicer package: fields, sites, foams, layers, paths, G-code."""

__version__ = "0.1.0"
