"""PointNet++ (single-scale grouping) segmentation backbone in pure torch.

One network, CPU and CUDA, no compiled extensions. It maps a world-frame point cloud
``(B, N, 3)`` in metres (no normalisation, as GarmentPile) to a feature per point
``(B, N, C)``; the paper's sizes are the default :class:`PointNet2Config`::

    SA(512 centres, r 0.2 m, 32 nbrs, 64-64-128) -> SA(128, r 0.4 m, 64, 128-128-256)
    -> global SA(256-512-1024) -> FP(256-256) -> FP(256-128) -> FP(128-128-128)

The sampling/grouping ops follow the reference CUDA ops of PointNet++ so that the behaviour
(not only the architecture) matches:

* :func:`farthest_point_sample` is deterministic given the start index (the CUDA op starts
  at index 0; so do we by default) and breaks ties by the lowest index.
* :func:`ball_query` takes the *first* ``k`` points (in cloud order) strictly inside the
  radius and pads with the first one found, like ``ball_query`` in the CUDA op.
* :func:`three_nn_interpolate` weights the 3 nearest source points by inverse squared
  distance (the PointNet++ paper's p = 2).

Feature tensors are channel-last ``(B, N, C)`` throughout so that every shared MLP layer is
one large GEMM on the last axis.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "SAConfig",
    "PointNet2Config",
    "PointNet2",
    "farthest_point_sample",
    "ball_query",
    "index_points",
    "square_distance",
    "three_nn_interpolate",
]

# Below this batch size a CPU FPS runs in numpy: its per-op overhead is a few times lower than
# torch's, and FPS is a sequential loop of tiny ops (about 5 ms instead of 10-14 ms for
# 512 of 4096 points). Larger batches amortise torch's overhead over its two threads.
_NUMPY_FPS_MAX_BATCH = 4


# --------------------------------------------------------------------------- config


def _as_int_tuple(name: str, value: Sequence[int]) -> tuple[int, ...]:
    out = tuple(int(v) for v in value)
    if not out or any(v <= 0 for v in out):
        raise ValueError(f"{name} must be a non-empty sequence of positive ints, got {value!r}")
    return out


@dataclasses.dataclass(frozen=True)
class SAConfig:
    """One local set-abstraction level: ``npoint`` FPS centres, ball of ``radius`` metres,
    ``nsample`` neighbours, shared MLP widths ``mlp``."""

    npoint: int
    radius: float
    nsample: int
    mlp: tuple[int, ...]

    def __post_init__(self) -> None:
        if self.npoint <= 0 or self.nsample <= 0:
            raise ValueError(f"SAConfig npoint and nsample must be > 0, got {self}")
        if not self.radius > 0:
            raise ValueError(f"SAConfig radius must be > 0 m, got {self.radius}")
        object.__setattr__(self, "mlp", _as_int_tuple("SAConfig.mlp", self.mlp))


@dataclasses.dataclass(frozen=True)
class PointNet2Config:
    """Sizes of the network. ``fp_mlps[0]`` is the FP layer nearest the global feature.

    ``xyz_features``: feed the absolute coordinates as the level-0 point features (as the
    reference part-segmentation net does with ``normal_channel=False``); the task depends on
    where a point is in the world (its height above the floor, its place in the fixture),
    which relative coordinates alone cannot express.
    """

    sa: tuple[SAConfig, ...] = (
        SAConfig(512, 0.2, 32, (64, 64, 128)),
        SAConfig(128, 0.4, 64, (128, 128, 256)),
    )
    global_mlp: tuple[int, ...] = (256, 512, 1024)
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 128), (128, 128, 128))
    xyz_features: bool = True
    fps_start: int = 0
    bn_eps: float = 1e-5

    def __post_init__(self) -> None:
        sa = tuple(s if isinstance(s, SAConfig) else SAConfig(**s) for s in self.sa)
        if not sa:
            raise ValueError("PointNet2Config needs at least one SA level")
        for a, b in zip(sa, sa[1:]):
            if b.npoint > a.npoint:
                raise ValueError(f"SA levels must not grow: {a.npoint} then {b.npoint} centres")
        object.__setattr__(self, "sa", sa)
        object.__setattr__(self, "global_mlp", _as_int_tuple("global_mlp", self.global_mlp))
        fp = tuple(_as_int_tuple("fp_mlps[i]", m) for m in self.fp_mlps)
        # One FP layer per level below the global one: len(sa) local levels + the global.
        if len(fp) != len(sa) + 1:
            raise ValueError(
                f"fp_mlps needs {len(sa) + 1} entries (one per SA level + global), got {len(fp)}"
            )
        object.__setattr__(self, "fp_mlps", fp)
        if self.fps_start < 0:
            raise ValueError(f"fps_start must be >= 0, got {self.fps_start}")
        if not self.bn_eps > 0:
            raise ValueError(f"bn_eps must be > 0, got {self.bn_eps}")

    @property
    def feature_dim(self) -> int:
        return self.fp_mlps[-1][-1]

    @property
    def min_points(self) -> int:
        """The fewest input points the network accepts (FPS cannot pick more than N)."""
        return self.sa[0].npoint

    @classmethod
    def tiny(cls) -> PointNet2Config:
        """A small net for tests and smoke runs (same topology, a fraction of the compute)."""
        return cls(
            sa=(SAConfig(64, 0.2, 16, (16, 16, 32)), SAConfig(16, 0.4, 16, (32, 32, 64))),
            global_mlp=(64, 128),
            fp_mlps=((64,), (64, 32), (32, 32)),
        )

    @classmethod
    def small(cls) -> PointNet2Config:
        """A net that trains in minutes on a laptop CPU: the paper's topology at half the
        centres and a quarter of the widths (about 1/10 of its compute)."""
        return cls(
            sa=(SAConfig(256, 0.2, 32, (32, 32, 64)), SAConfig(64, 0.4, 32, (64, 64, 128))),
            global_mlp=(128, 256),
            fp_mlps=((128,), (128, 64), (64, 64)),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain primitives (lists, not tuples) so it survives JSON and weights-only loads."""
        return {
            "sa": [
                {"npoint": s.npoint, "radius": s.radius, "nsample": s.nsample, "mlp": list(s.mlp)}
                for s in self.sa
            ],
            "global_mlp": list(self.global_mlp),
            "fp_mlps": [list(m) for m in self.fp_mlps],
            "xyz_features": self.xyz_features,
            "fps_start": self.fps_start,
            "bn_eps": self.bn_eps,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PointNet2Config:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown PointNet2Config fields {sorted(unknown)}")
        return cls(**dict(d))


# --------------------------------------------------------------------------- point ops


def square_distance(src: Tensor, dst: Tensor) -> Tensor:
    """Squared Euclidean distances ``(B, S, M)`` between ``src (B, S, 3)`` and ``dst (B, M, 3)``.

    |a|^2 + |b|^2 - 2 a.b as one batched GEMM of augmented 5-vectors, [-2a, 1, |a|^2] .
    [b, |b|^2, 1], so the (S, M) result is written once (no broadcast adds): 3-20x faster than
    broadcasting the differences. Its rounding error (~1e-7 m^2 for metre-scale clouds) only
    matters for points within that of a ball's radius, and can make a self-distance slightly
    negative: callers that divide by distances clamp them.
    """
    ones_s = torch.ones_like(src[..., :1])
    ones_d = torch.ones_like(dst[..., :1])
    a = torch.cat([src * -2.0, ones_s, src.square().sum(-1, keepdim=True)], -1)
    b = torch.cat([dst, dst.square().sum(-1, keepdim=True), ones_d], -1)
    return torch.bmm(a, b.transpose(1, 2))


def index_points(points: Tensor, idx: Tensor) -> Tensor:
    """Gather ``points (B, N, C)`` at ``idx (B, ...)`` -> ``(B, ..., C)``."""
    B, N, C = points.shape
    offset = torch.arange(B, device=idx.device).view(B, *([1] * (idx.dim() - 1))) * N
    flat = (idx + offset).reshape(-1)
    return points.reshape(B * N, C).index_select(0, flat).reshape(*idx.shape, C)


def _start_indices(start: int | Tensor, B: int, N: int, device: torch.device) -> Tensor:
    s = torch.as_tensor(start, dtype=torch.long, device=device).reshape(-1)
    if s.numel() == 1:
        s = s.expand(B)
    if s.shape != (B,):
        raise ValueError(f"FPS start must be an int or a (B,) tensor, got shape {tuple(s.shape)}")
    if bool(((s < 0) | (s >= N)).any()):
        raise ValueError(f"FPS start index out of range [0, {N})")
    return s.contiguous()


def _fps_numpy(xyz: np.ndarray, n: int, start: np.ndarray) -> np.ndarray:
    B, N, _ = xyz.shape
    x = np.ascontiguousarray(xyz.transpose(0, 2, 1))  # (B, 3, N): rows stream contiguously
    dist = np.full((B, N), np.inf, dtype=x.dtype)
    out = np.empty((B, n), dtype=np.int64)
    diff = np.empty_like(x)
    d = np.empty((B, N), dtype=x.dtype)
    rows = np.arange(B)
    far = start.copy()
    for i in range(n):
        out[:, i] = far
        np.subtract(x, x[rows, :, far][:, :, None], out=diff)
        np.square(diff, out=diff)
        np.sum(diff, axis=1, out=d)
        np.minimum(dist, d, out=dist)
        far = dist.argmax(axis=1)
    return out


def _fps_torch(xyz: Tensor, n: int, start: Tensor) -> Tensor:
    B, N, _ = xyz.shape
    x = xyz.transpose(1, 2).contiguous()  # (B, 3, N)
    dist = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=xyz.device)
    diff = torch.empty_like(x)
    d = torch.empty((B, N), dtype=xyz.dtype, device=xyz.device)
    far = start.view(B, 1)
    picked = [far]
    for _ in range(n - 1):
        centre = torch.gather(x, 2, far.unsqueeze(1).expand(B, 3, 1))
        torch.sub(x, centre, out=diff)
        diff.square_()
        torch.sum(diff, 1, out=d)
        torch.minimum(dist, d, out=dist)
        far = dist.argmax(-1, keepdim=True)
        picked.append(far)
    return torch.cat(picked, 1)


