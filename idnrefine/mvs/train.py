"""Training of :class:`~idnrefine.mvs.network.IDNMVSNet` (``idnrefine train CONFIG``).

Stage 1 trains the network alone::

    L1 = w_d SmoothL1(d) + w_n SmoothL1(n) + w_c (BCE(c_d, c_d_gt) + BCE(c_n, c_n_gt))

with ``c_gt = max(0, 1 - γ e)``, ``γ = 5``, ``e`` the relative depth error and the angular normal error
(radians). Stage 2 puts the differentiable solver in the loop (5 iterations, fed the ground-truth
confidences as in the paper's training) and adds the loss on the solved geometry::

    L2 = λ L1 + (1 - λ) (w_d' SmoothL1(d_solved) + w_n' SmoothL1(n_solved))

with the paper's λ = 0.7, w_d = 1, w_n = 3, w_c = 0.2, w_d' = 1, w_n' = 3. Depth losses are taken on
depth divided by the sample's median ground truth so that scenes of any scale weigh alike. Ground-truth
normals are fitted to the ground-truth depth (:func:`geometry.normals_from_depth`, support > 0.9).

Data: synthetic textured-plane rooms from :mod:`idnrefine.demo` (exact depth and normals) and, when
given, a posed folder with sensor depth (hololens-000) of which the LAST QUARTER is held back and never
sampled. Checkpoints (``last.pt``, ``stage1.pt``, ``final.pt``) carry the network and training configs;
a rerun resumes from ``last.pt``. ``history.json`` and ``loss.png`` record the losses.

Config (JSON or YAML), every key optional::

    {"output": "runs/mvs", "network": "small" | "full" | {NetworkConfig fields},
     "data": {"synthetic": true, "posed": "../shared/data/hololens-000", "size": [256, 176],
              "num_sources": 2, "synthetic_size": [256, 192]},
     "stage1_steps": 300, "stage2_steps": 50, "batch_size": 2, "lr": 1e-3, "device": "cpu",
     "seed": 0, "checkpoint_every": 25, "max_minutes": 20, "solver_iterations": 5,
     "weights": {"lambda": 0.7, "w_d": 1, "w_n": 3, "w_c": 0.2, "w_d2": 1, "w_n2": 3, "gamma": 5}}
"""

from __future__ import annotations

import dataclasses
import errno
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from idnrefine import geometry
from idnrefine.errors import IdnError
from idnrefine.mvs.network import IDNMVSNet, NetworkConfig, load_checkpoint, save_checkpoint
from idnrefine.options import LossWeights, TrainData, TrainOptions
from idnrefine.records import View
from idnrefine.tensors import resolve_device

Tensor = torch.Tensor
Progress = Callable[[str, int, int], None]


def options_from_mapping(raw: dict) -> TrainOptions:
    """:class:`~idnrefine.options.TrainOptions` from a config mapping (nested ``data``, ``weights``).

    The loss weight the paper calls lambda is spelled ``lambda`` in a config file.
    """
    names = {f.name for f in dataclasses.fields(TrainOptions)}
    unknown = set(raw) - names
    if unknown:
        raise IdnError(f"unknown config keys: {', '.join(sorted(unknown))}")
    kw = dict(raw)
    try:
        if isinstance(kw.get("data"), dict):
            data = dict(kw["data"])
            for key in ("size", "synthetic_size"):
                if key in data:
                    data[key] = tuple(data[key])
            kw["data"] = TrainData(**data)
        if isinstance(kw.get("weights"), dict):
            w = dict(kw["weights"])
            if "lambda" in w:
                w["lambda_"] = w.pop("lambda")
            kw["weights"] = LossWeights(**w)
        return TrainOptions(**kw).check()
    except TypeError as exc:  # an unknown nested key
        raise IdnError(f"bad config: {exc}".splitlines()[0]) from None


