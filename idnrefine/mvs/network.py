"""The paper's initial-geometry network (Zhao et al., ICCV 2021, supplementary), sized for CPUs.

- a shared 2D feature encoder (stride 4);
- a plane-sweep feature cost volume over the source views: group-wise correlation of target and
  warped source features, averaged over the sources that see each hypothesis;
- a small 3D U-Net regularising the volume into per-plane matching logits;
- soft-argmin over planes uniform in inverse depth -> depth;
- a normal head fed with the regularised volume and the voxel coordinates (the camera-frame point of
  each pixel and plane, scaled by the depth range), pooled over planes by the depth probability;
- depth- and normal-confidence heads (sigmoid) on the probability volume's statistics and the
  normal features.

Outputs are upsampled to the input resolution. ``NetworkConfig.small()`` (default) runs a 640x480
view in a few seconds on a CPU core pair; ``NetworkConfig.full()`` is the paper-sized model.
"""

from __future__ import annotations

import dataclasses
import pickle
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from idnrefine import geometry
from idnrefine.mvs.planesweep import inverse_depth_planes, warp_source
from idnrefine.mvs.prediction import Prediction

Tensor = torch.Tensor

#: where a shipped default checkpoint lives (none is shipped unless it beats the plane sweep)
WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "idn_mvs.pt"


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of :class:`IDNMVSNet`.

    Attributes:
        features: encoder output channels.
        groups: correlation groups (``features`` must be divisible).
        channels3d: base channels of the 3D U-Net.
        planes: depth hypotheses.
        normal_channels: channels of the normal head.
    """

    features: int = 16
    groups: int = 4
    channels3d: int = 8
    planes: int = 48
    normal_channels: int = 16

    def check(self) -> NetworkConfig:
        """IdnError naming the first size that cannot build a network (checkpoint or config)."""
        from idnrefine.errors import IdnError

        for name in ("features", "groups", "channels3d", "planes", "normal_channels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise IdnError(f"network {name} must be a positive integer, got {v!r}")
        if self.features % self.groups:
            raise IdnError(f"network features ({self.features}) must be divisible by groups ({self.groups})")
        if self.planes < 2:
            raise IdnError(f"network planes must be at least 2, got {self.planes}")
        return self

    @classmethod
    def small(cls) -> NetworkConfig:
        return cls()

    @classmethod
    def full(cls) -> NetworkConfig:
        return cls(features=32, groups=8, channels3d=16, planes=96, normal_channels=32)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _conv3d(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class FeatureNet(nn.Module):
    """``(B, 3, H, W)`` RGB 0-255 -> ``(B, C, H/4, W/4)`` features."""

    def __init__(self, out: int) -> None:
        super().__init__()
        c = max(out // 2, 8)
        self.net = nn.Sequential(
            _conv(3, c),
            _conv(c, c),
            _conv(c, 2 * c, 2),
            _conv(2 * c, 2 * c),
            _conv(2 * c, 2 * c, 2),
            _conv(2 * c, 2 * c),
            nn.Conv2d(2 * c, out, 3, 1, 1),
        )

    def forward(self, image: Tensor) -> Tensor:
        return self.net(image / 127.5 - 1.0)


class CostRegNet(nn.Module):
    """3D U-Net: ``(B, G, D, H, W)`` -> features ``(B, C, D, H, W)`` and logits ``(B, D, H, W)``."""

    def __init__(self, cin: int, c: int) -> None:
        super().__init__()
        self.c0 = _conv3d(cin, c)
        self.c1 = nn.Sequential(_conv3d(c, 2 * c, 2), _conv3d(2 * c, 2 * c))
        self.c2 = nn.Sequential(_conv3d(2 * c, 4 * c, 2), _conv3d(4 * c, 4 * c))
        self.u1 = nn.Sequential(
            nn.ConvTranspose3d(4 * c, 2 * c, 3, 2, 1, output_padding=1, bias=False),
            nn.BatchNorm3d(2 * c),
            nn.ReLU(inplace=True),
        )
        self.u0 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, c, 3, 2, 1, output_padding=1, bias=False),
            nn.BatchNorm3d(c),
            nn.ReLU(inplace=True),
        )
        self.out = nn.Conv3d(c, 1, 3, 1, 1)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        d, h, w = x.shape[-3:]
        # pad to multiples of 4 for the two stride-2 levels
        pd, ph, pw = (-d) % 4, (-h) % 4, (-w) % 4
        x = F.pad(x, (0, pw, 0, ph, 0, pd), mode="replicate")
        a = self.c0(x)
        b = self.c1(a)
        c = self.c2(b)
        b = b + self.u1(c)
        a = a + self.u0(b)
        a = a[:, :, :d, :h, :w]
        return a, self.out(a)[:, 0]


@dataclass
class NetworkOutput:
    """Raw network output (full resolution unless noted).

    Attributes:
        depth, normal, confidence, confidence_normal: as :class:`Prediction`.
        prob: ``(B, D, h, w)`` plane probabilities at the feature resolution.
    """

    depth: Tensor
    normal: Tensor
    confidence: Tensor
    confidence_normal: Tensor
    prob: Tensor


class IDNMVSNet(nn.Module):
    """Initial depth, normal and their confidences from a target and ``S`` source views."""

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or NetworkConfig()
        if config.features % config.groups:
            raise ValueError("features must be divisible by groups")
        self.feature = FeatureNet(config.features)
        self.reg = CostRegNet(config.groups, config.channels3d)
        cn = config.normal_channels
        self.normal3d = nn.Sequential(_conv3d(config.channels3d + 3, cn), nn.Conv3d(cn, cn, 3, 1, 1))
        self.normal2d = nn.Sequential(_conv(cn + config.features, cn), nn.Conv2d(cn, 3, 3, 1, 1))
        self.conf_d = nn.Sequential(_conv(4 + config.features, 16), nn.Conv2d(16, 1, 3, 1, 1))
        self.conf_n = nn.Sequential(_conv(cn + 4, 16), nn.Conv2d(16, 1, 3, 1, 1))

    def forward(
        self,
        image: Tensor,
        sources: Tensor,
        K: Tensor,
        K_src: Tensor,
        src_from_tgt: Tensor,
        depth_min: float,
        depth_max: float,
        planes: int | None = None,
    ) -> NetworkOutput:
        """Args: ``image (B,3,H,W)`` RGB 0-255, ``sources (B,S,3,H,W)``, ``K (B,3,3)``,
        ``K_src (B,S,3,3)``, ``src_from_tgt (B,S,4,4)``; planes overrides the config's count."""
        b, s = sources.shape[:2]
        h, w = image.shape[-2:]
        cfg = self.config
        d_n = planes or cfg.planes
        feats = self.feature(torch.cat([image, sources.flatten(0, 1)], 0))
        ft, fs = feats[:b], feats[b:].view(b, s, *feats.shape[1:])
        fh, fw = ft.shape[-2:]
        k_t = geometry.scale_intrinsics(K, fw / w, fh / h)
        k_s = geometry.scale_intrinsics(K_src.flatten(0, 1), fw / w, fh / h).view(b, s, 3, 3)
        inv = inverse_depth_planes(depth_min, depth_max, d_n, device=image.device, dtype=image.dtype)
        depth_h = (1.0 / inv).view(1, -1, 1, 1).expand(b, -1, fh, fw)
        g, c = cfg.groups, cfg.features
        ftg = ft.view(b, g, c // g, 1, fh, fw)
        vol = ft.new_zeros(b, g, d_n, fh, fw)
        cnt = ft.new_zeros(b, 1, d_n, fh, fw)
        for j in range(s):
            warped, inside = warp_source(fs[:, j], depth_h, k_t, k_s[:, j], src_from_tgt[:, j])
            warped = warped.view(b, g, c // g, d_n, fh, fw)
            corr = (warped * ftg).mean(2)  # group-wise correlation
            m = inside[:, None].to(vol.dtype)
            vol = vol + corr * m
            cnt = cnt + m
        vol = vol / cnt.clamp_min(1.0)
        feat3d, logits = self.reg(vol)
        prob = torch.softmax(logits, 1)  # (B, D, h, w)
        inv_d = (prob * inv.view(1, -1, 1, 1)).sum(1, keepdim=True)

        # voxel coordinates: the camera-frame point of every (plane, pixel), scaled to the range
        r = geometry.rays(k_t, fh, fw)  # (B,3,h,w)
        vox = depth_h[:, None] * r[:, :, None] / depth_max  # (B,3,D,h,w)
        nf = self.normal3d(torch.cat([feat3d, vox], 1))
        nf = (nf * prob[:, None]).sum(2)  # pooled over planes by the depth probability
        n_raw = self.normal2d(torch.cat([nf, ft], 1))

        ar = torch.arange(d_n, device=image.device, dtype=image.dtype).view(1, -1, 1, 1)
        idx = (prob * ar).sum(1, keepdim=True)
        band = (prob * ((ar - idx).abs() <= 2).to(prob.dtype)).sum(1, keepdim=True)
        entropy = -(prob * prob.clamp_min(1e-8).log()).sum(1, keepdim=True) / torch.log(torch.tensor(float(d_n)))
        stats = torch.cat([prob.max(1, keepdim=True)[0], band, entropy, cnt[:, :, 0].amax(1, keepdim=True) / s], 1)
        c_d = torch.sigmoid(self.conf_d(torch.cat([stats, ft], 1)))
        c_n = torch.sigmoid(self.conf_n(torch.cat([nf, stats], 1)))

        up = lambda x: F.interpolate(x, (h, w), mode="bilinear", align_corners=False)  # noqa: E731
        depth = 1.0 / up(inv_d).clamp(1.0 / depth_max, 1.0 / depth_min)
        normal = up(n_raw)
        normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-6)
        # face the camera (n . r < 0)
        rr = geometry.rays(K, h, w)
        flip = ((normal * rr).sum(1, keepdim=True) > 0).to(normal.dtype)
        normal = normal * (1 - 2 * flip)
        return NetworkOutput(depth, normal, up(c_d).clamp(0, 1), up(c_n).clamp(0, 1), prob)


def save_checkpoint(
    path: str | Path,
    model: IDNMVSNet,
    *,
    optimizer=None,
    step: int = 0,
    stage: int = 1,
    train_config: dict | None = None,
    history: list | None = None,
) -> Path:
    """Write a checkpoint (weights, network config, training config, optimiser, history) atomically."""
    from idnrefine.io.atomic import atomic_path

    state = {
        "format": "idnrefine-mvs",
        "version": 1,
        "network": dataclasses.asdict(model.config),
        "model": model.state_dict(),
        "step": step,
        "stage": stage,
        "train_config": train_config or {},
        "history": history or [],
        "optimizer": None if optimizer is None else optimizer.state_dict(),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return Path(path)


def load_checkpoint(path: str | Path, device="cpu") -> tuple[IDNMVSNet, dict]:
    """The model (eval mode) and the raw checkpoint dict; IdnError if unreadable."""
    from idnrefine.errors import IdnError

    path = Path(path)
    if not path.is_file():
        raise IdnError("weights file not found", path)
    try:
        # weights_only: a downloaded checkpoint must not run code; ours holds only dicts, lists, tensors
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError:
        raise IdnError(
            "refused: the checkpoint holds Python objects beyond tensors and plain containers "
            "(it could run code); only idnrefine checkpoints are loaded",
            path,
        ) from None
    except Exception as exc:  # torch raises many kinds for a corrupt file
        raise IdnError(f"cannot read weights ({type(exc).__name__})", path) from None
    if not isinstance(state, dict) or state.get("format") != "idnrefine-mvs":
        raise IdnError("not an idnrefine mvs checkpoint", path)
    try:
        config = NetworkConfig(**state["network"]).check()
    except TypeError as exc:
        raise IdnError(f"checkpoint's network config is not ours ({exc})", path) from None
    model = IDNMVSNet(config).to(device)
    model.load_state_dict(state["model"])
    model.eval()
    return model, state


def default_weights() -> Path | None:
    """The shipped checkpoint, or None (then the plane sweep is the default)."""
    return DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.is_file() else None


class NetworkPredictor:
    """:class:`IDNMVSNet` behind the :class:`~idnrefine.mvs.predictor.Predictor` interface."""

    name = "network"

    def __init__(self, model: IDNMVSNet, device="cpu", num_planes: int | None = None) -> None:
        self.model = model.to(device).eval()
        self.device = device
        self.num_planes = num_planes

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device="cpu", num_planes: int | None = None) -> NetworkPredictor:
        model, _ = load_checkpoint(path, device)
        return cls(model, device, num_planes)

    @torch.no_grad()
    def __call__(
        self,
        image: Tensor,
        sources: Tensor,
        K: Tensor,
        K_src: Tensor,
        src_from_tgt: Tensor,
        depth_min: float,
        depth_max: float,
    ) -> Prediction:
        dev = self.device
        out = self.model(
            image.to(dev),
            sources.to(dev),
            K.to(dev),
            K_src.to(dev),
            src_from_tgt.to(dev),
            depth_min,
            depth_max,
            self.num_planes,
        )
        return Prediction(out.depth, out.normal, out.confidence, out.confidence_normal)
