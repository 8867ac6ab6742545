"""A torch re-statement of habitat-baselines' PointNavResNetPolicy (depth + pointgoal, LSTM),
for parity tests of ``policies.pointnav``.

Module and parameter names are habitat's, so ``state_dict()`` has exactly the checkpoint's keys
(``net.*``, ``action_distribution.linear``, ``critic.fc``); the forward is habitat's single-step
path: ``PointNavResNetNet.forward`` + ``RNNStateEncoder.single_forward`` + the two heads.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

BLOCKS = {"resnet18": ("basic", [2, 2, 2, 2]), "resnet50": ("bottleneck", [3, 4, 6, 3])}


def conv(cin, cout, k, stride=1):
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False)


def basic_convs(cin, planes, groups, stride):
    return nn.Sequential(
        conv(cin, planes, 3, stride), nn.GroupNorm(groups, planes), nn.ReLU(True),
        conv(planes, planes, 3), nn.GroupNorm(groups, planes))


def bottleneck_convs(cin, planes, groups, stride):
    return nn.Sequential(
        conv(cin, planes, 1), nn.GroupNorm(groups, planes), nn.ReLU(True),
        conv(planes, planes, 3, stride), nn.GroupNorm(groups, planes), nn.ReLU(True),
        conv(planes, planes * 4, 1), nn.GroupNorm(groups, planes * 4))


class Block(nn.Module):
    """habitat's BasicBlock / Bottleneck: relu(convs(x) + (downsample or identity)(x))."""

    def __init__(self, convs, downsample):
        super().__init__()
        self.convs = convs
        self.downsample = downsample
        self.relu = nn.ReLU(True)

    def forward(self, x):
        residual = x if self.downsample is None else self.downsample(x)
        return self.relu(self.convs(x) + residual)


class ResNet(nn.Module):
    def __init__(self, backbone, base, groups):
        super().__init__()
        kind, counts = BLOCKS[backbone]
        convs, expansion = (basic_convs, 1) if kind == "basic" else (bottleneck_convs, 4)
        self.conv1 = nn.Sequential(conv(1, base, 7, 2), nn.GroupNorm(groups, base), nn.ReLU(True))
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = base
        for stage, n in enumerate(counts):
            planes, stride = base * 2 ** stage, (1 if stage == 0 else 2)
            layers = []
            for b in range(n):
                s = stride if b == 0 else 1
                down = None
                if s != 1 or cin != planes * expansion:
                    down = nn.Sequential(conv(cin, planes * expansion, 1, s),
                                         nn.GroupNorm(groups, planes * expansion))
                layers.append(Block(convs(cin, planes, groups, s), down))
                cin = planes * expansion
            setattr(self, f"layer{stage + 1}", nn.Sequential(*layers))
        self.final_channels = cin

    def forward(self, x):
        x = self.maxpool(self.conv1(x))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class ResNetEncoder(nn.Module):
    def __init__(self, backbone, input_size, base=32):
        super().__init__()
        self.backbone = ResNet(backbone, base, base // 2)
        side = int(math.ceil(input_size // 2 / 32))
        channels = int(round(2048 / (side * side)))
        self.compression = nn.Sequential(
            nn.Conv2d(self.backbone.final_channels, channels, 3, padding=1, bias=False),
            nn.GroupNorm(1, channels), nn.ReLU(True))
        self.output_size = channels * side * side

    def forward(self, depth):
        x = F.avg_pool2d(depth.permute(0, 3, 1, 2), 2)
        return self.compression(self.backbone(x))


class Net(nn.Module):
    def __init__(self, backbone, input_size, hidden=512, layers=2, actions=4):
        super().__init__()
        self.prev_action_embedding = nn.Embedding(actions + 1, 32)
        self.tgt_embeding = nn.Linear(3, 32)
        self.visual_encoder = ResNetEncoder(backbone, input_size)
        self.visual_fc = nn.Sequential(nn.Flatten(),
                                       nn.Linear(self.visual_encoder.output_size, hidden),
                                       nn.ReLU(True))
        self.state_encoder = nn.Module()
        self.state_encoder.rnn = nn.LSTM(hidden + 64, hidden, num_layers=layers)

    def forward(self, depth, pointgoal, prev_actions, masks, hidden):
        visual = self.visual_fc(self.visual_encoder(depth))
        goal = torch.stack([pointgoal[:, 0], torch.cos(-pointgoal[:, 1]),
                            torch.sin(-pointgoal[:, 1])], -1)
        prev = self.prev_action_embedding(
            torch.where(masks.view(-1), prev_actions.view(-1) + 1, torch.zeros_like(
                prev_actions.view(-1))))
        x = torch.cat([visual, self.tgt_embeding(goal), prev], dim=1)
        # RNNStateEncoder: (N, 2L, H) -> (2L, N, H), zero at episode starts, chunk into (h, c)
        state = hidden.permute(1, 0, 2)
        state = torch.where(masks.view(1, -1, 1), state, state.new_zeros(()))
        h, c = torch.chunk(state.contiguous(), 2, 0)
        out, (h, c) = self.state_encoder.rnn(x.unsqueeze(0), (h, c))
        return out.squeeze(0), torch.cat([h, c], 0).permute(1, 0, 2)


class PointNavResNetPolicy(nn.Module):
    """forward(depth (N, S, S, 1), pointgoal (N, 2), prev_actions (N, 1) long,
    masks (N, 1) bool, hidden (N, 2L, H)) -> (logits (N, 4), value (N,), hidden)."""

    def __init__(self, backbone="resnet18", input_size=224):
        super().__init__()
        self.net = Net(backbone, input_size)
        self.action_distribution = nn.Module()
        self.action_distribution.linear = nn.Linear(512, 4)
        self.critic = nn.Module()
        self.critic.fc = nn.Linear(512, 1)

    def forward(self, depth, pointgoal, prev_actions, masks, hidden):
        features, hidden = self.net(depth, pointgoal, prev_actions, masks, hidden)
        return (self.action_distribution.linear(features), self.critic.fc(features)[:, 0],
                hidden)


def randomize(model: nn.Module, seed: int) -> nn.Module:
    """Random weights everywhere, norm affines and BatchNorm running statistics included
    (torch's defaults 1 / 0 would hide a scale / bias or mean / var mix-up); eval mode."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.GroupNorm, nn.BatchNorm2d)):
                m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=g))
                m.bias.copy_(0.2 * torch.randn(m.bias.shape, generator=g))
                if isinstance(m, nn.BatchNorm2d):
                    m.running_mean.copy_(0.2 * torch.randn(m.running_mean.shape, generator=g))
                    m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=g))
                    m.num_batches_tracked.fill_(7)
            elif isinstance(m, (nn.Conv2d, nn.Linear)):
                fan_in = m.weight[0].numel()
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) * math.sqrt(2 / fan_in))
                if m.bias is not None:
                    m.bias.copy_(0.1 * torch.randn(m.bias.shape, generator=g))
            elif isinstance(m, nn.Embedding):
                m.weight.copy_(torch.randn(m.weight.shape, generator=g))
            elif isinstance(m, nn.LSTM):
                for p in m.parameters():
                    p.copy_(0.05 * torch.randn(p.shape, generator=g))
    return model.eval()