@torch.no_grad()
def farthest_point_sample(xyz: Tensor, n: int, start: int | Tensor = 0) -> Tensor:
    """Indices ``(B, n)`` of ``n`` farthest-point samples of ``xyz (B, N, 3)``.

    Deterministic: the first sample is ``start`` (an int or a ``(B,)`` tensor); each next one
    is the point farthest from those chosen so far, the lowest index on ties. Exact squared
    distances (not the GEMM form) so the sequence does not depend on rounding.
    """
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must be (B, N, 3), got {tuple(xyz.shape)}")
    B, N, _ = xyz.shape
    if not 0 < n <= N:
        raise ValueError(f"cannot sample {n} of {N} points")
    s = _start_indices(start, B, N, xyz.device)
    if xyz.device.type == "cpu" and B <= _NUMPY_FPS_MAX_BATCH:
        out = _fps_numpy(xyz.detach().contiguous().numpy(), n, s.numpy())
        return torch.from_numpy(out)
    return _fps_torch(xyz.detach(), n, s)


@torch.no_grad()
def ball_query(xyz: Tensor, centres: Tensor, radius: float, k: int) -> Tensor:
    """For each centre, the indices ``(B, S, k)`` of the first ``k`` points of ``xyz`` (in
    cloud order) with squared distance < radius^2, padded with the first one found.

    A centre with no point in range (impossible when centres are cloud points) gets index 0,
    as the CUDA op leaves its zero-initialised output.
    """
    B, N, _ = xyz.shape
    # Key = own index inside the ball, index + N outside, built in place in the distance
    # buffer (exact in float32 up to 2^23 points): the k smallest keys are the first k inside.
    key = square_distance(centres, xyz).ge_(radius * radius)
    key.mul_(N).add_(torch.arange(N, device=xyz.device, dtype=key.dtype))
    kk = min(k, N)
    first = key.topk(kk, dim=-1, largest=False, sorted=True).values
    first = torch.where(first >= N, first[..., :1], first)
    first = torch.where(first >= N, torch.zeros_like(first), first).long()
    if kk < k:
        first = torch.cat([first, first[..., :1].expand(B, first.shape[1], k - kk)], -1)
    return first


