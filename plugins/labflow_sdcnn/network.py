"""The default SDCNN network and its checkpoint format.

A compact fully convolutional encoder on the canonical 64 x 64 film view (occupancy, signed
distance and two coordinate channels), then one query per contact slot. The queries come from
globally pooled features, the scale hints and the requested k, so one set of weights serves
every k from 1 to ``slots``: a slot's query scores every cell of the 16 x 16 feature map, a
soft-argmax of those scores places the contact, and the features it attends to refine the
position and give the yaw, squashed into the yaw range. Layer sizes: ``docs/models.md``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from labflow.errors import UsageError

from .framing import GRID

FORMAT = "labflow-sdcnn-weights"
FORMAT_VERSION = 1


def conv_bn(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class SDCNN(nn.Module):
    """Film view (B, 2, 64, 64), scale hints (B, 2), k (B,) -> poses (B, slots, 3).

    Poses are canonical pixels (x, y) and degrees; yaw always lies inside ``yaw_range`` and
    the midpoint inside the grid (plus at most one feature cell).
    """

    def __init__(
        self,
        widths: tuple[int, int, int] = (16, 32, 48),
        hidden: int = 128,
        slots: int = 6,
        yaw_range: tuple[float, float] = (0.0, 44.0),
    ) -> None:
        super().__init__()
        c1, c2, c3 = widths
        self.config = {"widths": list(widths), "hidden": hidden, "slots": slots,
                       "yaw_range": list(yaw_range)}
        self.slots = slots
        self.channels = c3
        self.encoder = nn.Sequential(
            conv_bn(4, c1, stride=2),  # 64 -> 32
            conv_bn(c1, c2),
            conv_bn(c2, c3, stride=2),  # 32 -> 16
            conv_bn(c3, c3),
            conv_bn(c3, c3, dilation=2),
            conv_bn(c3, c3, dilation=4),  # receptive field spans the film
        )
        self.context = nn.Sequential(
            nn.Linear(2 * c3 + 2 + slots, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, slots * c3),
        )
        self.head = nn.Sequential(
            nn.Linear(2 * c3, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 3)
        )
        self.register_buffer("yaw_range", torch.tensor(yaw_range, dtype=torch.float32))
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, GRID), torch.linspace(-1, 1, GRID),
                                indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None], persistent=False)

    def forward(self, image: torch.Tensor, scalars: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        b = image.shape[0]
        x = torch.cat([image, self.coords.expand(b, -1, -1, -1)], 1)
        feats = self.encoder(x)  # (B, C, h, w)
        _, c, h, w = feats.shape
        cell = GRID / w
        pooled = torch.cat([feats.mean((2, 3)), feats.amax((2, 3))], 1)
        k_hot = nn.functional.one_hot((k - 1).clamp(0, self.slots - 1), self.slots).float()
        queries = self.context(torch.cat([pooled, scalars, k_hot], 1)).view(b, self.slots, c)
        flat = feats.flatten(2)  # (B, C, hw)
        attn = torch.softmax(torch.einsum("bsc,bcn->bsn", queries, flat) / math.sqrt(c), -1)
        centres = (torch.arange(w, dtype=image.dtype, device=image.device) + 0.5) * cell - 0.5
        cy, cx = torch.meshgrid(centres, centres, indexing="ij")
        grid_xy = torch.stack([cx.flatten(), cy.flatten()], -1)  # (hw, 2)
        pos = attn @ grid_xy  # (B, S, 2) canonical px
        seen = attn @ flat.transpose(1, 2)  # (B, S, C)
        out = self.head(torch.cat([seen, queries], -1))
        pos = pos + torch.tanh(out[..., :2]) * cell
        lo, hi = self.yaw_range[0], self.yaw_range[1]
        theta = lo + (hi - lo) * torch.sigmoid(out[..., 2:])
        return torch.cat([pos, theta], -1)


class SpatialAttention(nn.Module):
    """CBAM's spatial attention: a sigmoid map from the channel mean and max, 7 x 7 conv."""

    def __init__(self, kernel: int = 7) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel, padding=kernel // 2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        summary = torch.cat([x.mean(1, keepdim=True), x.amax(1, keepdim=True)], 1)
        return x * torch.sigmoid(self.conv(summary))


