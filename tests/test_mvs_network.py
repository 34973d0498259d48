"""The paper's network and its training (``idnrefine.mvs.network``, ``idnrefine.mvs.train``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from idnrefine.errors import IdnError
from idnrefine.mvs.network import IDNMVSNet, NetworkConfig, NetworkPredictor, load_checkpoint, save_checkpoint
from idnrefine.mvs.train import collate, load_config, synthetic_samples, train, training_loss
from idnrefine.options import LossWeights

TINY = NetworkConfig(features=8, groups=2, channels3d=4, planes=16, normal_channels=8)


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    samples = synthetic_samples((64, 48), 2, rng)
    return collate([next(samples), next(samples)], "cpu")


def test_forward_shapes(batch):
    torch.manual_seed(0)
    net = IDNMVSNet(TINY).eval()
    with torch.no_grad():
        o = net(batch["image"], batch["sources"], batch["K"], batch["K_src"], batch["src_from_tgt"],
                batch["depth_min"], batch["depth_max"])
    b, h, w = 2, 48, 64
    assert o.depth.shape == (b, 1, h, w) and o.normal.shape == (b, 3, h, w)
    assert o.confidence.shape == (b, 1, h, w) and o.confidence_normal.shape == (b, 1, h, w)
    assert o.prob.shape == (b, TINY.planes, h // 4, w // 4)
    assert torch.allclose(o.prob.sum(1), torch.ones(1), atol=1e-5)
    assert (o.depth >= batch["depth_min"] - 1e-4).all() and (o.depth <= batch["depth_max"] + 1e-3).all()
    assert torch.allclose(o.normal.norm(dim=1), torch.ones(1), atol=1e-4)
    assert 0 <= o.confidence.min() and o.confidence.max() <= 1


def test_training_steps_reduce_the_loss(batch):
    torch.manual_seed(0)
    net = IDNMVSNet(TINY)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        loss, _ = training_loss(net, batch, LossWeights())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])


def test_stage2_loss_backpropagates_through_the_solver(batch):
    torch.manual_seed(0)
    net = IDNMVSNet(TINY)
    loss, parts = training_loss(net, batch, LossWeights(), stage=2, solver_iterations=2)
    loss.backward()
    assert {"depth_solved", "normal_solved"} <= set(parts)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters() if p.requires_grad)


def test_checkpoint_round_trip(tmp_path, batch):
    torch.manual_seed(0)
    net = IDNMVSNet(TINY).eval()
    path = save_checkpoint(tmp_path / "m.pt", net, step=7, train_config={"a": 1})
    back, state = load_checkpoint(path)
    assert state["step"] == 7 and state["train_config"] == {"a": 1} and back.config == TINY
    args = (batch["image"], batch["sources"], batch["K"], batch["K_src"], batch["src_from_tgt"],
            batch["depth_min"], batch["depth_max"])
    with torch.no_grad():
        assert torch.equal(net(*args).depth, back(*args).depth)
    p = NetworkPredictor.from_checkpoint(path)(*args)
    assert p.depth.shape == (2, 1, 48, 64)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(IdnError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")


def test_train_runs_checkpoints_and_resumes(tmp_path):
    cfg = {"output": str(tmp_path / "run"), "network": {"features": 8, "groups": 2, "channels3d": 4, "planes": 8,
                                                         "normal_channels": 8},
           "data": {"synthetic": True, "size": [48, 32], "synthetic_size": [48, 32]},
           "stage1_steps": 2, "stage2_steps": 1, "batch_size": 1, "checkpoint_every": 1, "solver_iterations": 1}
    r = train(cfg)
    assert r["steps"] == 3 and (tmp_path / "run" / "final.pt").is_file() and (tmp_path / "run" / "loss.png").is_file()
    assert [h["stage"] for h in r["history"]] == [1, 1, 2]
    cfg["stage2_steps"] = 2
    r2 = train(cfg)  # resumes from last.pt: one more step
    assert r2["steps"] == 4 and len(r2["history"]) == 4
    assert json.loads((tmp_path / "run" / "history.json").read_text())[-1]["step"] == 4


def test_config_errors(tmp_path):
    with pytest.raises(IdnError, match="not found"):
        load_config(tmp_path / "nope.json")
    (tmp_path / "c.json").write_text('{"stage1_step": 3}')
    with pytest.raises(IdnError, match="unknown config keys: stage1_step"):
        load_config(tmp_path / "c.json")
    (tmp_path / "c.yaml").write_text("stage1_steps: 3\ndata: {size: [32, 32]}\n")
    cfg = load_config(tmp_path / "c.yaml")
    assert cfg.stage1_steps == 3 and cfg.data.size == (32, 32) and cfg.data.synthetic is True


class _Payload:
    """Any class a pickle can rebuild: a checkpoint carrying one could run code when unpickled."""

    def __reduce__(self):
        return (print, ("this must never run",))


def test_checkpoint_with_a_pickled_object_is_refused(tmp_path, capsys):
    state = {"format": "idnrefine-mvs", "version": 1, "network": dataclasses.asdict(TINY),
             "model": IDNMVSNet(TINY).state_dict(), "extra": _Payload()}
    torch.save(state, tmp_path / "evil.pt")
    with pytest.raises(IdnError, match="evil.pt.*refused"):
        load_checkpoint(tmp_path / "evil.pt")
    assert "this must never run" not in capsys.readouterr().out
