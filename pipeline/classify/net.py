"""MobileNetV3-small (Howard et al., 2019) in plain PyTorch, for 1..n silhouette channels,
with an optional vector of extra features (the PCA symmetry measures) joined to the pooled
image features before the classifier head. Needs torch (the ``train`` extra)."""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

# kernel, expansion, out, squeeze-excite, hard-swish, stride
SMALL = [
    (3, 16, 16, True, False, 2),
    (3, 72, 24, False, False, 2),
    (3, 88, 24, False, False, 1),
    (5, 96, 40, True, True, 2),
    (5, 240, 40, True, True, 1),
    (5, 240, 40, True, True, 1),
    (5, 120, 48, True, True, 1),
    (5, 144, 48, True, True, 1),
    (5, 288, 96, True, True, 2),
    (5, 576, 96, True, True, 1),
    (5, 576, 96, True, True, 1),
]


def _div(v: float, d: int = 8) -> int:
    n = max(d, int(v + d / 2) // d * d)
    return n + d if n < 0.9 * v else n


class SqueezeExcite(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        s = _div(c / 4)
        self.fc1 = nn.Conv2d(c, s, 1)
        self.fc2 = nn.Conv2d(s, c, 1)

    def forward(self, x):
        w = F.adaptive_avg_pool2d(x, 1)
        w = F.hardsigmoid(self.fc2(F.relu(self.fc1(w))))
        return x * w


def _cba(cin: int, cout: int, k: int, s: int, groups: int = 1, act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
    if act is not None:
        layers.append(act)
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    def __init__(self, cin: int, k: int, exp: int, cout: int, se: bool, hs: bool, s: int):
        super().__init__()
        act = nn.Hardswish if hs else nn.ReLU
        layers: list[nn.Module] = []
        if exp != cin:
            layers.append(_cba(cin, exp, 1, 1, act=act()))
        layers.append(_cba(exp, exp, k, s, groups=exp, act=act()))
        if se:
            layers.append(SqueezeExcite(exp))
        layers.append(_cba(exp, cout, 1, 1))
        self.block = nn.Sequential(*layers)
        self.residual = s == 1 and cin == cout

    def forward(self, x):
        y = self.block(x)
        return x + y if self.residual else y


class MobileNetV3Small(nn.Module):
    """(image (n, channels, H, W) in [0, 1], features (n, n_features)) -> one logits tensor
    (n, classes_k) per head: a shared backbone with one classifier head per cascade stage."""

    def __init__(self, channels: int, classes: tuple[int, ...], n_features: int = 0, width: float = 1.0,
                 head: int = 256, dropout: float = 0.2):
        super().__init__()
        c = _div(16 * width)
        layers: list[nn.Module] = [_cba(channels, c, 3, 2, act=nn.Hardswish())]
        for k, e, o, se, hs, s in SMALL:
            e, o = _div(e * width), _div(o * width)
            layers.append(InvertedResidual(c, k, e, o, se, hs, s))
            c = o
        last = _div(576 * width)
        layers.append(_cba(c, last, 1, 1, act=nn.Hardswish()))
        self.features = nn.Sequential(*layers)
        self.n_features = n_features
        self.heads = nn.ModuleList(
            nn.Sequential(nn.Linear(last + n_features, head), nn.Hardswish(), nn.Dropout(dropout), nn.Linear(head, k))
            for k in classes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, image, features):
        x = self.features(image * 2.0 - 1.0)
        x = torch.flatten(F.adaptive_avg_pool2d(x, 1), 1)
        if self.n_features:
            x = torch.cat([x, features * 2.0 - 1.0], 1)
        return tuple(h(x) for h in self.heads)