class PaperNet(nn.Module):
    """The paper's 8-layer network (``sdcnn-paper``), layer sizes as parameters.

    (1) 3x3 conv + BN, (2) CBAM spatial attention, (3) 3x3 conv + BN, (4) 2x2 max pool,
    (5) 50 % dropout, (6) FC ``fc[0]``, (7) FC ``fc[1]``, (8) FC 3k. The paper names no channel
    counts or padding; the defaults (unpadded convs, 40 and 80 channels, the canonical view
    resampled to 200 x 200 px, the paper's crop) give the 0.92 billion weights of the authors'
    code, 98 x 98 x 80 x 1200 of them in layer 6. k is fixed when it is built; outputs are
    squashed onto the canonical grid and the yaw range, as the default network's are.
    """

    def __init__(
        self,
        k: int = 3,
        input_px: int = 200,
        channels: tuple[int, int] = (40, 80),
        fc: tuple[int, int] = (1200, 600),
        dropout: float = 0.5,
        yaw_range: tuple[float, float] = (0.0, 44.0),
    ) -> None:
        super().__init__()
        c1, c2 = channels
        self.config = {"k": k, "input_px": input_px, "channels": list(channels),
                       "fc": list(fc), "dropout": dropout, "yaw_range": list(yaw_range)}
        self.slots = k
        self.input_px = input_px
        self.features = nn.Sequential(
            nn.Conv2d(2, c1, 3, bias=False), nn.BatchNorm2d(c1), nn.ReLU(inplace=True),
            SpatialAttention(),
            nn.Conv2d(c1, c2, 3, bias=False), nn.BatchNorm2d(c2), nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Dropout(dropout),
            nn.Flatten(),
        )
        side = (input_px - 4) // 2
        self.regressor = nn.Sequential(
            nn.Linear(c2 * side * side, fc[0]), nn.ReLU(inplace=True),
            nn.Linear(fc[0], fc[1]), nn.ReLU(inplace=True),
            nn.Linear(fc[1], 3 * k),
        )
        self.register_buffer("yaw_range", torch.tensor(yaw_range, dtype=torch.float32))

    def forward(self, image: torch.Tensor, scalars: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if image.shape[-1] != self.input_px:
            image = nn.functional.interpolate(image, size=(self.input_px, self.input_px),
                                              mode="bilinear", align_corners=False)
        out = self.regressor(self.features(image)).view(-1, self.slots, 3)
        xy = GRID * torch.sigmoid(out[..., :2]) - 0.5
        lo, hi = self.yaw_range[0], self.yaw_range[1]
        return torch.cat([xy, lo + (hi - lo) * torch.sigmoid(out[..., 2:])], -1)


ARCHS: dict[str, Callable[..., nn.Module]] = {"sdcnn": SDCNN, "sdcnn-paper": PaperNet}


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def fuse_for_inference(net: nn.Module) -> nn.Module:
    """Fold every batch norm into the convolution before it (eval mode only), and keep the
    weights channels-last, which oneDNN's CPU convolutions run about a quarter faster."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    net.eval()
    for module in net.modules():
        if isinstance(module, nn.Sequential):
            for i in range(len(module) - 1):
                conv, bn = module[i], module[i + 1]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    module[i] = fuse_conv_bn_eval(conv, bn)
                    module[i + 1] = nn.Identity()
    return net.to(memory_format=torch.channels_last)


def save_weights(net: nn.Module, path: str | Path, arch: str, meta: dict[str, Any]) -> None:
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "arch": arch,
        "config": net.config,
        "state_dict": net.state_dict(),
        "meta": meta,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, path)
    load_weights(path)  # fail now, not at the first prediction, if it would not load back


def load_weights(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Build the network a weights file describes; any problem is one :class:`UsageError`."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"weights file {path} does not exist")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's pickle-protocol chatter on junk files
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UsageError(
            f"weights file {path} is corrupt or not a torch file ({_first_line(exc)})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise UsageError(f"weights file {path} is not an SDCNN weights file")
    if payload.get("version") != FORMAT_VERSION:
        raise UsageError(f"weights file {path} has format version {payload.get('version')}, "
                         f"this labflow reads {FORMAT_VERSION}")
    arch = payload.get("arch")
    if arch not in ARCHS:
        raise UsageError(f"weights file {path} names unknown architecture '{arch}'")
    try:
        net = ARCHS[arch](**payload["config"])
        net.load_state_dict(payload["state_dict"])
    except Exception as exc:
        raise UsageError(
            f"weights file {path} does not fit architecture '{arch}' ({_first_line(exc)})"
        ) from None
    for name, tensor in net.state_dict().items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise UsageError(f"weights file {path} holds non-finite values in '{name}'")
    return net.eval(), dict(payload.get("meta") or {})


def _first_line(exc: BaseException, limit: int = 120) -> str:
    text = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."
