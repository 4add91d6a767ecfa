"""Small building blocks: conv + norm + activation, depthwise-separable conv, inverted residual, norm factory."""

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
