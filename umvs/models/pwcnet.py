"""RGB2Flow: PWC-Net in ARFlow's "PWC-Lite" design (forward and backward optical flow).

U-MVS trains it without labels on the MVS dataset's (reference, source) pairs
(stage 0, :mod:`umvs.losses.flow_unsup`) and uses its flows in the flow-depth
consistency loss (Eq. 4-6). Coarse to fine from 1/64 to ``output_level`` (1/4): upsample
the flow, normalise both features (UFlow; ``normalize_features=False`` is ARFlow's
PWC-Lite), warp image 2's, correlate ``(2·4+1)² = 81`` displacements, and add the
residuals of the shared :class:`FlowEstimator` and :class:`ContextNetwork`.

Conventions:

* Images are ``(B, 3, H, W)`` in [0, 1], no mean subtracted.
* A flow ``(B, 2, h, w)`` holds ``(u, v)`` = (column, row) displacements **in pixels of
  its own resolution**. Pixel ``p`` of image 1 matches image 2 at ``p + flow_fw(p)``;
  ``flow_bw`` maps image 2 to image 1.
* Any ``H, W`` works: level ``l`` has ``ceil(H / 2^l)`` rows and its pixel ``i`` sits on
  full-resolution pixel ``2^l · i`` (:func:`upsample_flow` keeps that convention).
* Parameter names follow ARFlow's ``pwclite.py``, so its PWC-Lite state dicts should
  load with ``strict=True`` (strip ``module.``); load them with
  ``normalize_features=False``.
Example:
    >>> model = PWCLite(PWCLiteConfig())
    >>> out = model(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64))
    >>> [tuple(f.shape[-2:]) for f in out["flow_fw"]]
    [(64, 64), (32, 32), (16, 16), (8, 8), (4, 4)]
    >>> flow_fw, flow_bw = estimate_flow(model, torch.rand(2, 3, 48, 80), torch.rand(2, 3, 48, 80))
    >>> tuple(flow_fw.shape), tuple(flow_bw.shape)
    ((2, 2, 48, 80), (2, 2, 48, 80))
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from umvs.errors import ShapeError
from umvs.geometry import flow_warp
from umvs.models.config import PWCLiteConfig

#: LeakyReLU slope of every conv of PWC-Net (and ARFlow).
LEAKY_SLOPE = 0.1

#: Channels each decoded level's features are reduced to (1×1 convs) before the estimator.
REDUCED_CHANNELS = 32

#: Added to the variance in :func:`normalize_features` (constant features stay finite).
FEATURE_NORM_EPS = 1e-8


class PWCLite(nn.Module):
    """RGB2Flow network: forward (and backward) flow of an image pair.

    Both directions come from one batched pass over ``[image1; image2]``.
    """

    def __init__(self, config: PWCLiteConfig | None = None):
        super().__init__()
        config = PWCLiteConfig() if config is None else config
        self.config = config
        channels = config.pyramid_channels
        num_corr = (2 * config.search_range + 1) ** 2
        self.feature_pyramid_extractor = FeaturePyramid(channels)
        self.corr = Correlation(config.search_range)
        self.flow_estimators = FlowEstimator(num_corr + REDUCED_CHANNELS + 2)
        self.context_networks = ContextNetwork(self.flow_estimators.feat_dim + 2)
        decoded = channels[::-1][: config.output_level + 1]  # coarsest first
        self.conv_1x1 = nn.ModuleList([_conv(c, REDUCED_CHANNELS, kernel_size=1) for c in decoded])
        self.dropout = nn.Dropout2d(config.dropout) if config.dropout else nn.Identity()
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """ARFlow's initialisation: He-normal weights (fan-in), zero biases.

        Without normalisation layers, PyTorch's default init shrinks the signal per
        layer until coarse features no longer depend on the image.
        """
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, a=LEAKY_SLOPE, nonlinearity="leaky_relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def forward(self, image1: torch.Tensor, image2: torch.Tensor, with_backward: bool = True) -> dict[str, list[torch.Tensor]]:
        """Flows from ``image1 (B, 3, H, W)`` to ``image2 (B, 3, H, W)`` (and back).

        Returns:
            ``{"flow_fw": [...], "flow_bw": [...]}`` (``flow_bw`` only with
            ``with_backward``): lists of ``(B, 2, h_k, w_k)`` flows, finest first, each in
            pixels of its own resolution. With ``upsample`` the finest is
            ``(B, 2, H, W)`` and the others are at 1/2, 1/4, 1/8, 1/16; without, they are
            the decoded levels 1/4, 1/8, ..., 1/64.
        """
        _check_images(image1, image2)
        batch = image1.shape[0]
        pyramid = self.feature_pyramid_extractor(torch.cat([image1, image2]))  # coarsest first, (2B, C, h, w)
        if with_backward:
            source = pyramid  # [f1; f2]
            target = [torch.cat([f[batch:], f[:batch]]) for f in pyramid]  # [f2; f1]
        else:
            source = [f[:batch] for f in pyramid]
            target = [f[batch:] for f in pyramid]
        flows = self._decode(source, target)
        flows = self._to_output_resolution(flows, tuple(image1.shape[-2:]))
        if not with_backward:
            return {"flow_fw": flows}
        return {"flow_fw": [f[:batch] for f in flows], "flow_bw": [f[batch:] for f in flows]}

    def _decode(self, source: list[torch.Tensor], target: list[torch.Tensor]) -> list[torch.Tensor]:
        """Coarse-to-fine flow estimation; returns the flows of the decoded levels, finest first."""
        flows = []
        coarsest = source[0]
        flow = coarsest.new_zeros(coarsest.shape[0], 2, *coarsest.shape[-2:])
        for level, (feature1, feature2) in enumerate(zip(source, target)):
            matched1, matched2 = normalize_features(feature1, feature2) if self.config.normalize_features else (feature1, feature2)
            if level > 0:
                flow = upsample_flow(flow, 2, tuple(feature1.shape[-2:]))
                matched2 = flow_warp(matched2, flow)
            cost = F.leaky_relu(self.corr(matched1, matched2), LEAKY_SLOPE)
            evidence = self.dropout(torch.cat([cost, self.conv_1x1[level](feature1)], dim=1))
            features, residual = self.flow_estimators(torch.cat([evidence, flow], dim=1))
            flow = flow + residual
            flow = flow + self.context_networks(torch.cat([features, flow], dim=1))
            flows.append(flow)
            if level == self.config.output_level:
                break
        return flows[::-1]

    def _to_output_resolution(self, flows: list[torch.Tensor], image_size: tuple[int, ...]) -> list[torch.Tensor]:
        """With ``upsample``: the flow at stride ``output_stride · 2^k`` goes to stride ``2^k``."""
        if not self.config.upsample:
            return flows
        factor = self.config.output_stride
        sizes: list[tuple[int, ...]] = [image_size]  # sizes[k]: the size at stride 2^k
        for _ in range(len(self.config.pyramid_channels)):
            sizes.append(tuple(math.ceil(s / 2) for s in sizes[-1]))
        return [upsample_flow(flow, factor, sizes[k]) for k, flow in enumerate(flows)]


def estimate_flow(model: PWCLite, image1: torch.Tensor, image2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward and backward flow at full resolution, without gradients.

    Args:
        image1, image2: ``(B, 3, H, W)`` in [0, 1].

    Returns:
        ``(flow_fw, flow_bw)``, each ``(B, 2, H, W)`` in full-resolution pixels. The
        model runs in eval mode (restored afterwards).
    """
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            output = model(network_images(image1, model.config), network_images(image2, model.config), with_backward=True)
    finally:
        model.train(was_training)
    size = tuple(image1.shape[-2:])
    return full_resolution(output["flow_fw"][0], model.config, size), full_resolution(output["flow_bw"][0], model.config, size)


