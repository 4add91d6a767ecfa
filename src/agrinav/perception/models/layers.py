"""Small building blocks: conv + norm + activation, depthwise-separable conv, norm factory."""

from __future__ import annotations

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


def conv_block(cin: int, cout: int, stride: int = 1, norm: str = "bn", separable: bool = False,
               act: bool = True) -> nn.Module:
    """A 3 x 3 conv block, dense or depthwise-separable."""
    if separable:
        return SeparableConv(cin, cout, 3, stride, norm=norm, act=act)
    return ConvNormAct(cin, cout, 3, stride, norm=norm, act=act)


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (trainable or not; buffers such as BN running stats excluded)."""
    return sum(p.numel() for p in module.parameters())
