"""Small building blocks: conv + norm + activation, depthwise-separable conv, inverted residual, norm
factory, per-level BatchNorm."""

from __future__ import annotations

import copy
import re

import torch
from torch import nn

NORMS = ("bn", "gn", "none")


def make_norm(kind: str, channels: int) -> nn.Module:
    """BatchNorm ("bn"), GroupNorm ("gn", 32 groups or fewer so that groups divide channels) or identity."""
    if kind == "bn":
        return nn.BatchNorm2d(channels)
    if kind == "gn":
        groups = 32
        while channels % groups:
            groups //= 2
        return nn.GroupNorm(groups, channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r} (one of {NORMS})")


class LevelBatchNorm(nn.Module):
    """BatchNorm with its own statistics and affine parameters for each pyramid level, for a head whose
    convs are shared across levels (as EfficientDet's heads). One shared BatchNorm sees every level in
    training, normalises each level's batch by that level's own statistics, but keeps one running
    mean / variance, a blend of all levels, for evaluation: where the levels' features differ, the model
    evaluates on other statistics than it trained on (docs/MODELS.md, "Per-level BatchNorm in the head").

    ``level`` selects the copy that ``forward`` uses; :class:`~.heads.DenseHead` sets it before each
    level. A shared ``nn.BatchNorm2d``'s state dict (``weight``, ``bias``, ``running_mean``, ...) loads
    into every level's copy, so a model trained with a shared norm converts on loading."""

    def __init__(self, bn: nn.BatchNorm2d, levels: int):
        super().__init__()
        if levels < 1:
            raise ValueError(f"levels must be >= 1, got {levels}")
        self.level = 0
        self.norms = nn.ModuleList(copy.deepcopy(bn) for _ in range(levels))

    def forward(self, x):
        return self.norms[self.level](x)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        shared = [k for k in list(state_dict) if k.startswith(prefix) and "." not in k[len(prefix):]]
        for k in shared:  # a shared BatchNorm's tensors: one copy per level
            v = state_dict.pop(k)
            for i in range(len(self.norms)):
                state_dict.setdefault(f"{prefix}norms.{i}.{k[len(prefix):]}", v.clone())
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)


def split_batch_norms(module: nn.Module, levels: int) -> list[LevelBatchNorm]:
    """Replace every ``nn.BatchNorm2d`` inside ``module`` by a :class:`LevelBatchNorm` of ``levels``
    copies (in place); returns the new modules."""
    out = []
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.BatchNorm2d):
                ln = LevelBatchNorm(child, levels)
                setattr(parent, name, ln)
                out.append(ln)
    return out


def shared_norm_state(state_dict: dict, model: nn.Module) -> dict:
    """``state_dict`` with the per-level copies of a :class:`LevelBatchNorm` (``<name>.norms.<i>.<key>``)
    averaged into the one shared norm (``<name>.<key>``) wherever ``model`` has a plain BatchNorm
    there: how a model with per-level head norms warm-starts one without them. Calibration leaves the
    copies' scale and shift equal, so these are exact; the running statistics become the levels'
    mean (training replaces them within its first steps)."""
    own = model.state_dict()
    pattern = re.compile(r"^(.*)\.norms\.(\d+)\.([a-z_]+)$")
    groups: dict[str, list] = {}
    out = {}
    for k, v in state_dict.items():
        m = pattern.match(k)
        shared = f"{m.group(1)}.{m.group(3)}" if m else None
        if m and shared in own and k not in own:
            groups.setdefault(shared, []).append(v)
        else:
            out[k] = v
    for k, vs in groups.items():
        out[k] = vs[0].clone() if not vs[0].is_floating_point() else torch.stack(vs).mean(0)
    return out


class ConvNormAct(nn.Sequential):
    """Conv2d (no bias when normalised) -> norm -> ReLU (``act=False`` leaves out the ReLU)."""

    def __init__(self, cin: int, cout: int, kernel_size=3, stride: int = 1, norm: str = "bn", act: bool = True,
                 groups: int = 1):
        if isinstance(kernel_size, int):
            kernel_size = (kernel_size, kernel_size)
        padding = (kernel_size[0] // 2, kernel_size[1] // 2)
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, kernel_size, stride, padding, groups=groups,
                                             bias=(norm == "none"))]
        if norm != "none":
            layers.append(make_norm(norm, cout))
        if act:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class SeparableConv(nn.Sequential):
    """Depthwise k x k conv (+norm+ReLU) then pointwise 1 x 1 conv (+norm+ReLU) (MobileNet v1 block)."""

    def __init__(self, cin: int, cout: int, kernel_size: int = 3, stride: int = 1, norm: str = "bn",
                 act: bool = True):
        super().__init__(
            ConvNormAct(cin, cin, kernel_size, stride, norm=norm, act=True, groups=cin),
            ConvNormAct(cin, cout, 1, 1, norm=norm, act=act),
        )


class InvertedResidual(nn.Module):
    """MobileNetV2 block with a skip: :math:`y = x + N(W_p * \\mathrm{ReLU}(N(W_d * \\mathrm{ReLU}(N(W_e * x)))))`.

    :math:`W_e` a 1 x 1 conv ``channels -> expansion * channels``, :math:`W_d` a 3 x 3 depthwise conv,
    :math:`W_p` a 1 x 1 conv back to ``channels`` (linear: no ReLU after it or after the sum; Sandler et
    al. 2018). :meth:`zero_last` zeroes the last norm's scale (or, without a norm, the last conv), so that
    the block starts as the identity: appended to a trained network, it leaves its outputs unchanged
    until training moves it (the "zero-init residual" of Goyal et al. 2017).
    """

    def __init__(self, channels: int, expansion: int = 4, norm: str = "bn"):
        super().__init__()
        mid = channels * expansion
        self.expand = ConvNormAct(channels, mid, 1, norm=norm)
        self.depthwise = ConvNormAct(mid, mid, 3, norm=norm, groups=mid)
        self.project = ConvNormAct(mid, channels, 1, norm=norm, act=False)
        self.zero_last()

    def zero_last(self) -> None:
        last = self.project[-1] if len(self.project) > 1 else self.project[0]
        nn.init.zeros_(last.weight)
        if getattr(last, "bias", None) is not None:
            nn.init.zeros_(last.bias)

    def forward(self, x):
        return x + self.project(self.depthwise(self.expand(x)))


def conv_block(cin: int, cout: int, stride: int = 1, norm: str = "bn", separable: bool = False,
               act: bool = True) -> nn.Module:
    """A 3 x 3 conv block, dense or depthwise-separable."""
    if separable:
        return SeparableConv(cin, cout, 3, stride, norm=norm, act=act)
    return ConvNormAct(cin, cout, 3, stride, norm=norm, act=act)


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (trainable or not; buffers such as BN running stats excluded)."""
    return sum(p.numel() for p in module.parameters())
