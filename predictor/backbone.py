"""The raster CNN shared by the learned predictors (MTP, Multipath, CoverNet and MHA-JAM).

ResNet-style in plain torch: torchvision cannot be installed beside the pinned CPU torch on these
machines (see DESIGN.md), and a ResNet is a few dozen lines. Two trunks:

* ``light`` (default, for CPU): a ResNet-like stride-4 stem (5x5 convolution, max pool) and three
  stages of basic residual blocks; a 100x100 raster (0.5 m/px) becomes 25x25 after the stem and the
  first stage, then a 128-channel 7x7 map.
* ``resnet50``: the paper's ResNet-50 (bottleneck blocks 3-4-6-3), optionally cut after
  ``conv3_x`` as in MHA-JAM (a 224x224 input gives the paper's 28x28x512 map).

Rasters arrive as uint8 ``[B, C, H, W]`` and are scaled to [0, 1] here. Pretrained weights are an
option that loads a local file (nothing can be downloaded here); a first convolution trained on 3
colour channels is spread over the raster's channels.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .config_base import ConfigBase, fail

__all__ = ["BackboneConfig", "RasterBackbone"]

_KINDS = ("light", "resnet50")


@dataclass(frozen=True)
class BackboneConfig(ConfigBase):
    """Raster CNN trunk."""

    kind: str = "light"
    """``light`` (basic blocks, widths below) or ``resnet50`` (the paper's trunk)."""
    in_channels: int = 9
    """Raster channels (the dataset's rasters have 9)."""
    widths: tuple[int, ...] = (32, 64, 128)
    """``light`` only: channels of each stage (each stage halves the resolution)."""
    blocks_per_stage: int = 1
    """``light`` only: residual blocks per stage."""
    resnet_stages: int = 4
    """``resnet50`` only: how many of conv2_x..conv5_x to keep (2 stops after conv3_x: 512 channels)."""
    pretrained: str | None = None
    """Path of a local ``state_dict`` file for the trunk (torchvision ResNet-50 key names work)."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        if self.kind not in _KINDS:
            fail(cn, "kind", f"{self.kind!r} is not one of {', '.join(_KINDS)}")
        if not isinstance(self.in_channels, int) or self.in_channels < 1:
            fail(cn, "in_channels", f"must be a positive integer, got {self.in_channels!r}")
        w = tuple(self.widths) if isinstance(self.widths, (list, tuple)) else None
        if not w or not all(isinstance(x, int) and x > 0 for x in w):
            fail(cn, "widths", f"must be a non-empty list of positive integers, got {self.widths!r}")
        object.__setattr__(self, "widths", w)
        if not isinstance(self.blocks_per_stage, int) or self.blocks_per_stage < 1:
            fail(cn, "blocks_per_stage", f"must be a positive integer, got {self.blocks_per_stage!r}")
        if self.resnet_stages not in (1, 2, 3, 4):
            fail(cn, "resnet_stages", f"must be 1..4, got {self.resnet_stages!r}")
        if self.kind == "light" and self.resnet_stages != 4:
            fail(cn, "resnet_stages", "applies to kind 'resnet50' only")
        if self.kind == "resnet50":
            for name, default in (("widths", (32, 64, 128)), ("blocks_per_stage", 1)):
                if getattr(self, name) != default:
                    fail(cn, name, "applies to kind 'light' only (ResNet-50's widths and depths are fixed)")


class _Basic(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class _Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, mid: int, stride: int):
        super().__init__()
        cout = mid * self.expansion
        self.conv1 = nn.Conv2d(cin, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv2 = nn.Conv2d(mid, mid, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(mid)
        self.conv3 = nn.Conv2d(mid, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = torch.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return torch.relu(y + (x if self.downsample is None else self.downsample(x)))


class RasterBackbone(nn.Module):
    """uint8 raster ``[B, C, H, W]`` -> feature map ``[B, out_channels, h, w]``."""

    def __init__(self, config: BackboneConfig | None = None):
        super().__init__()
        self.config = c = config or BackboneConfig()
        if c.kind == "light":
            w0 = c.widths[0]
            self.stem = nn.Sequential(nn.Conv2d(c.in_channels, w0, 5, 2, 2, bias=False), nn.BatchNorm2d(w0),
                                      nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
            stages, cin = [], w0
            for i, w in enumerate(c.widths):
                blocks = [_Basic(cin if b == 0 else w, w, 2 if (b == 0 and i > 0) else 1)
                          for b in range(c.blocks_per_stage)]
                stages.append(nn.Sequential(*blocks))
                cin = w
            self.stages = nn.Sequential(*stages)
            self.out_channels = cin
        else:  # torchvision's layout and parameter names, so its checkpoints load
            self.conv1 = nn.Conv2d(c.in_channels, 64, 7, 2, 3, bias=False)
            self.bn1 = nn.BatchNorm2d(64)
            self.maxpool = nn.MaxPool2d(3, 2, 1)
            cin = 64
            for i, (n, mid) in enumerate(list(zip((3, 4, 6, 3), (64, 128, 256, 512), strict=True))[: c.resnet_stages]):
                layer = [_Bottleneck(cin if b == 0 else mid * 4, mid, (1 if i == 0 else 2) if b == 0 else 1)
                         for b in range(n)]
                setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
                cin = mid * 4
            self.out_channels = cin
        if c.pretrained:
            self.load_pretrained(c.pretrained)

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        # scaled in place: one float buffer, not two (the same values)
        x = raster.float().mul_(1.0 / 255.0) if raster.dtype == torch.uint8 else raster
        if self.config.kind == "light":
            return self.stages(self.stem(x))
        x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
        for i in range(self.config.resnet_stages):
            x = getattr(self, f"layer{i + 1}")(x)
        return x

    def load_pretrained(self, path: str) -> None:
        """Load trunk weights from a local file; keys the trunk lacks (a classifier head, later
        stages) are ignored, missing ones are an error. A 3-channel first convolution is averaged
        over its colour channels and repeated over the raster's channels."""
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError) as e:
            raise ValueError(f"BackboneConfig.pretrained: cannot load {path!r} ({e})") from e
        if isinstance(sd, dict) and "state_dict" in sd:
            sd = sd["state_dict"]
        own = self.state_dict()
        missing = [k for k in own if k not in sd]
        if missing:
            raise ValueError(f"BackboneConfig.pretrained: {path!r} lacks {len(missing)} trunk weights, "
                             f"e.g. {missing[:3]}")
        new = {}
        for k, v in own.items():
            w = sd[k]
            rgb_conv = w.ndim == 4 and w.shape[1] == 3 and (w.shape[0], *w.shape[2:]) == (v.shape[0], *v.shape[2:])
            if w.shape != v.shape and rgb_conv:
                w = w.mean(1, keepdim=True).expand(-1, v.shape[1], -1, -1) * (3.0 / v.shape[1])
            if w.shape != v.shape:
                raise ValueError(f"BackboneConfig.pretrained: {k} has shape {tuple(w.shape)}, "
                                 f"the trunk needs {tuple(v.shape)}")
            new[k] = w
        self.load_state_dict(new)