def network_size(size: tuple[int, ...], config: PWCLiteConfig) -> tuple[int, int]:
    """The ``(H, W)`` a :class:`PWCLite` with ``config`` runs at for images of ``size``."""
    height, width = size[-2:]
    return max(1, round(height * config.image_scale)), max(1, round(width * config.image_scale))


def network_images(images: torch.Tensor, config: PWCLiteConfig) -> torch.Tensor:
    """``images (N, 3, H, W)`` at :func:`network_size`: resized by ``image_scale``
    (antialiased bilinear), or as they are at 1."""
    size = network_size(tuple(images.shape[-2:]), config)
    if size == tuple(images.shape[-2:]):
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)


def full_resolution(flow: torch.Tensor, config: PWCLiteConfig, size: tuple[int, ...]) -> torch.Tensor:
    """The finest output flow of a :class:`PWCLite` with ``config`` at the image
    ``size``, in its pixels: the decoded 1/``output_stride`` flow upsampled to the
    network's input (:func:`network_size`; as it is with ``upsample``), then by
    ``1 / image_scale`` to ``size`` (:func:`upsample_flow`)."""
    size = tuple(size[-2:])
    net = network_size(size, config)
    if tuple(flow.shape[-2:]) != net:
        flow = upsample_flow(flow, config.output_stride, net)
    if net != size:
        flow = upsample_flow(flow, 1.0 / config.image_scale, size)
    return flow


