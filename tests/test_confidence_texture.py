"""``confidence.texture``: depth matched where the image has no texture is trusted less."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.confidence.texture import texture_confidence
from idnrefine.errors import IdnError
from idnrefine.options import COLMAP_CONSISTENCY, MVS_CONSISTENCY, NETWORK_CONSISTENCY, ConsistencyOptions


def test_flat_noise_and_texture():
    rng = np.random.default_rng(0)
    flat = np.full((60, 80, 3), 128, np.uint8)
    assert np.abs(texture_confidence(flat)).max() < 1e-6  # no texture: nothing to match
    # grey noise of sigma levels is worth about one half (a 7x7 box estimates the variance)
    noise = np.clip(128 + 4.0 * rng.standard_normal((200, 200)), 0, 255)
    f = texture_confidence(noise, window=7, sigma=4.0)
    assert 0.4 < float(np.median(f)) < 0.55
    checker = (np.indices((60, 80)).sum(0) % 2 * 200).astype(np.float32)
    assert texture_confidence(checker).min() > 0.99
    assert texture_confidence(checker).dtype == np.float32


def test_rgb_is_read_as_grey_and_the_window_is_local():
    im = np.full((40, 80, 3), 100, np.uint8)
    im[:, 40:] = (np.indices((40, 40)).sum(0) % 2 * 200)[..., None]  # right half textured
    f = texture_confidence(im, window=7)
    assert f[:, :36].max() < 1e-6  # beyond half a window from the texture: untouched by it
    assert f[:, 44:].min() > 0.99
    with pytest.raises(ValueError, match="odd"):
        texture_confidence(im, window=4)
    with pytest.raises(ValueError, match="sigma"):
        texture_confidence(im, sigma=0)


def test_options_default_and_check():
    for preset in (COLMAP_CONSISTENCY, MVS_CONSISTENCY, NETWORK_CONSISTENCY):
        assert preset.texture_sigma == 4.0 and preset.texture_window == 7
    ConsistencyOptions(texture_sigma=0.0).check()  # 0 switches it off
    with pytest.raises(IdnError, match="texture.sigma"):
        ConsistencyOptions(texture_sigma=-1.0).check()
    with pytest.raises(IdnError, match="texture.window"):
        ConsistencyOptions(texture_window=6).check()


def test_it_multiplies_the_hybrid_confidence_and_speckle_on_a_flat_patch_is_filled_better():
    """A slanted plane, lightly textured (grey std 6) except a patch of sensor noise only (std 1)
    whose depth is speckle (3x3 blocks 30 % off, as a matcher guesses there): the confidence fed to
    the solver is the input's times the texture factor, and the patch's error falls with it (the
    plane's depth comes in from the textured pixels around it), for every seed."""
    import torch

    from idnrefine.demo.planes import intrinsics, plane_maps
    from idnrefine.records import View
    from idnrefine.refine import _confidence, refine_view

    h, w = 64, 80
    K = intrinsics(h, w, 70.0)
    depth, _ = plane_maps(K, h, w, (0.2, 0.1, -1.0), 2.0)
    patch = (slice(20, 44), slice(26, 54))
    for seed in (1, 2, 3):
        rng = np.random.default_rng(seed)
        image = np.clip(128 + 6 * rng.standard_normal((h, w, 1)), 0, 255).repeat(3, 2)
        image[patch] = np.clip(128 + rng.standard_normal((24, 28, 1)), 0, 255).repeat(3, 2)
        image = image.astype(np.uint8)
        guess = depth.astype(np.float32).copy()
        guess[patch] *= 1 + 0.3 * rng.choice([-1.0, 1.0], (8, 10)).repeat(3, 0).repeat(3, 1)[:24, :28]
        v = View(name="v.png", image=image, K=K, cam_from_world=np.eye(4), depth=guess)
        off_opt, on_opt = ConsistencyOptions(texture_sigma=0.0), ConsistencyOptions()
        c_off = _confidence(v, [], off_opt, torch.device("cpu"), False)[0][0, 0].numpy()
        c_on = _confidence(v, [], on_opt, torch.device("cpu"), False)[0][0, 0].numpy()
        np.testing.assert_allclose(c_on, c_off * texture_confidence(image), rtol=1e-5, atol=1e-7)
        sparse = View(name="v.png", image=image, K=K, cam_from_world=np.eye(4), depth=guess, meta={"input": "sparse"})
        np.testing.assert_array_equal(  # SfM points are triangulated features: they keep their confidence
            _confidence(sparse, [], on_opt, torch.device("cpu"), False)[0].numpy(),
            _confidence(sparse, [], off_opt, torch.device("cpu"), False)[0].numpy())

        def err(opt: ConsistencyOptions, v: View = v) -> float:
            r = refine_view(v, [], consistency=opt, geometric=False)
            return float(np.mean(np.abs(r.depth[patch] / depth[patch] - 1)))

        off, on = err(off_opt), err(on_opt)
        assert on < 0.9 * off, (seed, on, off)


def test_depth_from_a_sensor_switches_the_texture_factor_off(demo_workspace, tmp_path, one_torch_thread):
    """``--depth-from sensor`` (RGB-D, LiDAR) runs the preset without the texture factor: the same
    maps as the preset with ``texture_sigma=0``, and not the default's."""
    import dataclasses
    import json

    from click.testing import CliRunner

    from idnrefine.cli import main
    from idnrefine.io.workspace import read_output_workspace
    from idnrefine.pipeline import run_colmap

    ws = demo_workspace[0]
    small = ["--iterations", "1", "--max-image-size", "64", "--device", "cpu", "--images", "0"]
    r = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(tmp_path / "sensor"), *small, "--depth-from", "sensor"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "sensor" / "summary.json").read_text())["options"]["run"]["depth_from"] == "sensor"
    r = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(tmp_path / "default"), *small])
    assert r.exit_code == 0, r.output
    from idnrefine.options import RunOptions

    opts = RunOptions(device="cpu", max_image_size=64, images=("0",),
                      solver=dataclasses.replace(RunOptions().solver, iterations=1),
                      consistency=dataclasses.replace(COLMAP_CONSISTENCY, texture_sigma=0.0))
    run_colmap(ws, tmp_path / "off", opts)
    depth = {k: read_output_workspace(tmp_path / k).views[0].depth for k in ("sensor", "default", "off")}
    np.testing.assert_array_equal(depth["sensor"], depth["off"])
    assert not np.array_equal(depth["sensor"], depth["default"])
    r = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(tmp_path / "bad"), "--depth-from", "radar"])
    assert r.exit_code == 2 and "--depth-from" in r.output
