"""The environment of a fresh foamslicer process with its own user cache folder."""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cache_env(cache_home) -> dict:
    """os.environ with XDG_CACHE_HOME at ``cache_home`` (foamslicer's cache starts empty) and the
    project on the path; PoCL's own cache of compiled sources stays where it was (no compile from
    scratch)."""
    pocl = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "pocl")
    return {**os.environ, "XDG_CACHE_HOME": str(cache_home), "PYTHONPATH": ROOT,
            "POCL_CACHE_DIR": os.environ.get("POCL_CACHE_DIR", pocl)}
