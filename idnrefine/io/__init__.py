"""Readers and writers: the only layer that touches files."""

from idnrefine.io.view import Scene, View

__all__ = ["Scene", "View"]
