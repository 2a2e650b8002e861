"""The intersection detector network (torch): a tiny anchor-free, CenterNet-style model.

Backbone: a stride-2 stem and depthwise-separable stages down to stride 32 (the stride-16
and -32 stages give a receptive field of a few bar spacings, enough to see a crossing's
four arms); neck: the stride-32 and -16 features upsampled and merged into the stride-8
features, with the stride-4 features folded in by space-to-depth (centre offsets need
detail finer than a cell); head at stride 8: one heat-map channel (crossing centre), two
centre offsets (in cells) and one log box side. About 0.55 GMAC at 640x640.

`ExportWrapper` puts the decode inside the graph so the ONNX output is exactly the
ultralytics YOLO layout, 1 x (4 + nc) x N with nc = 1 and N = (640/8)^2 = 6400: rows cx, cy,
w, h in input pixels, then the sigmoid score. A 3x3 max-pool keeps only local maxima of the
score map (CenterNet's peak extraction), so neighbouring cells of one crossing do not
survive as extra boxes; `OnnxDetector`'s NMS then has nothing left to merge.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from cell.train.data import RAY_CENTRE_PX, RAY_FOCAL_PX, ray_grid

STRIDE = 8
#: Offset activation range: the centre cell's offset is in [0, 1), its 8 neighbours' in
#: [-1, 2); sigmoid * 3 - 1 covers both.
OFFSET_SCALE, OFFSET_SHIFT = 3.0, -1.0


def _conv_bn(
    cin: int,
    cout: int,
    k: int = 3,
    stride: int = 1,
    groups: int = 1,
    dilation: int = 1,
    act: bool = True,
) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(
            cin,
            cout,
            k,
            stride,
            padding=dilation * (k // 2),
            dilation=dilation,
            groups=groups,
            bias=False,
        ),
        nn.BatchNorm2d(cout),
    ]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class DWBlock(nn.Module):
    """Depthwise 3x3 then pointwise 1x1; residual when the shape is kept."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.dw = _conv_bn(cin, cin, 3, stride, groups=cin, dilation=dilation)
        self.pw = _conv_bn(cin, cout, 1, act=False)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.pw(self.dw(x))
        return F.relu(y + x if self.residual else y)


