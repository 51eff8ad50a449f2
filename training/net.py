"""MobileNetV3-small (Howard et al., 2019) in plain PyTorch, for 1..n silhouette channels,
with an optional vector of extra features (the PCA symmetry measures) and an optional
second branch, a small 1-D CNN over the silhouettes' profile curves (widths, slopes and
centres along the height), both joined to the pooled image features before the classifier
heads. Needs torch (the ``train`` extra)."""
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


POSITIONS = 4  # parts of the height the profile branch keeps apart


class ProfileBranch(nn.Module):
    """1-D CNN over (channels, samples) profile curves: depthwise-separable stages in the
    MobileNet manner (stride 2 four times), then pooled over the whole height (mean and max:
    how many slope changes there are, wherever they lie) and over each of `POSITIONS` parts
    of it (where they lie)."""

    def __init__(self, channels: int, samples: int, width: int = 48, out: int = 128):
        super().__init__()

        def block(cin: int, cout: int, k: int, s: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv1d(cin, cin, k, s, k // 2, groups=cin, bias=False), nn.BatchNorm1d(cin), nn.Hardswish(),
                nn.Conv1d(cin, cout, 1, bias=False), nn.BatchNorm1d(cout), nn.Hardswish())

        self.stem = nn.Sequential(nn.Conv1d(channels, width, 5, 1, 2, bias=False), nn.BatchNorm1d(width), nn.Hardswish())
        self.blocks = nn.Sequential(block(width, width, 5, 1), block(width, width, 5, 2), block(width, 2 * width, 5, 2),
                                    block(2 * width, 2 * width, 3, 2), block(2 * width, width, 3, 2))
        self.fc = nn.Sequential(nn.Linear(width * (2 + POSITIONS), out), nn.Hardswish())

    def forward(self, x):
        y = self.blocks(self.stem(x))
        # mean and max along the height (how many slope changes, wherever they are) and the mean of
        # each quarter of the height (where: body, shoulder, apical part)
        parts = [y.mean(dim=2), y.amax(dim=2), torch.flatten(F.adaptive_avg_pool1d(y, POSITIONS), 1)]
        return self.fc(torch.cat(parts, 1))


class MobileNetV3Small(nn.Module):
    """(image (n, channels, H, W) in [0, 1], features (n, n_features)[, profiles (n, C, L)]) ->
    one logits tensor (n, classes_k) per head: a shared backbone (and profile branch when
    `profile` = (C, L) is given) with one classifier head per cascade stage."""

    def __init__(self, channels: int, classes: tuple[int, ...], n_features: int = 0, width: float = 1.0,
                 head: int = 256, dropout: float = 0.2, profile: tuple[int, int] | None = None,
                 profile_out: int = 128):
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
        self.profile = ProfileBranch(profile[0], profile[1], out=profile_out) if profile else None
        joined = last + n_features + (profile_out if profile else 0)
        self.heads = nn.ModuleList(
            nn.Sequential(nn.Linear(joined, head), nn.Hardswish(), nn.Dropout(dropout), nn.Linear(head, k))
            for k in classes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Conv1d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm1d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, image, features, profiles=None):
        x = self.features(image * 2.0 - 1.0)
        x = torch.flatten(F.adaptive_avg_pool2d(x, 1), 1)
        if self.n_features:
            x = torch.cat([x, features * 2.0 - 1.0], 1)
        if self.profile is not None:
            x = torch.cat([x, self.profile(profiles)], 1)
        return tuple(h(x) for h in self.heads)


class ProfileNet(nn.Module):
    """(profiles (n, C, L)) -> logits (n, classes): the cascade's second network, `ProfileBranch`
    and one linear head over the profile curves alone. It reads the first level of the bottle
    families (how many profiles stand along the height, straight or smooth between them), which
    the shared network's 64-pixel views and its branch trained beside them read less well:
    trained on its own, it can see many more products (profile curves render in a few
    milliseconds, the four views in a fifth of a second)."""

    def __init__(self, channels: int, samples: int, classes: int, width: int = 48, out: int = 128):
        super().__init__()
        self.branch = ProfileBranch(channels, samples, width=width, out=out)
        self.head = nn.Linear(out, classes)

    def forward(self, profiles):
        return self.head(self.branch(profiles))


class ProfileEnsemble(nn.Module):
    """(profiles (n, C, L)) -> logits: the mean of several `ProfileNet` members' logits (the same
    data, other seeds). Averaging members that overfit differently lowers the variance that a
    single network trained on a finite set keeps; exported and run as one ONNX model."""

    def __init__(self, members: list[nn.Module]):
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, profiles):
        return torch.stack([m(profiles) for m in self.members]).mean(0)
