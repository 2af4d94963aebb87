"""Non-chain test networks in the style of torchvision's ResNet and DenseNet, built here (no
torchvision, no downloaded weights), with seeded weights and non-trivial batch-norm statistics."""

from __future__ import annotations

import torch
from torch import nn


def randomise_batch_norms(net: nn.Module, seed: int) -> nn.Module:
    """Give every batch norm non-trivial eval statistics and affine parameters (seeded); eval mode."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=gen) * 0.4 - 0.2)
                m.running_var.copy_(torch.rand(n, generator=gen) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                m.bias.copy_(torch.rand(n, generator=gen) * 0.2 - 0.1)
    return net.eval()


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock: conv-bn-relu-conv-bn, plus the (projected) input, then ReLU;
    one ReLU module called twice, as torchvision writes it."""

    expansion = 1

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        if self.downsample is not None:
            identity = self.downsample(x)
        out += identity
        return self.relu(out)


class ResNet(nn.Module):
    """A torchvision-style ResNet for small inputs: stem conv 3x3 + BN + ReLU (+ an optional 3x3 / 2
    max-pool), four stages of BasicBlocks (``blocks`` per stage, widths ``width * (1, 2, 4, 8)``, stride 2
    from the second stage), adaptive average pool to 1x1, flatten, linear. ``ResNet(blocks=2,
    width=64)`` is ResNet-18's layout (the CIFAR stem)."""

    def __init__(self, in_channels: int = 3, classes: int = 10, *, blocks: int = 2, width: int = 64,
                 stages: int = 4, maxpool: bool = False) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, width, 3, 1, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1) if maxpool else nn.Identity()
        c = width
        for s in range(stages):
            out = width * 2**s
            layer = [BasicBlock(c, out, 1 if s == 0 else 2)]
            layer += [BasicBlock(out, out) for _ in range(blocks - 1)]
            setattr(self, f"layer{s + 1}", nn.Sequential(*layer))
            c = out
        self.stages = stages
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(c, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for s in range(self.stages):
            x = getattr(self, f"layer{s + 1}")(x)
        x = self.avgpool(x)
        x = torch.flatten(x, 1)
        return self.fc(x)


def resnet18(in_channels: int = 3, classes: int = 10, seed: int = 0) -> ResNet:
    """ResNet-18 (2 BasicBlocks in each of 4 stages, widths 64-512) for 32x32 inputs, seeded."""
    torch.manual_seed(seed)
    return randomise_batch_norms(ResNet(in_channels, classes, blocks=2, width=64), seed)


class DenseLayer(nn.Module):
    """DenseNet's pre-activation layer: BN-ReLU-conv 1x1, BN-ReLU-conv 3x3; its output is
    concatenated to its input."""

    def __init__(self, c_in: int, growth: int) -> None:
        super().__init__()
        self.norm1 = nn.BatchNorm2d(c_in)
        self.relu1 = nn.ReLU()
        self.conv1 = nn.Conv2d(c_in, 2 * growth, 1, bias=False)
        self.norm2 = nn.BatchNorm2d(2 * growth)
        self.relu2 = nn.ReLU()
        self.conv2 = nn.Conv2d(2 * growth, growth, 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        new = self.conv2(self.relu2(self.norm2(self.conv1(self.relu1(self.norm1(x))))))
        return torch.cat([x, new], 1)


class DenseNet(nn.Module):
    """A small DenseNet: conv stem, a dense block of ``layers`` layers, a transition (BN-ReLU-conv 1x1,
    average pool 2), a second dense block, BN-ReLU, adaptive average pool to 1x1, linear."""

    def __init__(self, in_channels: int = 1, classes: int = 3, *, growth: int = 2, layers: int = 2) -> None:
        super().__init__()
        c = 4
        self.stem = nn.Conv2d(in_channels, c, 3, padding=1, bias=False)
        block1 = []
        for _ in range(layers):
            block1.append(DenseLayer(c, growth))
            c += growth
        self.block1 = nn.Sequential(*block1)
        self.transition = nn.Sequential(nn.BatchNorm2d(c), nn.ReLU(), nn.Conv2d(c, c // 2, 1, bias=False),
                                        nn.AvgPool2d(2))
        c //= 2
        block2 = []
        for _ in range(layers):
            block2.append(DenseLayer(c, growth))
            c += growth
        self.block2 = nn.Sequential(*block2)
        self.norm = nn.BatchNorm2d(c)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.classifier = nn.Linear(c, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.block2(self.transition(self.block1(self.stem(x))))
        x = torch.relu(self.norm(x))
        return self.classifier(torch.flatten(self.pool(x), 1))


def tiny_resnet(seed: int = 0) -> ResNet:
    """(1, 8, 8) -> stem 4 + max-pool -> 2 stages of one block (4, 8 channels) -> 3 classes."""
    torch.manual_seed(seed)
    return randomise_batch_norms(ResNet(1, 3, blocks=1, width=4, stages=2, maxpool=True), seed)


def tiny_densenet(seed: int = 0) -> DenseNet:
    """(1, 8, 8) -> the small DenseNet above -> 3 classes."""
    torch.manual_seed(seed)
    return randomise_batch_norms(DenseNet(1, 3), seed)


class ResidualCNN(nn.Module):
    """A residual CNN of N_dr's size for (N + 1, 21, 21) windows -> 2 logits: conv 32 + BN + ReLU, a
    residual block of two 3x3 convs (32), max-pool 2, a projecting residual block (64), adaptive average
    pool to 5x5, linear 128 + BN + ReLU, linear 2."""

    def __init__(self, n_previous: int = 3, window: int = 21) -> None:
        super().__init__()
        self.n_previous = n_previous
        self.window = window
        self.stem = nn.Sequential(nn.Conv2d(n_previous + 1, 32, 3, padding=1), nn.BatchNorm2d(32), nn.ReLU())
        self.block1 = BasicBlock(32, 32)
        self.pool = nn.MaxPool2d(2)
        self.block2 = BasicBlock(32, 64)
        self.squeeze = nn.AdaptiveAvgPool2d(5)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * 25, 128), nn.BatchNorm1d(128), nn.ReLU(),
                                  nn.Linear(128, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.squeeze(self.block2(self.pool(self.block1(self.stem(x))))))


def residual_cnn(seed: int = 0) -> ResidualCNN:
    """The residual CNN of N_dr's size with seeded weights and batch-norm statistics."""
    torch.manual_seed(seed)
    return randomise_batch_norms(ResidualCNN(), seed)
