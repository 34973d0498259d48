"""The self-made demo scene and the end-to-end demo run (``idnrefine demo``).

Imported lazily: the scene makers (``demo.scene``, ``demo.planes``) are data for tests and
training and sit low in the house; ``run_demo`` drives the whole pipeline and sits at the top.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {"run_demo": "run", "DemoScene": "scene", "make_demo_scene": "scene", "write_demo": "scene"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"idnrefine.demo.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'idnrefine.demo' has no attribute {name!r}")
