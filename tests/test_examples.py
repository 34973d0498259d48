"""The scripts in examples/ run as a user runs them (``python examples/X.py``), on the demo scene."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, args: list[str], monkeypatch) -> None:
    monkeypatch.setattr(sys, "argv", [str(EXAMPLES / script), *args])
    runpy.run_path(str(EXAMPLES / script), run_name="__main__")


def test_every_example_is_covered():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(
        ["refine_colmap.py", "solve_numpy.py", "fuse_mesh.py", "evaluate.py"])


def test_solve_numpy(monkeypatch, capsys):
    _run("solve_numpy.py", [], monkeypatch)
    out = capsys.readouterr().out
    assert "hole filled" in out
    abs_rel = float(out.split("Abs Rel ")[1].split()[0])
    assert abs_rel < 0.01, out  # the plane is completed, not just filled


@pytest.mark.slow
def test_refine_colmap(demo_workspace, tmp_path, monkeypatch, capsys):
    ws, _, _ = demo_workspace
    _run("refine_colmap.py", [str(ws), str(tmp_path / "out")], monkeypatch)
    assert "refined 5 views" in capsys.readouterr().out
    assert len(list((tmp_path / "out" / "maps").glob("*.depth.npy"))) == 5


@pytest.mark.slow
def test_fuse_mesh(demo_workspace, tmp_path, monkeypatch, capsys):
    ws, _, _ = demo_workspace
    _run("fuse_mesh.py", [str(ws), str(tmp_path)], monkeypatch)
    assert "vertices" in capsys.readouterr().out and (tmp_path / "mesh.ply").stat().st_size > 1000


@pytest.mark.slow
def test_evaluate(demo_workspace, tmp_path, monkeypatch, capsys):
    ws, gt, _ = demo_workspace
    _run("evaluate.py", [str(ws), str(gt), str(tmp_path / "out")], monkeypatch)
    out = capsys.readouterr().out
    assert "AbsRel" in out and "refined" in out
