"""A torch re-statement of FrontierNet's TwoHeadUnet (segmentation_models_pytorch's U-Net with a
torchvision ResNet encoder, 4-channel conv1, and the two heads), for parity tests of
``ofjax.frontiernet``.

Module and parameter names are the original's, so ``state_dict()`` has exactly the checkpoint's
keys (``encoder.*``, ``decoder.blocks.*``, ``segmentation_head.*``, ``df_regression_head.*``).
``forward(x (N, 4, S, S))`` returns (df (N, 1, S, S), logits (N, C, S, S)) as the original.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from torch_pointnav import randomize  # noqa: F401 (random weights, BatchNorm statistics too)

BLOCKS = {"resnet18": [2, 2, 2, 2], "resnet34": [3, 4, 6, 3]}


def conv3x3(cin, cout, stride=1):
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """torchvision's: relu(bn2(conv2(relu(bn1(conv1(x))))) + downsample(x))."""

    def __init__(self, cin, planes, stride):
        super().__init__()
        self.conv1 = conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or cin != planes:
            self.downsample = nn.Sequential(nn.Conv2d(cin, planes, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(planes))

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNetEncoder(nn.Module):
    """smp's ResNetEncoder: forward -> [x, stem, layer1, layer2, layer3, layer4]."""

    def __init__(self, name, in_channels=4):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = 64
        for stage, n in enumerate(BLOCKS[name]):
            planes = 64 * 2 ** stage
            blocks = [BasicBlock(cin if b == 0 else planes, planes,
                                 2 if stage > 0 and b == 0 else 1) for b in range(n)]
            setattr(self, f"layer{stage + 1}", nn.Sequential(*blocks))
            cin = planes

    def forward(self, x):
        stem = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(stem))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        return [x, stem, f1, f2, f3, self.layer4(f3)]


def conv_bn_relu(cin, cout):
    """smp's Conv2dReLU with batchnorm: a Sequential (conv no bias, BN, ReLU)."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class DecoderBlock(nn.Module):
    def __init__(self, cin, skip, cout):
        super().__init__()
        self.conv1 = conv_bn_relu(cin + skip, cout)
        self.conv2 = conv_bn_relu(cout, cout)

    def forward(self, x, skip=None):
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        if skip is not None:
            x = torch.cat([x, skip], dim=1)
        return self.conv2(self.conv1(x))


class UnetDecoder(nn.Module):
    def __init__(self, widths=(256, 128, 64, 32, 16)):
        super().__init__()
        ins = [512] + list(widths[:-1])
        skips = [256, 128, 64, 64, 0]
        self.blocks = nn.ModuleList(DecoderBlock(i, s, o) for i, s, o in zip(ins, skips, widths))

    def forward(self, *features):
        head, *skips = features[1:][::-1]
        x = head
        for i, block in enumerate(self.blocks):
            x = block(x, skips[i] if i < len(skips) else None)
        return x


def head(cin, cout, final):
    """conv3x3-ReLU-BN, conv3x3-ReLU-BN, conv1x1, then the original's tail modules."""
    return nn.Sequential(nn.Conv2d(cin, 64, 3, padding=1), nn.ReLU(), nn.BatchNorm2d(64),
                         nn.Conv2d(64, 64, 3, padding=1), nn.ReLU(), nn.BatchNorm2d(64),
                         nn.Conv2d(64, cout, 1), nn.Identity(), final)


class TwoHeadUnet(nn.Module):
    def __init__(self, encoder="resnet34", classes=11):
        super().__init__()
        self.encoder = ResNetEncoder(encoder)
        self.decoder = UnetDecoder()
        self.segmentation_head = head(16, classes, nn.Identity())
        self.df_regression_head = head(16, 1, nn.ReLU())

    def forward(self, x):
        x = self.decoder(*self.encoder(x))
        return self.df_regression_head(x), self.segmentation_head(x)
