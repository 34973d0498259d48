"""TSDF fusion of refined depth maps into meshes."""

from idnrefine.fusion.tsdf import FusionParams, choose_params, fuse_scene, fuse_workspace

__all__ = ["FusionParams", "choose_params", "fuse_scene", "fuse_workspace"]