def normalize_features(feature1: torch.Tensor, feature2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre and scale two ``(B, C, h, w)`` feature maps by the mean and standard
    deviation of both together, per batch item (over channels and pixels), as UFlow
    does before its cost volume. A shared scale keeps their correlation comparable
    across levels and training steps; zero (what :func:`~umvs.geometry.flow_warp` reads
    outside the image) becomes the mean feature.

    Example:
        >>> a, b = normalize_features(3 + 5 * torch.randn(2, 4, 8, 8), 3 + 5 * torch.randn(2, 4, 8, 8))
        >>> both = torch.cat([a, b], dim=1)
        >>> abs(float(both.mean())) < 1e-6, round(float(both.std()), 2)
        (True, 1.0)
    """
    both = torch.cat([feature1, feature2], dim=1)
    mean = both.mean(dim=(1, 2, 3), keepdim=True)
    std = both.var(dim=(1, 2, 3), unbiased=False, keepdim=True).add(FEATURE_NORM_EPS).sqrt()
    return (feature1 - mean) / std, (feature2 - mean) / std


def upsample_flow(flow: torch.Tensor, factor: float, size: tuple[int, ...]) -> torch.Tensor:
    """Upsample ``flow (B, 2, h, w)`` by ``factor`` to ``size = (H, W)``: the output at
    fine pixel ``x`` is ``factor ×`` the coarse flow bilinearly read at ``x / factor``
    (coarse pixel ``i`` sits on fine pixel ``factor · i``; clamped at the border).

    Example:
        >>> coarse = torch.zeros(1, 2, 2, 3); coarse[:, 0] = 1.5
        >>> upsample_flow(coarse, 4, (8, 12))[0, 0, 5, 7].item()
        6.0
    """
    height, width = size
    coarse_height, coarse_width = flow.shape[-2:]
    u = _unit(torch.arange(width, device=flow.device, dtype=flow.dtype) / factor, coarse_width)
    v = _unit(torch.arange(height, device=flow.device, dtype=flow.dtype) / factor, coarse_height)
    grid = torch.stack([u.expand(height, width), v[:, None].expand(height, width)], dim=-1)
    grid = grid.unsqueeze(0).expand(flow.shape[0], -1, -1, -1)
    return factor * F.grid_sample(flow, grid, mode="bilinear", padding_mode="border", align_corners=True)


# --------------------------------------------------------------------------- blocks


class FeaturePyramid(nn.Module):
    """Shared image encoder: per level a stride-2 3×3 conv and a 3×3 conv.

    ``forward(image (B, 3, H, W))`` returns the levels **coarsest first**, level ``l``
    (1-based) ``(B, channels[l-1], ceil(H/2^l), ceil(W/2^l))``.
    """

    def __init__(self, channels: tuple[int, ...]):
        super().__init__()
        inputs = (3,) + tuple(channels[:-1])
        self.convs = nn.ModuleList(
            nn.Sequential(_conv(c_in, c_out, stride=2), _conv(c_out, c_out)) for c_in, c_out in zip(inputs, channels)
        )

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        levels = []
        x = image
        for conv in self.convs:
            x = conv(x)
            levels.append(x)
        return levels[::-1]


class Correlation(nn.Module):
    """Cost volume: channel-mean dot products of ``feature1`` with ``feature2`` shifted
    by every displacement in ``[-r, r]²`` (zero outside), plain PyTorch.

    ``forward(feature1 (B, C, H, W), feature2 (B, C, H, W)) -> (B, (2r+1)², H, W)``;
    channel ``(dy + r)(2r + 1) + (dx + r)`` holds ``mean_c f1(p) · f2(p + (dx, dy))``
    (FlowNet's correlation layer, kernel 1, as ARFlow's CUDA package orders it).

    Example:
        >>> f = torch.ones(1, 4, 3, 3)
        >>> Correlation(1)(f, f)[0, :, 0, 0].tolist()  # the top-left pixel sees 4 in-image neighbours
        [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0]
    """

    def __init__(self, search_range: int):
        super().__init__()
        self.search_range = search_range

    def forward(self, feature1: torch.Tensor, feature2: torch.Tensor) -> torch.Tensor:
        r = self.search_range
        height, width = feature1.shape[-2:]
        padded = F.pad(feature2, [r, r, r, r])
        costs = [
            (feature1 * padded[:, :, dy : dy + height, dx : dx + width]).mean(dim=1, keepdim=True)
            for dy in range(2 * r + 1)
            for dx in range(2 * r + 1)
        ]
        return torch.cat(costs, dim=1)


class FlowEstimator(nn.Module):
    """PWC-Lite's reduced-dense flow estimator, shared by all levels.

    ``forward(x (B, ch_in, h, w)) -> (features (B, 32, h, w), flow residual (B, 2, h, w))``;
    each conv sees the outputs of the two before it.
    """

    feat_dim = 32

    def __init__(self, ch_in: int):
        super().__init__()
        self.conv1 = _conv(ch_in, 128)
        self.conv2 = _conv(128, 128)
        self.conv3 = _conv(128 + 128, 96)
        self.conv4 = _conv(128 + 96, 64)
        self.conv5 = _conv(96 + 64, self.feat_dim)
        self.predict_flow = _conv(64 + self.feat_dim, 2, relu=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x1 = self.conv1(x)
        x2 = self.conv2(x1)
        x3 = self.conv3(torch.cat([x1, x2], dim=1))
        x4 = self.conv4(torch.cat([x2, x3], dim=1))
        x5 = self.conv5(torch.cat([x3, x4], dim=1))
        return x5, self.predict_flow(torch.cat([x4, x5], dim=1))


class ContextNetwork(nn.Module):
    """Dilated convs (dilations 1, 2, 4, 8, 16, 1) refining the flow with a wide context.

    ``forward(x (B, 32 + 2, h, w)) -> flow residual (B, 2, h, w)``.
    """

    def __init__(self, ch_in: int):
        super().__init__()
        self.convs = nn.Sequential(
            _conv(ch_in, 128, dilation=1),
            _conv(128, 128, dilation=2),
            _conv(128, 128, dilation=4),
            _conv(128, 96, dilation=8),
            _conv(96, 64, dilation=16),
            _conv(64, 32, dilation=1),
            _conv(32, 2, relu=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x)


# --------------------------------------------------------------------------- helpers


def _conv(ch_in: int, ch_out: int, kernel_size: int = 3, stride: int = 1, dilation: int = 1, relu: bool = True) -> nn.Sequential:
    """Conv ("same" padding) + LeakyReLU(0.1), as an ``nn.Sequential`` (ARFlow's parameter names)."""
    layers: list[nn.Module] = [
        nn.Conv2d(ch_in, ch_out, kernel_size, stride=stride, dilation=dilation, padding=(kernel_size - 1) * dilation // 2)
    ]
    if relu:
        layers.append(nn.LeakyReLU(LEAKY_SLOPE, inplace=True))
    return nn.Sequential(*layers)


def _unit(coordinate: torch.Tensor, size: int) -> torch.Tensor:
    """Pixel coordinate → ``grid_sample``'s [-1, 1] (``align_corners=True``)."""
    if size == 1:
        return torch.zeros_like(coordinate)
    return coordinate * (2.0 / (size - 1)) - 1.0


def _check_images(image1: torch.Tensor, image2: torch.Tensor) -> None:
    if image1.dim() != 4 or image1.shape[1] != 3:
        raise ShapeError("image1", "(B, 3, H, W)", tuple(image1.shape))
    if tuple(image2.shape) != tuple(image1.shape):
        raise ShapeError("image2", f"the shape of image1 {tuple(image1.shape)}", tuple(image2.shape))
