"""ResNet-style image encoder, written here (no torchvision, no downloaded weights).

ResNet-18's layout (He et al. 2016): a 7x7/2 stem and 3x3/2 max-pool, then four stages of
BasicBlocks at strides 4, 8, 16, 32. As in lift-splat-shoot, the stride-32 stage is
upsampled and concatenated with the stride-16 stage; a small neck returns one stride-16
feature map for the depth / context head.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdrive_policy.core.config import BackboneConfig

# ImageNet statistics: images enter as RGB in [0, 1] and are standardised here.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def conv_bn_relu(c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """Conv (no bias) -> BatchNorm -> ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class ChannelsLastMaxPool2d(nn.MaxPool2d):
    """`nn.MaxPool2d` computed on a channels-last copy, returned contiguous (NCHW).

    The same numbers (a max is exact), forward and backward. On this CPU torch's NCHW
    max-pool is the slow kernel: the stem's 3x3/2 pool of 24 images of 32 x 32 x 56 took
    12.9 ms against 2.4 ms with the round trip (one thread; 16.1 against 1.9 ms with two),
    a fifth of the `small` backbone's forward; forward + backward at batch 8, 4.5 against
    2.5 ms.
    """

    def forward(self, x: Tensor) -> Tensor:
        y = super().forward(x.contiguous(memory_format=torch.channels_last))
        return y.contiguous()


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with an identity (or 1x1 projection) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )
        nn.init.zeros_(self.bn2.weight)  # each block starts as the identity

    def forward(self, x: Tensor) -> Tensor:  # [B, c_in, H, W] -> [B, c_out, H/s, W/s]
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x), inplace=True)


class ResNetBackbone(nn.Module):
    """ResNet-style encoder returning a stride-16 feature map."""

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.stem = nn.Sequential(
            conv_bn_relu(3, cfg.stem_channels, 7, 2), ChannelsLastMaxPool2d(3, 2, 1)
        )
        stages = []
        c_in = cfg.stem_channels
        for i, (width, n) in enumerate(zip(cfg.widths, cfg.blocks, strict=True)):
            stride = 1 if i == 0 else 2
            blocks = [BasicBlock(c_in, width, stride)]
            blocks += [BasicBlock(width, width) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            c_in = width
        self.stages = nn.ModuleList(stages)
        self.neck = nn.Sequential(
            conv_bn_relu(cfg.widths[2] + cfg.widths[3], cfg.neck_channels),
            conv_bn_relu(cfg.neck_channels, cfg.neck_channels),
        )
        self.register_buffer('mean', torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer('std', torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode='fan_out', nonlinearity='relu')

    def forward(self, images: Tensor) -> Tensor:
        """Encode images.

        Args:
            images: [N, 3, H, W] RGB in [0, 1].

        Returns:
            [N, neck_channels, ceil(H / 16), ceil(W / 16)] features.
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f'images must be [N, 3, H, W], got {list(images.shape)}')
        x = self.stem((images - self.mean) / self.std)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        c3, c4 = feats[2], feats[3]
        up = F.interpolate(c4, size=c3.shape[-2:], mode='bilinear', align_corners=False)
        return self.neck(torch.cat([c3, up], dim=1))
