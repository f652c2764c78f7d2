"""Benchmarks of the detector: the representation's forward + backward and a whole
training step (forward + backward + AdamW), at the synthetic and the KITTI config,
B = 1, with every fused op on ``ops_backend`` "auto" (the C++ kernels) or "torch"
(the pure-PyTorch references).

Inputs are random images with a KITTI-like camera, LiDAR-like points and a few
ground-truth boxes (no files). Columns: time of ``auto`` and ``torch`` and their
ratio (the KITTI config: one timed call each, about a minute on 2 cores); peak extra
memory (measured in a fresh process); the share of the ``auto`` step spent in the fused
ops (``volume_render``, ``frustum_to_voxel``, ``sample_frustum``, from the profiler);
and how the training step splits over its stages, each stage timed forward + backward
on its own (inputs detached), in the order data flows. Also: the neck's kept-pixel path
against the authors' full-resolution one, and the voxel-sampling layout of the whole
representation step (NCDHW vs channels-last-3d frustum features).
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

from mononerd.benchmarks import Row, peak_in_subprocess, timeit
from mononerd.data.kitti_format import KITTI_IMAGE_SHAPE, KITTI_P2
from mononerd.geometry import Camera

CONFIGS = ("synthetic", "kitti")
FUSED = ("mononerd::volume_render", "mononerd::frustum_sampling")


def _config(name: str, backend: str, quick: bool, recompute: Sequence[str] = ()):
    from mononerd.config import load_config

    over: dict[str, Any] = {"model.ops_backend": backend, "model.frustum.jitter": False,
                            "model.recompute": list(recompute)}
    if quick:
        over.update({"model.frustum.num_planes": 8, "model.voxel.voxel_size": 1.0})
    return load_config(name, **over)


def _input_size(cfg) -> tuple[int, int]:
    if cfg.name == "kitti" or cfg.data.crop_height == 320:
        return 320, 1248
    return 96, 320


def make_batch(cfg, seed: int = 0) -> dict[str, Any]:
    """A synthetic batch of one frame at the config's input size."""
    g = torch.Generator().manual_seed(seed)
    H, W = _input_size(cfg)
    sx = W / KITTI_IMAGE_SHAPE[1]  # KITTI's camera scaled to the width, centred
    f = float(KITTI_P2[0, 0]) * sx
    P2 = torch.tensor([[[f, 0, W / 2, float(KITTI_P2[0, 3]) * sx],
                        [0, f, H * 0.55, float(KITTI_P2[1, 3])],
                        [0, 0, 1, float(KITTI_P2[2, 3])]]])
    n = 20000
    z = 2.0 + 40.0 * torch.rand(1, n, generator=g)
    u, v = (W - 1) * torch.rand(1, n, generator=g), (H - 1) * torch.rand(1, n, generator=g)
    pts = torch.stack([(u - W / 2) * z / f, (v - H * 0.55) * z / f, z,
                       torch.zeros_like(z)], dim=-1)
    depth = torch.zeros(1, H, W)
    depth[:, ::7, ::5] = 2.0 + 40.0 * torch.rand(1, len(range(0, H, 7)), len(range(0, W, 5)),
                                                 generator=g)
    boxes = torch.tensor([[[12.0, 1.5, -0.9, 3.9, 1.6, 1.5, 0.1], [20.0, -3.0, -0.9, 4.2, 1.7,
                                                                   1.6, 1.5]]])
    return {"image": torch.randn(1, 3, H, W, generator=g),
            "image_raw": torch.rand(1, 3, H, W, generator=g), "depth": depth,
            "camera": Camera(P2, input_shape=torch.tensor([[H, W]])),
            "points_rect": pts, "points_mask": torch.ones(1, n, dtype=torch.bool),
            "gt_boxes_lidar": boxes,
            "gt_classes": torch.ones(1, 2, dtype=torch.int64)}


def _model(name: str, backend: str, quick: bool, seed: int = 0,
           recompute: Sequence[str] = ()):
    from mononerd.models import MonoNeRD

    torch.manual_seed(seed)
    cfg = _config(name, backend, quick, recompute)
    return MonoNeRD(cfg).train(), make_batch(cfg)


def representation_call(name: str, backend: str, quick: bool, recompute: Sequence[str] = ()):
    """Zero-argument callable: the representation's forward + backward (rendering losses
    + a random upstream gradient on the voxel volume); ``recompute``: ``model.recompute``."""
    model, batch = _model(name, backend, quick, recompute=recompute)
    rep = model.representation

    def call():
        out = rep(batch)
        vol = out["volume"]
        loss = sum(out["losses"].values()) + (vol * torch.ones_like(vol)).mean()
        loss.backward()

    return call


