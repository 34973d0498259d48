"""Names read from inputs become paths in the output: they must stay inside the output folder.

COLMAP allows subfolders in image names (``cam0/0001.jpg``), and our output files are named after
the images (``images/NAME``, ``stereo/depth_maps/NAME.geometric.bin``). A downloaded model whose
image is named ``../../../x.png`` would otherwise make us write outside ``-o``. Every reader checks
its names with :func:`safe_name`, and the output workspace checks every path it builds with
:func:`inside`.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

from idnrefine.errors import IdnError


def safe_name(name: str, source: str | Path | None = None) -> str:
    """``name`` normalised (``./a//b.png`` -> ``a/b.png``), or IdnError naming it and ``source``.

    Subfolders are kept; absolute names, ``..`` components, backslashes, drive letters, NUL and
    empty names are refused.
    """
    bad = None
    if not isinstance(name, str) or not name.strip():
        bad = "is empty"
    elif "\x00" in name:
        bad = "contains a NUL character"
    elif "\\" in name:
        bad = "contains a backslash"
    else:
        p = PurePosixPath(name)
        if p.is_absolute() or (len(name) > 1 and name[1] == ":"):
            bad = "is an absolute path"
        elif ".." in p.parts:
            bad = "climbs out of its folder ('..')"
    if bad is not None:
        raise IdnError(
            f"image name {name!r} {bad}: output files are named after images and must stay inside the output folder",
            source,
        )
    return str(PurePosixPath(*[part for part in PurePosixPath(name).parts if part not in (".", "")]))


def inside(root: Path, path: Path) -> Path:
    """``path`` if it lies inside ``root`` (lexically, after normalisation), else IdnError."""
    import os

    r = os.path.normpath(os.path.abspath(root))
    p = os.path.normpath(os.path.abspath(path))
    if p != r and not p.startswith(r + os.sep):
        raise IdnError("refusing to write outside the output folder", path)
    return path