def three_nn_interpolate(
    xyz_dst: Tensor, xyz_src: Tensor, feats_src: Tensor, eps: float = 1e-8
) -> Tensor:
    """Interpolate ``feats_src (B, S, C)`` at ``xyz_src`` onto ``xyz_dst (B, N, 3)`` from the 3
    nearest sources, weights 1 / squared distance (fewer sources: all of them)."""
    B, N, _ = xyz_dst.shape
    S = xyz_src.shape[1]
    if S == 1:
        return feats_src.expand(B, N, feats_src.shape[-1])
    k = min(3, S)
    d2, idx = square_distance(xyz_dst, xyz_src).topk(k, dim=-1, largest=False, sorted=False)
    w = 1.0 / (d2.clamp_min(0.0) + eps)
    w = w / w.sum(-1, keepdim=True)
    return (index_points(feats_src, idx) * w.unsqueeze(-1)).sum(2)


# --------------------------------------------------------------------------- layers


class SharedMLP(nn.Module):
    """Per-point Linear -> BatchNorm -> ReLU stack on the last axis (== Conv 1x1 + BN + ReLU).

    Linear layers have no bias: the BatchNorm that follows would cancel it. In eval mode the
    BN is folded into the GEMM (one ``addmm`` per layer instead of GEMM + 2 elementwise passes,
    which over the grouped tensors cost about as much as the GEMMs themselves on a CPU).
    """

    def __init__(self, in_dim: int, widths: Sequence[int], eps: float) -> None:
        super().__init__()
        dims = [in_dim, *widths]
        self.linears = nn.ModuleList(nn.Linear(a, b, bias=False) for a, b in zip(dims, dims[1:]))
        self.norms = nn.ModuleList(nn.BatchNorm1d(b, eps=eps) for b in dims[1:])

    @property
    def out_dim(self) -> int:
        return self.linears[-1].out_features

    def affine(self, i: int) -> tuple[Tensor, Tensor | None]:
        """(weight, bias) of layer ``i``: the raw weight in training, BN folded in eval."""
        w = self.linears[i].weight
        if self.training:
            return w, None
        bn = self.norms[i]
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        return w * scale.unsqueeze(1), bn.bias - bn.running_mean * scale

    def activate(self, i: int, h: Tensor) -> Tensor:
        """Finish layer ``i`` given ``h`` = input times :meth:`affine` (plus its bias)."""
        if self.training:
            h = self.norms[i](h.reshape(-1, h.shape[-1])).reshape(h.shape)
            return F.relu(h)
        return h.relu_()

    def forward(self, x: Tensor, start: int = 0) -> Tensor:
        for i in range(start, len(self.linears)):
            w, b = self.affine(i)
            x = self.activate(i, F.linear(x, w, b))
        return x


