"""The self-made demo scene and the end-to-end demo run (``idnrefine demo``)."""

from idnrefine.demo.run import run_demo
from idnrefine.demo.scene import DemoScene, make_demo_scene, write_demo

__all__ = ["DemoScene", "make_demo_scene", "run_demo", "write_demo"]
