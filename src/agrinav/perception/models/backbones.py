"""Backbones: Det-ResNet-50 (WeedDet) and the lightweight 5-stage CNN (dense or separable).

**Det-ResNet-50** (Peng et al. 2022). ResNet-50's 7x7/2 conv + 3x3/2 max-pool stem is replaced by
two 3x3 convs (3->16, stride 2; 16->32, stride 1) and one residual block (torchvision
``BasicBlock`` 32->64, stride 2, 1x1/2 projection shortcut), so the stem still ends at stride 4
with 64 channels and ResNet-50's bottleneck stages [3, 4, 6, 3] (torchvision ``Bottleneck``) follow
unchanged: layer1 stride 4 (256 ch), layer2 -> C3 stride 8 (512 ch), layer3 -> C4 stride 16
(1024 ch), layer4 -> C5 stride 32 (2048 ch). Every downsampling step is a learned 3x3 conv (no
pooling), which is the point of the change.

**Lightweight CNN** (spec table): five stages, each ending 2x coarser with twice the channels,
32/64/128/256/512 at strides 2/4/8/16/32. A stage is a 3x3 stride-2 conv + BN + ReLU followed by
``convs_per_stage - 1`` 3x3 stride-1 conv + BN + ReLU (an int, or one count per stage; default 2
per stage for ``lightweight``, (2, 2, 3, 4, 2) for ``lightweight_ds``); stages 3-5 feed
the FPN. ``separable=True`` makes every conv but the first (3->32, which stays dense, as in
MobileNet) a depthwise 3x3 + pointwise 1x1 pair. ``residual_blocks`` (an int, or one count per
stage; default 0) appends that many torchvision ``BasicBlock`` s (two dense 3x3 convs + BN and a
skip, :math:`y = \\mathrm{ReLU}(x + N_2(W_2 * \\mathrm{ReLU}(N_1(W_1 * x))))`) to a stage, each with
its last BN's scale zeroed (torchvision's ``zero_init_residual``): since a stage's output is already
non-negative, the block starts as the identity, and grown onto a trained backbone it leaves the
network's outputs unchanged until training moves it (docs/MODELS.md, "Growing a trained model").
"""

from __future__ import annotations

from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock, Bottleneck

from .layers import ConvNormAct, conv_block, make_norm


class DetResNet50(nn.Module):
    """Det-ResNet-50 returning [C3, C4, C5] at strides 8/16/32."""

    out_channels = (512, 1024, 2048)
    strides = (8, 16, 32)

    def __init__(self, norm: str = "bn", stem_channels: tuple[int, int] = (16, 32), layers=(3, 4, 6, 3)):
        super().__init__()
        self._norm = norm
        c1, c2 = stem_channels
        down = nn.Sequential(nn.Conv2d(c2, 64, 1, stride=2, bias=False), make_norm(norm, 64))
        self.stem = nn.Sequential(
            ConvNormAct(3, c1, 3, stride=2, norm=norm),
            ConvNormAct(c1, c2, 3, stride=1, norm=norm),
            BasicBlock(c2, 64, stride=2, downsample=down, norm_layer=self._norm_layer),
        )
        self.inplanes = 64
        self.layer1 = self._make_layer(64, layers[0], 1)
        self.layer2 = self._make_layer(128, layers[1], 2)
        self.layer3 = self._make_layer(256, layers[2], 2)
        self.layer4 = self._make_layer(512, layers[3], 2)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # zero-init the last BN of each residual branch (Goyal et al. 2017), as torchvision's option
        for m in self.modules():
            if isinstance(m, Bottleneck) and isinstance(m.bn3, nn.BatchNorm2d):
                nn.init.zeros_(m.bn3.weight)

    def _norm_layer(self, channels: int) -> nn.Module:
        return make_norm(self._norm, channels)

    def _make_layer(self, planes: int, blocks: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or self.inplanes != planes * Bottleneck.expansion:
            down = nn.Sequential(nn.Conv2d(self.inplanes, planes * Bottleneck.expansion, 1, stride=stride, bias=False),
                                 self._norm_layer(planes * Bottleneck.expansion))
        layers = [Bottleneck(self.inplanes, planes, stride, down, norm_layer=self._norm_layer)]
        self.inplanes = planes * Bottleneck.expansion
        layers += [Bottleneck(self.inplanes, planes, norm_layer=self._norm_layer) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.layer1(self.stem(x))
        c3 = self.layer2(x)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c3, c4, c5]


def stage_conv_counts(convs_per_stage, name: str = "convs_per_stage", minimum: int = 1) -> tuple[int, ...]:
    """An int (same for all 5 stages) or 5 ints -> 5 ints, each >= ``minimum``."""
    if isinstance(convs_per_stage, int):
        counts = (convs_per_stage,) * 5
    else:
        counts = tuple(int(n) for n in convs_per_stage)
    if len(counts) != 5 or min(counts) < minimum:
        raise ValueError(f"{name} must be an int >= {minimum} or 5 such ints, got {convs_per_stage!r}")
    return counts


def _init_convs(module: nn.Module) -> None:
    """He (fan-out) initialisation of every conv in ``module``, the lightweight backbone's rule."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")


def identity_basic_block(channels: int) -> BasicBlock:
    """A torchvision ``BasicBlock`` (``channels`` -> ``channels``, stride 1) whose last BN scale and
    shift are zero, so that on non-negative inputs it is the identity in training and eval mode."""
    block = BasicBlock(channels, channels)
    _init_convs(block)
    nn.init.zeros_(block.bn2.weight)
    nn.init.zeros_(block.bn2.bias)
    return block


class LightweightBackbone(nn.Module):
    """Five stride-2 stages; returns the outputs of stages 3, 4 and 5 (strides 8/16/32), or of
    stages 2-5 (strides 4/8/16/32) with ``from_stage=2`` (a P2 pyramid level)."""

    def __init__(self, channels=(32, 64, 128, 256, 512), convs_per_stage: int = 2, separable: bool = False,
                 norm: str = "bn", residual_blocks=0, from_stage: int = 3):
        super().__init__()
        if len(channels) != 5:
            raise ValueError("the lightweight backbone has exactly 5 stages")
        if from_stage not in (2, 3):
            raise ValueError(f"from_stage must be 2 or 3, got {from_stage!r}")
        self._first = from_stage - 1
        self.out_channels = tuple(channels[self._first:])
        self.strides = tuple(2 ** (i + 1) for i in range(self._first, 5))
        per_stage = stage_conv_counts(convs_per_stage)
        blocks_per_stage = stage_conv_counts(residual_blocks, "residual_blocks", minimum=0)
        if any(blocks_per_stage) and norm != "bn":
            raise ValueError("residual_blocks are torchvision BasicBlocks with BatchNorm: they need norm 'bn'")
        stages = []
        cin = 3
        for i, (c, n) in enumerate(zip(channels, per_stage)):
            blocks = [conv_block(cin, c, stride=2, norm=norm, separable=separable and i > 0)]
            blocks += [conv_block(c, c, stride=1, norm=norm, separable=separable) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = c
        for stage in stages:
            _init_convs(stage)
        # appended after the init loop: their zeroed last BN makes each start as the identity
        for stage, c, k in zip(stages, channels, blocks_per_stage):
            for _ in range(k):
                stage.append(identity_basic_block(c))
        self.stages = nn.ModuleList(stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        outs = []
        for s in self.stages:
            x = s(x)
            outs.append(x)
        return outs[self._first:]