class SetAbstraction(nn.Module):
    """FPS centres -> ball-query groups -> shared MLP on [x_j - c, f_j] -> max over the group.

    The first layer is linear in [x_j - c, f_j], so W [x_j - c; f_j] = W [x_j; f_j] - W_x c:
    it runs once per *point* and once per centre, then is gathered, instead of once per
    (centre, neighbour) pair; the same numbers for a fraction of the GEMM (SA2: 8.6 M instead
    of 137 M multiply-adds).
    """

    def __init__(self, cfg: SAConfig, in_feats: int, fps_start: int, eps: float) -> None:
        super().__init__()
        self.cfg = cfg
        self.fps_start = fps_start
        self.mlp = SharedMLP(3 + in_feats, cfg.mlp, eps)

    def forward(self, xyz: Tensor, feats: Tensor | None) -> tuple[Tensor, Tensor]:
        c = self.cfg
        B, N, _ = xyz.shape
        if N < c.npoint:
            raise ValueError(f"SA level wants {c.npoint} centres but the input has {N} points")
        centre_idx = farthest_point_sample(xyz, c.npoint, min(self.fps_start, N - 1))
        centres = index_points(xyz, centre_idx)  # (B, S, 3)
        group = ball_query(xyz, centres, c.radius, c.nsample)  # (B, S, K)
        w, b = self.mlp.affine(0)
        per_point = xyz if feats is None else torch.cat([xyz, feats], -1)
        h_point = F.linear(per_point, w)  # (B, N, C1)
        h_centre = F.linear(centres, w[:, :3], None if b is None else -b)  # (B, S, C1)
        h = index_points(h_point, group).sub_(h_centre.unsqueeze(2))  # (B, S, K, C1)
        h = self.mlp(self.mlp.activate(0, h), start=1)
        return centres, h.amax(2)