def options_mapping(options: TrainOptions) -> dict:
    """The config mapping of ``options`` (JSON-ready; the inverse of :func:`options_from_mapping`)."""
    d = dataclasses.asdict(options)
    d["weights"]["lambda"] = d["weights"].pop("lambda_")
    return json.loads(json.dumps(d))


def load_config(path: str | Path | dict | TrainOptions) -> TrainOptions:
    """The training options of a JSON/YAML config (or mapping); IdnError for unreadable or unknown keys."""
    if isinstance(path, TrainOptions):
        return path.check()
    if isinstance(path, dict):
        raw = path
    else:
        path = Path(path)
        if not path.is_file():
            raise IdnError("training config not found", path)
        text = path.read_text()
        try:
            if path.suffix in (".yaml", ".yml"):
                import yaml

                raw = yaml.safe_load(text) or {}
            else:
                raw = json.loads(text)
        except Exception as exc:
            raise IdnError(f"cannot parse config: {exc}".splitlines()[0], path) from None
    if not isinstance(raw, dict):
        raise IdnError("config must be a mapping", None if isinstance(path, dict) else path)
    return options_from_mapping(raw)


def network_config(spec) -> NetworkConfig:
    if spec in (None, "small"):
        return NetworkConfig.small()
    if spec == "full":
        return NetworkConfig.full()
    if isinstance(spec, dict):
        try:
            return NetworkConfig(**spec).check()
        except TypeError as exc:
            raise IdnError(f"network: {exc}") from None
    raise IdnError(f"network must be 'small', 'full' or a mapping, got {spec!r}")


# ----------------------------------------------------------------------------------------- data


@dataclasses.dataclass
class Sample:
    """One training example (numpy). image ``(H,W,3)``, sources ``(S,H,W,3)``, K ``(3,3)``,
    K_src ``(S,3,3)``, src_from_tgt ``(S,4,4)``, gt_depth ``(H,W)``, depth range."""

    image: np.ndarray
    sources: np.ndarray
    K: np.ndarray
    K_src: np.ndarray
    src_from_tgt: np.ndarray
    gt_depth: np.ndarray
    depth_min: float
    depth_max: float