def step_call(name: str, backend: str, quick: bool):
    """Zero-argument callable: one training step (forward, backward, AdamW)."""
    model, batch = _model(name, backend, quick)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def call():
        opt.zero_grad(set_to_none=True)
        model(batch)["loss"].backward()
        opt.step()

    return call


def fused_share(call) -> float:
    """Share (%) of the call's CPU time spent in the fused custom ops (forward + backward)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        call()
    total = fused = 0.0
    for ev in prof.key_averages():
        total += ev.self_cpu_time_total
        if ev.key.startswith(FUSED) or "mononerd_volume_render" in ev.key \
                or "mononerd_frustum_sampling" in ev.key:
            fused += ev.self_cpu_time_total
    return 100.0 * fused / max(total, 1e-9)


def stage_times(name: str, backend: str, quick: bool) -> dict[str, float]:
    """Forward + backward seconds of each stage on its own (its input detached)."""
    from mononerd.models.frustum import pixel_extent
    from mononerd.models.rendering import render_own_view
    from mononerd.ops import sdf_to_density

    model, batch = _model(name, backend, quick)
    rep = model.representation

    def leaf(x):
        return x.detach().requires_grad_(True)

    def run(fn, *args):
        def call():
            out = fn(*args)
            outs = out if isinstance(out, tuple) else (out,)
            torch.autograd.backward([o for o in outs], [torch.ones_like(o) for o in outs])
        return timeit(call, repeat=1 if name == "kitti" else 3), fn(*args)

    times: dict[str, float] = {}
    times["backbone"], feat = run(rep.backbone, batch["image"])
    t, s, dr = rep.planes(1, "cpu")
    def fields(x):
        sdf, features = rep.sdf_field(rep.frustum(x, s))
        return sdf, features, rep.rgb_field(features)

    times["frustum + 3D convs (f1, f2)"], (sdf, features, colour) = run(fields, leaf(feat))
    sdf, features, colour = leaf(sdf), leaf(features), leaf(colour)
    times["rendering"], _ = run(lambda c, d: render_own_view(c, d, rep.beta(), t,
                                                             batch["camera"], 4, 1.0, backend),
                                colour, sdf)
    h, w = sdf.shape[-2:]
    size = pixel_extent(h, w, 4)
    times["voxel sampling"], vol = run(
        lambda f, d: rep.voxels.sample(f, sdf_to_density(d, rep.beta())[:, None],
                                       batch["camera"].P2, size, dr, backend), features, sdf)
    times["voxel 3D conv + pool"], pooled = run(lambda v: rep.voxels.pool(rep.voxels.convs(v)),
                                                leaf(vol))
    times["BEV"], bev = run(model.bev, leaf(pooled))
    bev = leaf(bev)
    times["head + detection loss"], _ = run(
        lambda x: model.head.loss(model.head(x), batch["gt_boxes_lidar"], batch["gt_classes"])[0],
        bev)
    return times


def neck_call(path: str, quick: bool):
    """Zero-argument callable: the neck's forward + backward at the KITTI input size,
    ``path`` "kept" (:meth:`Neck.forward`) or "full" (the authors' full resolution,
    :meth:`Neck.forward_full_resolution`)."""
    from mononerd.models.backbone import Neck

    torch.manual_seed(0)
    H, W = (256, 512) if quick else (320, 1248)
    neck = Neck().train()
    image = torch.randn(1, 3, H, W)
    stages = [torch.randn(1, 64, H // 2, W // 2, requires_grad=True)] + [
        torch.randn(1, 128, H // 4, W // 4, requires_grad=True) for _ in range(3)]
    fn = neck.forward if path == "kept" else neck.forward_full_resolution

    def call():
        fn(image, stages).sum().backward()

    return call


def layout_call(layout: str, quick: bool, config: str = "kitti"):
    """The ``config`` representation's forward + backward with its 3D stages (the fields'
    convs, the voxel sampling, the voxel convs) on NCDHW or channels-last-3d tensors
    (``model.channels_last``)."""
    from mononerd.models import MonoNeRD

    torch.manual_seed(0)
    cfg = _config(config, "auto", quick)
    cfg.model.channels_last = layout == "channels_last_3d"
    rep = MonoNeRD(cfg).train().representation
    batch = make_batch(cfg)

    def call():
        out = rep(batch)
        (sum(out["losses"].values()) + out["volume"].mean()).backward()

    return call


def layout_rows(quick: bool = False) -> list[Row]:
    """``model.channels_last`` at the KITTI and the synthetic (demo) sizes."""
    out = []
    for config, repeat in (("kitti", 1), ("synthetic", 7)):
        secs = {lay: timeit(layout_call(lay, quick, config), repeat=repeat,
                            warmup=0 if repeat == 1 else 2)
                for lay in ("ncdhw", "channels_last_3d")}  # fmt: skip
        out.append(Row("representation fwd+bwd", f"{config} config, B=1"
                       + (" (quick sizes)" if quick else ""), "3D stages' layout",
                       {"NCDHW": 1e3 * secs["ncdhw"],
                        "channels-last-3d": 1e3 * secs["channels_last_3d"]},
                       "ms", "model.channels_last; the whole step, not the op alone"))
    return out


def rows(quick: bool = False) -> list[Row]:
    out: list[Row] = []
    threads = torch.get_num_threads()
    case = "KITTI input 320 x 1248, B=1" + (" (quick sizes)" if quick else "")
    secs = {p: timeit(neck_call(p, quick), repeat=3) for p in ("kept", "full")}
    mem = {p: peak_in_subprocess("mononerd.benchmarks.model:neck_call", p, quick,
                                 threads=threads) for p in ("kept", "full")}
    out.append(Row("neck", case, "fwd+bwd time", {"kept pixels": 1e3 * secs["kept"],
                                                 "full resolution": 1e3 * secs["full"]}, "ms",
                   "same function; GN/ReLU/1x1 only at the kept pixels"))
    if None not in mem.values():
        out.append(Row("neck", case, "peak extra memory, fwd+bwd",
                       {"kept pixels": mem["kept"] / 1e6, "full resolution": mem["full"] / 1e6},
                       "MB", ""))
    out += layout_rows(quick)
    case = "kitti config, B=1, auto" + (" (quick sizes)" if quick else "")
    variants = {"none": (), "backbone": ("backbone",)}
    secs = {k: timeit(representation_call("kitti", "auto", quick, v), repeat=1, warmup=0)
            for k, v in variants.items()}
    extra = 100 * (secs["backbone"] / secs["none"] - 1)
    out.append(Row("representation fwd+bwd", case, "model.recompute: time",
                   {k: 1e3 * v for k, v in secs.items()}, "ms",
                   f"recomputing the backbone costs {extra:.0f}%"))
    mem = {k: peak_in_subprocess("mononerd.benchmarks.model:representation_call", "kitti",
                                 "auto", quick, list(v), threads=threads)
           for k, v in variants.items()}
    if None not in mem.values():
        out.append(Row("representation fwd+bwd", case, "model.recompute: peak extra memory",
                       {k: v / 1e6 for k, v in mem.items()}, "MB",
                       f"{100 * (1 - mem['backbone'] / mem['none']):.0f}% less with the "
                       f"backbone recomputed"))
    for name in CONFIGS:
        case = f"{name} config, B=1" + (" (quick sizes)" if quick else "")
        for what, factory in (("representation fwd+bwd", representation_call),
                              ("training step", step_call)):
            big = name == "kitti"  # one timed call (~1 min each on 2 cores)
            secs = {b: timeit(factory(name, b, quick), repeat=1 if big else 3,
                              warmup=0 if big else 1) for b in ("auto", "torch")}
            out.append(Row(what, case, "time", {"auto": 1e3 * secs["auto"],
                                                "torch": 1e3 * secs["torch"],
                                                "torch/auto": secs["torch"] / secs["auto"]},
                           "ms", "ops_backend auto (C++ kernels) vs torch (references)"))
            mem = {b: peak_in_subprocess(f"mononerd.benchmarks.model:{factory.__name__}", name,
                                         b, quick, threads=threads) for b in ("auto", "torch")}
            if None not in mem.values():
                saving = 100.0 * (1.0 - mem["auto"] / mem["torch"])
                out.append(Row(what, case, "peak extra memory",
                               {"auto": mem["auto"] / 1e6, "torch": mem["torch"] / 1e6},
                               "MB", f"auto needs {saving:.0f}% less"))
            share = {"auto": fused_share(factory(name, "auto", quick))}
            out.append(Row(what, case, "share in fused ops", share, "%",
                           "volume_render + frustum_to_voxel + sample_frustum, fwd + bwd"))
        times = stage_times(name, "auto", quick)
        total = sum(times.values())
        for stage, sec in times.items():
            out.append(Row("training step split", case, stage,
                           {"auto": 1e3 * sec, "share %": 100.0 * sec / total}, "ms",
                           "each stage fwd+bwd on its own"))
    return out