def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold, in place, every eval-mode ``BatchNorm2d`` that directly follows a ``Conv2d`` into that
    convolution (``torch.nn.utils.fusion.fuse_conv_bn_eval``) and replace it by ``Identity``: the
    pairs of :class:`RasterBackbone` (and torchvision's ResNet layout), i.e. adjacent entries of an
    ``nn.Sequential`` and the attribute pairs ``conv``/``bn``, ``conv1``/``bn1`` ... ``conv3``/``bn3``.
    Outputs are unchanged to float rounding; returns ``module``. Only for inference."""
    if module.training:
        raise ValueError("fold_batchnorm: the module is in training mode; folding uses the running "
                         "statistics, so call .eval() first (and do not train the result)")
    for child in module.children():
        fold_batchnorm(child)
    if isinstance(module, nn.Sequential):
        for i in range(len(module) - 1):
            if isinstance(module[i], nn.Conv2d) and isinstance(module[i + 1], nn.BatchNorm2d):
                module[i] = fuse_conv_bn_eval(module[i], module[i + 1])
                module[i + 1] = nn.Identity()
    for suffix in ("", "1", "2", "3"):
        conv, bn = getattr(module, f"conv{suffix}", None), getattr(module, f"bn{suffix}", None)
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            setattr(module, f"conv{suffix}", fuse_conv_bn_eval(conv, bn))
            setattr(module, f"bn{suffix}", nn.Identity())
    return module