class GlobalSetAbstraction(nn.Module):
    """One group of all points: shared MLP on [x_j, f_j] (raw coordinates, as the reference
    ``group_all``) -> max over the points -> one global feature ``(B, 1, C)``."""

    def __init__(self, widths: Sequence[int], in_feats: int, eps: float) -> None:
        super().__init__()
        self.mlp = SharedMLP(3 + in_feats, widths, eps)

    def forward(self, xyz: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
        h = self.mlp(torch.cat([xyz, feats], -1))
        return xyz.mean(1, keepdim=True), h.amax(1, keepdim=True)


class FeaturePropagation(nn.Module):
    """3-NN interpolation of the coarse features onto the fine points, concatenated with the
    fine points' own features (the skip link), then a shared MLP."""

    def __init__(self, in_dim: int, widths: Sequence[int], eps: float) -> None:
        super().__init__()
        self.mlp = SharedMLP(in_dim, widths, eps)

    def forward(
        self, xyz_fine: Tensor, xyz_coarse: Tensor, feats_fine: Tensor | None, feats_coarse: Tensor
    ) -> Tensor:
        h = three_nn_interpolate(xyz_fine, xyz_coarse, feats_coarse)
        if feats_fine is not None:
            h = torch.cat([feats_fine, h], -1)
        return self.mlp(h)


# --------------------------------------------------------------------------- network


class PointNet2(nn.Module):
    """PointNet++ SSG segmentation backbone: ``(B, N, 3)`` metres -> ``(B, N, feature_dim)``.

    ``N`` must be at least ``config.min_points``; any N above that works (4096 in the paper).
    """

    def __init__(self, config: PointNet2Config | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else PointNet2Config()
        level0 = 3 if cfg.xyz_features else 0
        dims = [level0]
        sa = []
        for s in cfg.sa:
            sa.append(SetAbstraction(s, dims[-1], cfg.fps_start, cfg.bn_eps))
            dims.append(s.mlp[-1])
        self.sa = nn.ModuleList(sa)
        self.global_sa = GlobalSetAbstraction(cfg.global_mlp, dims[-1], cfg.bn_eps)
        coarse = cfg.global_mlp[-1]
        fp = []
        # fp_mlps[0] merges the global feature into the coarsest SA level, and so on down.
        for widths, skip in zip(cfg.fp_mlps, reversed(dims)):
            fp.append(FeaturePropagation(coarse + skip, widths, cfg.bn_eps))
            coarse = widths[-1]
        self.fp = nn.ModuleList(fp)

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    def forward(self, xyz: Tensor) -> Tensor:
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(xyz.shape)}")
        if xyz.shape[1] < self.config.min_points:
            raise ValueError(
                f"need at least {self.config.min_points} points, got {xyz.shape[1]}"
            )
        xyz = xyz.contiguous()
        xyzs = [xyz]
        feats: list[Tensor | None] = [xyz if self.config.xyz_features else None]
        for sa in self.sa:
            c, f = sa(xyzs[-1], feats[-1])
            xyzs.append(c)
            feats.append(f)
        g_xyz, g = self.global_sa(xyzs[-1], feats[-1])
        coarse_xyz, coarse = g_xyz, g
        for fp, fine_xyz, fine in zip(self.fp, reversed(xyzs), reversed(feats)):
            coarse = fp(fine_xyz, coarse_xyz, fine, coarse)
            coarse_xyz = fine_xyz
        return coarse
