"""Readers and writers: the only layer that touches files.

The public functions are imported lazily (``from idnrefine.io import read_colmap``) so that
importing the records does not pull in pycolmap, OpenCV or OpenEXR.
"""

from __future__ import annotations

import importlib

from idnrefine.records import Scene, View

_LAZY = {
    "read_array": "colmap_dense",
    "write_array": "colmap_dense",
    "read_colmap": "colmap",
    "sparse_depth": "colmap",
    "undistort_workspace": "colmap",
    "read_posed": "posed",
    "write_idn_folder": "posed",
    "read_mvsnet": "mvsnet",
    "write_mvsnet": "mvsnet",
    "detect_mvsnet": "mvsnet",
    "read_openmvs": "openmvs",
    "write_dmap": "openmvs",
    "detect_openmvs": "openmvs",
    "save_map": "maps",
    "load_map": "maps",
    "colorize_depth": "preview",
    "colorize_normal": "preview",
    "colorize_confidence": "preview",
    "preview_strip": "preview",
    "save_png": "preview",
    "OutputWorkspace": "workspace",
    "read_output_workspace": "workspace",
}

__all__ = ["Scene", "View", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"idnrefine.io.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'idnrefine.io' has no attribute {name!r}")
