"""Image encoder F_i of MSSG + Img (Cheng et al. 2023, Sec. 3.4): a ResNet on the CAM_FRONT image.

The paper uses a pretrained ResNet-152; any of the torchvision depths can be built here with transformers'
``ResNetModel``. Pretrained weights are copied in by ``models.checkpoint.build_model``;
a fresh encoder is randomly initialised. On CPU the image is downscaled first (``input_scale``) and the
widths can be thinned (``width``), so a 1600x900 frame costs a few ms instead of seconds.

Keys (``model.image_encoder``):
- ``depth`` (18): 18 / 34 (basic blocks) or 50 / 101 / 152 (bottlenecks), torchvision layer counts.
- ``width`` (1.0): multiplier on the stem and stage widths (1.0 = the standard, pretrained-compatible ones).
- ``num_stages`` (4): how many of the four stages to run; the feature stride is ``4 * 2 ** (num_stages - 1)``.
- ``input_scale`` (1.0): the image is resized by this factor (bilinear, antialiased) before the encoder.
- ``out_channels`` (64): a 1x1 conv + BN + ReLU neck maps the last stage to this width.
- ``frozen`` (false): the ResNet keeps its weights and BN statistics (the neck still trains).
- ``pretrained`` (null): a local ``ResNetModel``/``ResNetForImageClassification`` folder, read by
  ``models.checkpoint.build_model``; null = random initialisation (logged loudly there).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from models.layout import channels_last_weight_
from models.registry import Registry

# depth -> (block type, blocks per stage, standard stage widths)
RESNET_DEPTHS = {
    18: ("basic", (2, 2, 2, 2), (64, 128, 256, 512)),
    34: ("basic", (3, 4, 6, 3), (64, 128, 256, 512)),
    50: ("bottleneck", (3, 4, 6, 3), (256, 512, 1024, 2048)),
    101: ("bottleneck", (3, 4, 23, 3), (256, 512, 1024, 2048)),
    152: ("bottleneck", (3, 8, 36, 3), (256, 512, 1024, 2048)),
}
STEM_WIDTH = 64
# ImageNet statistics the pretrained ResNets were trained with (images arrive as RGB in [0, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def resnet_config(depth: int = 18, width: float = 1.0, num_stages: int = 4):
    """A transformers ``ResNetConfig`` for a torchvision-depth ResNet, optionally thinner / truncated."""
    from transformers import ResNetConfig

    if depth not in RESNET_DEPTHS:
        raise ValueError(f"model.image_encoder.depth must be one of {sorted(RESNET_DEPTHS)}, got {depth!r}")
    if not 1 <= int(num_stages) <= 4:
        raise ValueError(f"model.image_encoder.num_stages must be 1..4, got {num_stages!r}")
    if not float(width) > 0:
        raise ValueError(f"model.image_encoder.width must be > 0, got {width!r}")
    layer_type, depths, hidden = RESNET_DEPTHS[depth]
    n = int(num_stages)
    # bottlenecks squeeze by 4 inside: keep every width a multiple of 4 so the squeeze is exact
    scaled = [max(8, int(round(h * width / 4)) * 4) for h in hidden[:n]]
    return ResNetConfig(num_channels=3, embedding_size=max(8, int(round(STEM_WIDTH * width))), hidden_sizes=scaled,
                        depths=list(depths[:n]), layer_type=layer_type, hidden_act="relu",
                        downsample_in_first_stage=False)


class ResNetImageEncoder(nn.Module):
    """(B, 3, H, W) RGB in [0, 1] -> (B, out_channels, ~H*s/stride, ~W*s/stride) features.

    Output pixel ``j`` is centred on input pixel ``j * stride`` of the resized image (every conv and the
    max-pool are 'same'-padded with odd kernels), which is what ``feature_intrinsics`` relies on.
    """

    def __init__(self, depth: int = 18, width: float = 1.0, num_stages: int = 4, input_scale: float = 1.0,
                 out_channels: int = 64, frozen: bool = False, pretrained=None):
        super().__init__()
        from transformers import ResNetModel

        if not 0 < float(input_scale) <= 4:
            raise ValueError(f"model.image_encoder.input_scale must be in (0, 4], got {input_scale!r}")
        self.depth, self.input_scale, self.frozen = int(depth), float(input_scale), bool(frozen)
        self.pretrained = pretrained  # a path, read by training.checkpoint; kept for the record only
        self.resnet_config = resnet_config(self.depth, width, num_stages)
        self.resnet = ResNetModel(self.resnet_config)
        self.stride = 4 * 2 ** (int(num_stages) - 1)
        self.neck = nn.Sequential(nn.Conv2d(self.resnet_config.hidden_sizes[-1], out_channels, 1, bias=False),
                                  nn.BatchNorm2d(out_channels, eps=1e-3), nn.ReLU())
        self.out_channels = int(out_channels)
        for module in self.modules():  # images reach it channels-last (models/inputs.py): models/layout.py
            if isinstance(module, nn.Conv2d) and module.kernel_size == (1, 1):
                channels_last_weight_(module)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if self.frozen:
            self.resnet.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.resnet.eval()  # frozen means frozen BN statistics too
        return self

    def resized_size(self, height: int, width: int) -> tuple[int, int]:
        return max(1, int(round(height * self.input_scale))), max(1, int(round(width * self.input_scale)))

    def normalized_input(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> the resized, ImageNet-normalised image the ResNet sees."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W) RGB in [0, 1], got {tuple(images.shape)}")
        x = images.float()
        if self.input_scale != 1.0:
            x = F.interpolate(x, size=self.resized_size(*x.shape[-2:]), mode="bilinear", align_corners=False,
                              antialias=self.input_scale < 1.0)
        return (x - self.mean) / self.std

    def encode(self, normalized: torch.Tensor) -> torch.Tensor:
        """The output of :meth:`normalized_input` -> features."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            x = self.resnet(pixel_values=normalized).last_hidden_state
        return self.neck(x)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.encode(self.normalized_input(images))

    def feature_intrinsics(self, intrinsics: torch.Tensor, image_size: tuple[int, int], stride=None) -> torch.Tensor:
        """(B, 3, 3) pinhole matrices of the input image -> those of the feature map (pixel centres at integers).

        The resize maps ``u`` to ``(u + 0.5) * r - 0.5`` (``align_corners=False``, ``r`` = resized / original
        size per axis); the encoder then maps resized ``u'`` to ``u' / stride``. ``stride=1`` gives the
        resized image's own pixels.
        """
        stride = self.stride if stride is None else stride
        height, width = image_size
        new_h, new_w = self.resized_size(height, width)
        rx, ry = new_w / width, new_h / height
        a = intrinsics.new_tensor([[rx / stride, 0.0, (0.5 * rx - 0.5) / stride],
                                   [0.0, ry / stride, (0.5 * ry - 0.5) / stride],
                                   [0.0, 0.0, 1.0]])
        return a @ intrinsics


IMAGE_ENCODERS = Registry("model.image_encoder", default="resnet")
IMAGE_ENCODERS.register("resnet", ResNetImageEncoder)


def build_image_encoder(cfg: dict) -> ResNetImageEncoder:
    return IMAGE_ENCODERS.build(cfg)