def _resize(view: View, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    w, h = size
    sx, sy = w / view.width, h / view.height
    img = cv2.resize(view.image, (w, h), interpolation=cv2.INTER_AREA)
    gt = None if view.gt_depth is None else cv2.resize(view.gt_depth, (w, h), interpolation=cv2.INTER_NEAREST)
    return img, geometry.scale_intrinsics(view.K, sx, sy), gt


def make_sample(target: View, sources: list[View], size: tuple[int, int], rng: np.random.Generator) -> Sample | None:
    """A sample at ``size = (W, H)``; the depth range is the ground truth's, jittered like the
    triangulated ranges of inference (None where the target has too little ground truth)."""
    img, K, gt = _resize(target, size)
    g = gt[gt > 0] if gt is not None else np.zeros(0)
    if gt is None or g.size < 100:
        return None
    lo, hi = np.percentile(g, [2, 98])
    lo, hi = lo / rng.uniform(1.3, 2.5), hi * rng.uniform(1.1, 2.0)
    srcs, Ks, Ts = [], [], []
    for s in sources:
        si, sk, _ = _resize(s, size)
        srcs.append(si)
        Ks.append(sk)
        Ts.append(s.cam_from_world @ np.linalg.inv(target.cam_from_world))
    return Sample(img, np.stack(srcs), K, np.stack(Ks), np.stack(Ts), gt.astype(np.float32), float(lo), float(hi))


def synthetic_samples(size: tuple[int, int], num_sources: int, rng: np.random.Generator) -> Iterator[Sample]:
    """Endless samples from random demo rooms (exact ground truth)."""
    from idnrefine.demo.scene import make_demo_scene

    while True:
        demo = make_demo_scene(
            int(rng.integers(1 << 30)), num_views=num_sources + 1, width=size[0], height=size[1], num_points=10
        )
        views = demo.scene.views
        t = int(rng.integers(len(views)))
        others = [v for i, v in enumerate(views) if i != t]
        order = np.argsort([np.linalg.norm(v.center - views[t].center) for v in others])
        s = make_sample(views[t], [others[i] for i in order[:num_sources]], size, rng)
        if s is not None:
            yield s


def posed_train_views(folder: str | Path) -> list[View]:
    """The training part of a posed folder: every view but the LAST QUARTER (held back)."""
    from idnrefine.io.posed import read_posed

    scene = read_posed(folder)
    n = len(scene.views)
    return scene.views[: n - n // 4]


def posed_samples(
    views: list[View], size: tuple[int, int], num_sources: int, rng: np.random.Generator
) -> Iterator[Sample]:
    """Endless samples from training views with sensor depth; sources by the mvs selector."""
    from idnrefine.mvs.views import select_sources

    cache: dict[str, list[str]] = {}
    by = {v.name: v for v in views}
    while True:
        t = views[int(rng.integers(len(views)))]
        g = t.gt_depth[t.gt_depth > 0] if t.gt_depth is not None else np.zeros(0)
        if g.size < 100:
            continue
        if t.name not in cache:
            cache[t.name] = select_sources(t, views, tuple(np.percentile(g, [2, 50, 98])), num=num_sources)
        if len(cache[t.name]) < num_sources:
            continue
        s = make_sample(t, [by[n] for n in cache[t.name]], size, rng)
        if s is not None:
            yield s


def collate(samples: list[Sample], device) -> dict:
    """Batch samples into tensors. All samples in a batch share the first sample's depth range."""
    t = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32, device=device)  # noqa: E731
    return {
        "image": t([s.image for s in samples]).permute(0, 3, 1, 2),
        "sources": t([s.sources for s in samples]).permute(0, 1, 4, 2, 3),
        "K": t([s.K for s in samples]),
        "K_src": t([s.K_src for s in samples]),
        "src_from_tgt": t([s.src_from_tgt for s in samples]),
        "gt_depth": t([s.gt_depth for s in samples])[:, None],
        "depth_min": min(s.depth_min for s in samples),
        "depth_max": max(s.depth_max for s in samples),
    }


# ----------------------------------------------------------------------------------------- losses


def gt_normals(gt_depth: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Ground-truth normals fitted to ground-truth depth and the mask where the fit is reliable."""
    n, support = geometry.normals_from_depth(gt_depth, K, offsets=(1, 2))
    return n, (support > 0.9) & geometry.valid_depth(gt_depth)


def _masked_mean(x: Tensor, m: Tensor) -> Tensor:
    m = m.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def depth_normal_losses(
    depth: Tensor, normal: Tensor, gt: Tensor, gt_n: Tensor, n_mask: Tensor
) -> tuple[Tensor, Tensor]:
    """Smooth-L1 on depth / median(gt) and on the normal vector, over valid ground truth."""
    valid = geometry.valid_depth(gt)
    scale = torch.stack([g[m].median() if m.any() else g.new_tensor(1.0) for g, m in zip(gt, valid)]).view(-1, 1, 1, 1)
    ld = _masked_mean(F.smooth_l1_loss(depth / scale, gt / scale, reduction="none", beta=0.05), valid)
    ln = _masked_mean(F.smooth_l1_loss(normal, gt_n, reduction="none", beta=0.05).sum(1, keepdim=True), n_mask)
    return ld, ln


def gt_confidence(
    depth: Tensor, normal: Tensor, gt: Tensor, gt_n: Tensor, n_mask: Tensor, gamma: float
) -> tuple[Tensor, Tensor]:
    """``c_gt = max(0, 1 - γ e)``: relative depth error, angular normal error in radians; 0 without gt."""
    valid = geometry.valid_depth(gt)
    e_d = (depth - gt).abs() / torch.where(valid, gt, torch.ones_like(gt))
    c_d = torch.where(valid, (1 - gamma * e_d).clamp_min(0), torch.zeros_like(e_d))
    cos = (normal * gt_n).sum(1, keepdim=True).clamp(-1 + 1e-6, 1 - 1e-6)
    c_n = torch.where(n_mask, (1 - gamma * torch.acos(cos)).clamp_min(0), torch.zeros_like(cos))
    return c_d.detach(), c_n.detach()


def training_loss(
    model: IDNMVSNet,
    batch: dict,
    weights: LossWeights,
    *,
    stage: int = 1,
    solver_iterations: int = TrainOptions.solver_iterations,
) -> tuple[Tensor, dict[str, float]]:
    """The stage-1 or stage-2 loss of one batch and its parts (floats, for the history)."""
    out = model(
        batch["image"],
        batch["sources"],
        batch["K"],
        batch["K_src"],
        batch["src_from_tgt"],
        batch["depth_min"],
        batch["depth_max"],
    )
    gt = batch["gt_depth"]
    gt_n, n_mask = gt_normals(gt, batch["K"])
    ld, ln = depth_normal_losses(out.depth, out.normal, gt, gt_n, n_mask)
    c_d, c_n = gt_confidence(out.depth, out.normal, gt, gt_n, n_mask, weights.gamma)
    valid = geometry.valid_depth(gt)
    lcd = _masked_mean(F.binary_cross_entropy(out.confidence.clamp(1e-6, 1 - 1e-6), c_d, reduction="none"), valid)
    lcn = _masked_mean(
        F.binary_cross_entropy(out.confidence_normal.clamp(1e-6, 1 - 1e-6), c_n, reduction="none"), n_mask
    )
    l1 = weights.w_d * ld + weights.w_n * ln + weights.w_c * (lcd + lcn)
    parts = {"depth": ld.item(), "normal": ln.item(), "conf_depth": lcd.item(), "conf_normal": lcn.item()}
    if stage == 1:
        parts["loss"] = l1.item()
        return l1, parts
    from idnrefine.solver import solve_torch

    r = solve_torch(out.depth, out.normal, batch["image"], batch["K"], c_d, c_n, iterations=solver_iterations)
    ld2, ln2 = depth_normal_losses(r.depth, r.normal, gt, gt_n, n_mask)
    lam = weights.lambda_
    loss = lam * l1 + (1 - lam) * (weights.w_d2 * ld2 + weights.w_n2 * ln2)
    parts.update({"depth_solved": ld2.item(), "normal_solved": ln2.item(), "loss": loss.item()})
    return loss, parts


# ----------------------------------------------------------------------------------------- loop


def plot_history(history: list[dict], path: Path) -> None:
    """Loss curves as a PNG (matplotlib if installed, else cv2 drawing); atomic."""
    from idnrefine.io.atomic import atomic_path

    if not history:
        return
    steps = np.array([h["step"] for h in history])
    keys = [k for k in ("loss", "depth", "normal", "depth_solved", "normal_solved") if k in history[-1]]
    with atomic_path(path) as tmp:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(figsize=(7, 4))
            win = max(1, min(20, len(history) // 5))
            for k in keys:
                v = np.array([h.get(k, np.nan) for h in history], dtype=np.float64)
                (line,) = ax.plot(steps, v, alpha=0.25)
                # batches alternate between data sources: the running mean shows the trend
                sm = np.convolve(np.nan_to_num(v), np.ones(win) / win, mode="valid")
                ax.plot(steps[win - 1 :], sm, color=line.get_color(), label=f"{k} (mean of {win})")
            ax.set_yscale("log")
            ax.set_xlabel("step")
            ax.legend()
            fig.tight_layout()
            fig.savefig(tmp, format="png")
            plt.close(fig)
        except ImportError:
            img = np.full((300, 600, 3), 255, np.uint8)
            vals = np.array([h["loss"] for h in history])
            lo, hi = np.log(vals.min() + 1e-9), np.log(vals.max() + 1e-9)
            xs = (np.arange(len(vals)) / max(len(vals) - 1, 1) * 580 + 10).astype(int)
            ys = (290 - (np.log(vals + 1e-9) - lo) / max(hi - lo, 1e-9) * 280).astype(int)
            cv2.polylines(img, [np.stack([xs, ys], 1)], False, (200, 0, 0), 1)
            if not cv2.imwrite(str(tmp), img):  # False on a full disk: no truncated plot renamed into place
                raise OSError(errno.EIO, "could not write the loss plot", str(path)) from None


def _batches(cfg: TrainOptions, rng: np.random.Generator) -> Iterator[list[Sample]]:
    data = cfg.data
    size = data.size
    streams = []
    if data.synthetic:
        streams.append(synthetic_samples(data.synthetic_size, data.num_sources, rng))
    if data.posed:
        streams.append(posed_samples(posed_train_views(data.posed), size, data.num_sources, rng))
    if not streams:
        raise IdnError("config selects no training data (data.synthetic false and no data.posed)")
    i = 0
    while True:
        # a batch comes from one stream so its images share a size
        stream = streams[i % len(streams)]
        i += 1
        yield [next(stream) for _ in range(cfg.batch_size)]


def train(
    config: str | Path | dict | TrainOptions,
    *,
    progress: Progress | None = None,
    log: Callable[[dict], None] | None = None,
) -> dict:
    """Train (or resume) as the config says; returns ``{"checkpoint", "steps", "history"}``.

    Args:
        config: path to a JSON/YAML config, the mapping itself, or :class:`~idnrefine.options.TrainOptions`.
        progress: ``(stage, step, total)`` callback.
        log: called with each history record (step, stage, losses, seconds).
    """
    cfg = load_config(config)
    cfg_map = options_mapping(cfg)
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = IDNMVSNet(network_config(cfg.network)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, history = 0, []
    last = out / "last.pt"
    if last.is_file():
        model, state = load_checkpoint(last, device)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        if state.get("optimizer"):
            opt.load_state_dict(state["optimizer"])
        step, history = int(state["step"]), list(state.get("history", []))
        rng = np.random.default_rng(cfg.seed + step)
    total = cfg.stage1_steps + cfg.stage2_steps
    deadline = time.time() + 60.0 * float(cfg.max_minutes)
    batches = _batches(cfg, rng)
    model.train()
    t0 = time.time()
    while step < total and time.time() < deadline:
        stage = 1 if step < cfg.stage1_steps else 2
        batch = collate(next(batches), device)
        loss, parts = training_loss(model, batch, cfg.weights, stage=stage, solver_iterations=cfg.solver_iterations)
        opt.zero_grad()
        if torch.isfinite(loss):
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
        step += 1
        rec = {"step": step, "stage": stage, "seconds": time.time() - t0, **parts}
        history.append(rec)
        if log:
            log(rec)
        if progress:
            progress(f"train stage {stage}", step, total)
        if step % cfg.checkpoint_every == 0 or step == total or step == cfg.stage1_steps:
            save_checkpoint(last, model, optimizer=opt, step=step, stage=stage, train_config=cfg_map, history=history)
            if step == cfg.stage1_steps:
                save_checkpoint(out / "stage1.pt", model, step=step, stage=1, train_config=cfg_map, history=history)
            plot_history(history, out / "loss.png")
    save_checkpoint(
        last,
        model,
        optimizer=opt,
        step=step,
        train_config=cfg_map,
        history=history,
        stage=1 if step <= cfg.stage1_steps else 2,
    )
    final = save_checkpoint(
        out / "final.pt",
        model,
        step=step,
        train_config=cfg_map,
        history=history,
        stage=1 if step <= cfg.stage1_steps else 2,
    )
    from idnrefine.io.atomic import write_text_atomic

    write_text_atomic(out / "history.json", json.dumps(history))
    plot_history(history, out / "loss.png")
    return {"checkpoint": str(final), "steps": step, "history": history, "stopped_early": step < total}