class IntersectionNet(nn.Module):
    """Input 1x3xHxW RGB in [0, 1]; output Bx4x(H/8)x(W/8): heat logit, 2 offset logits,
    log side (cells)."""

    def __init__(self, width: int = 1, stride4_lateral: bool = True) -> None:
        super().__init__()
        c1, c2, c3, c4, c5, cn = (
            16 * width,
            32 * width,
            48 * width,
            96 * width,
            128 * width,
            64 * width,
        )
        self.stem = _conv_bn(3, c1, 3, 2)  # /2
        self.s4 = DWBlock(c1, c2, 2)  # /4: one block, the high-resolution stages dominate the cost
        self.s8 = nn.Sequential(DWBlock(c2, c3, 2), DWBlock(c3, c3), DWBlock(c3, c3))  # /8
        self.s16 = nn.Sequential(DWBlock(c3, c4, 2), DWBlock(c4, c4), DWBlock(c4, c4, dilation=2))
        self.s32 = nn.Sequential(DWBlock(c4, c5, 2), DWBlock(c5, c5))
        self.lat32 = _conv_bn(c5, cn, 1)
        self.lat16 = _conv_bn(c4, cn, 1)
        self.lat8 = _conv_bn(c3, cn, 1)
        # Stride-4 detail folded into the stride-8 grid (space-to-depth, no information
        # lost): the centre offset must be good to ~1 px at 640 while bars are 3-6 px wide.
        self.lat4 = (
            nn.Sequential(nn.PixelUnshuffle(2), _conv_bn(4 * c2, cn, 1))
            if stride4_lateral
            else None
        )
        self.fuse16 = DWBlock(cn, cn)
        self.fuse8 = nn.Sequential(DWBlock(cn, cn), DWBlock(cn, cn))
        # Viewing-ray slopes of each cell (2 channels): the parallax between the 3-D crossing
        # and the bars' image crossing depends on them (cell.train.data.RAY_FOCAL_PX).
        self.ray_proj = nn.Conv2d(2, cn, 1)
        self.head = nn.Sequential(_conv_bn(cn + 2, cn, 3), nn.Conv2d(cn, 4, 1))
        # Focal-loss prior: start at a 1 % crossing probability everywhere.
        head_out = self.head[-1]
        if not isinstance(head_out, nn.Conv2d) or head_out.bias is None:
            raise TypeError("the head must end in a biased Conv2d (the focal-loss prior)")
        nn.init.constant_(head_out.bias, 0.0)
        with torch.no_grad():
            head_out.bias[0] = -math.log((1 - 0.01) / 0.01)

    def forward(self, x: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        f4 = self.s4(self.stem(x))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        f32 = self.s32(f16)
        p16 = self.fuse16(
            self.lat16(f16) + F.interpolate(self.lat32(f32), scale_factor=2.0, mode="nearest")
        )
        p8 = self.lat8(f8) + F.interpolate(p16, scale_factor=2.0, mode="nearest")
        if self.lat4 is not None:
            p8 = p8 + self.lat4(f4)
        p8 = self.fuse8(p8 + self.ray_proj(rays))
        out: torch.Tensor = self.head(torch.cat([p8, rays], dim=1))
        return out


def decode_offsets(raw: torch.Tensor) -> torch.Tensor:
    return torch.sigmoid(raw) * OFFSET_SCALE + OFFSET_SHIFT


class ExportWrapper(nn.Module):
    """The network plus the in-graph decode to the YOLO layout 1 x 5 x N (see module doc)."""

    def __init__(self, net: IntersectionNet, input_px: int = 640, refine: bool = True) -> None:
        super().__init__()
        self.net = net
        self.refine = refine
        g = input_px // STRIDE
        gy, gx = torch.meshgrid(
            torch.arange(g, dtype=torch.float32),
            torch.arange(g, dtype=torch.float32),
            indexing="ij",
        )
        self.register_buffer("gx", gx[None, None].contiguous())
        self.register_buffer("gy", gy[None, None].contiguous())
        rays = ray_grid(input_px, STRIDE, (RAY_CENTRE_PX, RAY_CENTRE_PX), RAY_FOCAL_PX)
        self.register_buffer("rays", torch.from_numpy(rays)[None])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b = images.shape[0]
        out = self.net(images, self.rays.expand(b, -1, -1, -1))
        prob = torch.sigmoid(out[:, 0:1])
        peak = F.max_pool2d(prob, 3, 1, 1)
        score = prob * (prob >= peak).to(prob.dtype)
        off = decode_offsets(out[:, 1:3])
        cx = (self.gx + off[:, 0:1]) * STRIDE
        cy = (self.gy + off[:, 1:2]) * STRIDE
        if self.refine:
            # Every cell of a crossing's 3x3 neighbourhood was trained to predict its centre:
            # their score-weighted mean is steadier than the peak cell's guess alone.
            # Crossings are >= 4 cells apart, so windows never mix two of them.
            den = F.avg_pool2d(prob, 3, 1, 1)
            cx = F.avg_pool2d(prob * cx, 3, 1, 1) / den
            cy = F.avg_pool2d(prob * cy, 3, 1, 1) / den
        side = torch.exp(out[:, 3:4].clamp(-3.0, 5.0)) * STRIDE
        return torch.cat([cx, cy, side, side, score], dim=1).reshape(b, 5, -1)


def detection_loss(
    out: torch.Tensor,
    heat: torch.Tensor,
    heat_weight: torch.Tensor,
    offset: torch.Tensor,
    log_size: torch.Tensor,
    reg_weight: torch.Tensor,
    size_weight: float = 0.2,
    offset_weight: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """CenterNet focal loss on the heat map (don't-care cells weighted 0), L1 on the centre
    offsets and log side at the crossing cells and their neighbours."""
    logit = out[:, 0]
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = (heat >= 1.0).to(p.dtype)
    n_pos = pos.sum().clamp(min=1.0)
    pos_loss = -torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = -torch.log(1 - p) * p**2 * (1 - heat) ** 4 * (1 - pos)
    focal = ((pos_loss + neg_loss) * heat_weight).sum() / n_pos
    n_reg = reg_weight.sum().clamp(min=1.0)
    off = decode_offsets(out[:, 1:3])
    off_l1 = ((off - offset).abs().sum(dim=1) * reg_weight).sum() / n_reg
    size_l1 = ((out[:, 3] - log_size).abs() * reg_weight).sum() / n_reg
    total = focal + offset_weight * off_l1 + size_weight * size_l1
    return total, {
        "focal": float(focal.detach()),
        "offset": float(off_l1.detach()),
        "size": float(size_l1.detach()),
    }


def count_macs(net: nn.Module, input_px: int = 640) -> int:
    """Multiply-accumulates of the convolutions for one input_px x input_px image."""
    macs = 0

    def hook(m: nn.Module, _inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal macs
        if not isinstance(m, nn.Conv2d):  # hooked on convolutions only
            return
        k = m.kernel_size[0] * m.kernel_size[1]
        macs += int(out.numel() * k * m.in_channels // m.groups)

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, nn.Conv2d)]
    was_training = net.training
    net.eval()
    with torch.no_grad():
        g = input_px // STRIDE
        net(torch.zeros(1, 3, input_px, input_px), torch.zeros(1, 2, g, g))
    net.train(was_training)
    for h in handles:
        h.remove()
    return macs
