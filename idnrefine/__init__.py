"""idnrefine: complete, planar-consistent depth and normal maps from noisy multi-view stereo.

The core is the confidence-based iterative depth-normal solver of Zhao et al. (ICCV 2021),
see :mod:`idnrefine.solver`. Heavy submodules are imported lazily so that ``import idnrefine``
and ``idnrefine --help`` stay fast.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "IdnError"]

from idnrefine.errors import IdnError  # noqa: E402
