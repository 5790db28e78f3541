"""Building blocks shared by the depth networks: conv+BN+ReLU blocks and the 3D U-Net
(``CostRegNet``) with its Monte-Carlo Dropout layers.

Attribute names follow the public implementations (MVSNet_pytorch, cascade-stereo) so
their checkpoints load with ``strict=True``; dropout layers have no state.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from umvs.errors import ShapeError, UMVSError
from umvs.geometry import homography_warp, relative_transform
from umvs.models.dropout import MCDropout

#: Photometric confidence sums this many probability bins around the regressed index.
CONFIDENCE_BINS = 4


class ConvBnReLU(nn.Module):
    """2-D convolution (no bias) → BatchNorm → ReLU; ``(B, Cin, H, W) → (B, Cout, H/s, W/s)``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)), inplace=True)


class ConvBn(nn.Module):
    """2-D convolution (no bias) → BatchNorm, no activation (a residual's last layer)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.conv(x))


class ConvBnReLU3D(nn.Module):
    """3-D convolution (no bias) → BatchNorm → ReLU; ``(B, Cin, D, H, W) → (B, Cout, D/s, H/s, W/s)``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, pad: int = 1):
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)), inplace=True)


class DeconvBnReLU3D(nn.Module):
    """Stride-2 3-D transposed convolution → BatchNorm → ReLU (cascade-stereo's
    ``Deconv3d``: attributes ``.conv``/``.bn``); doubles ``D, H, W``."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = _upsampling_deconv(in_channels, out_channels)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)), inplace=True)


def deconv_bn_relu_3d_sequential(in_channels: int, out_channels: int) -> nn.Sequential:
    """The same block as MVSNet_pytorch writes it: ``Sequential(deconv, BN, ReLU)``."""
    return nn.Sequential(
        _upsampling_deconv(in_channels, out_channels),
        nn.BatchNorm3d(out_channels),
        nn.ReLU(inplace=True),
    )


class CostRegNet(nn.Module):
    """The 3D U-Net that regularises the cost volume, with MC-Dropout (the paper's
    table "modified 3D U-Net in MVSNet").

    ========  ======================  ==============
    name      layer                   output
    ========  ======================  ==============
    conv0     ConvBR 3, s1, F=b       D   × H   × W
    conv1/2   ConvBR s2 / s1, F=2b    D/2 × H/2 × W/2
    conv3/4   ConvBR s2 / s1, F=4b    D/4 × H/4 × W/4
    (drop4)   optional, authors' code after conv4; its output also feeds Shortcut_8
    conv5/6   ConvBR s2 / s1, F=8b    D/8 × H/8 × W/8
    drop6     Dropout (Drop_6)
    conv7     DeConvBR s2, F=4b       D/4, then Drop_7, + conv4 (Shortcut_8)
    conv9     DeConvBR s2, F=2b       D/2, + conv2 (Shortcut_10)
    conv11    DeConvBR s2, F=b        D,   + conv0 (Shortcut_12)
    prob      Conv 3, F=1             D   × H   × W (Conv_13)
    ========  ======================  ==============

    Split at its first dropout layer so MC sampling computes the deterministic part
    once: ``forward(x) == head(trunk(x))``; :meth:`head` returns batch
    ``num_samples * B``, sample-major (sample ``t`` is rows ``t*B:(t+1)*B``).

    Args:
        base_channels: ``b`` above (8 in both public networks).
        dropout_rate: rate of Drop_6/Drop_7 (and drop4); ``None`` builds no dropout
            layers (CasMVSNet's stages 2 and 3).
        extra_dropout_quarter: add the authors' extra dropout after conv4.
        sequential_deconv: MVSNet_pytorch's ``Sequential`` deconvolutions (True) or
            cascade-stereo's ``.conv/.bn`` modules (False).
        prob_bias: MVSNet_pytorch: True, cascade-stereo: False.

    Shapes: ``(B, in_channels, D, H, W) → (B, 1, D, H, W)``, ``D, H, W`` divisible by 8.
    """

    def __init__(
        self,
        in_channels: int = 32,
        base_channels: int = 8,
        *,
        dropout_rate: float | None = 0.5,
        extra_dropout_quarter: bool = False,
        sequential_deconv: bool = True,
        prob_bias: bool = True,
    ):
        super().__init__()
        b = base_channels
        self.conv0 = ConvBnReLU3D(in_channels, b)
        self.conv1 = ConvBnReLU3D(b, 2 * b, stride=2)
        self.conv2 = ConvBnReLU3D(2 * b, 2 * b)
        self.conv3 = ConvBnReLU3D(2 * b, 4 * b, stride=2)
        self.conv4 = ConvBnReLU3D(4 * b, 4 * b)
        self.conv5 = ConvBnReLU3D(4 * b, 8 * b, stride=2)
        self.conv6 = ConvBnReLU3D(8 * b, 8 * b)
        deconv = deconv_bn_relu_3d_sequential if sequential_deconv else DeconvBnReLU3D
        self.conv7 = deconv(8 * b, 4 * b)
        self.conv9 = deconv(4 * b, 2 * b)
        self.conv11 = deconv(2 * b, b)
        self.prob = nn.Conv3d(b, 1, 3, stride=1, padding=1, bias=prob_bias)

        self.drop4 = MCDropout(dropout_rate) if dropout_rate is not None and extra_dropout_quarter else None
        self.drop6 = MCDropout(dropout_rate) if dropout_rate is not None else None
        self.drop7 = MCDropout(dropout_rate) if dropout_rate is not None else None

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(volume))

    def trunk(self, volume: torch.Tensor) -> dict[str, torch.Tensor]:
        """Conv_0 .. Conv_6 (or .. Conv_4 when drop4 exists): the deterministic part."""
        conv0 = self.conv0(preferred_layout(volume))
        conv2 = self.conv2(self.conv1(conv0))
        conv4 = self.conv4(self.conv3(conv2))
        state = {"conv0": conv0, "conv2": conv2, "conv4": conv4}
        if self.drop4 is None:
            state["conv6"] = self.conv6(self.conv5(conv4))
        return state

    def head(self, state: dict[str, torch.Tensor], num_samples: int = 1) -> torch.Tensor:
        """Everything from the first dropout layer on, for ``num_samples`` samples.

        Returns:
            ``(num_samples * B, 1, D, H, W)`` unnormalised scores (the cost).
        """
        if self.drop4 is not None:
            conv4 = self.drop4(preferred_layout(repeat_samples(state["conv4"], num_samples)))
            bottleneck = self.conv6(self.conv5(conv4))
        else:
            conv4 = state["conv4"]
            bottleneck = preferred_layout(repeat_samples(state["conv6"], num_samples))
        x = _dropout(self.drop6, bottleneck)  # Drop_6
        x = add_shared(_dropout(self.drop7, self.conv7(x)), conv4)  # Drop_7, Shortcut_8
        x = add_shared(self.conv9(x), state["conv2"])  # Shortcut_10
        x = add_shared(self.conv11(x), state["conv0"])  # Shortcut_12
        return self.prob(x)  # Conv_13

    def dropout_layers(self) -> list[MCDropout]:
        """The MC-Dropout layers, in the order the data meets them."""
        return [layer for layer in (self.drop4, self.drop6, self.drop7) if layer is not None]


def repeat_samples(x: torch.Tensor, num_samples: int) -> torch.Tensor:
    """``(B, ...) → (num_samples * B, ...)``, sample-major, keeping ``x``'s memory layout.

    Example:
        >>> repeat_samples(torch.tensor([[1.0], [2.0]]), 2).flatten().tolist()
        [1.0, 2.0, 1.0, 2.0]
    """
    if num_samples == 1:
        return x
    return torch.cat([x] * num_samples)


def preferred_layout(volume: torch.Tensor) -> torch.Tensor:
    """Channels-last (NDHWC) on the CPU, where oneDNN runs 3-D (de)convolutions
    faster; unchanged elsewhere."""
    if volume.device.type == "cpu" and volume.dim() == 5:
        return volume.contiguous(memory_format=torch.channels_last_3d)
    return volume


def add_shared(x: torch.Tensor, shared: torch.Tensor) -> torch.Tensor:
    """``x (S*B, ...) + shared (B, ...)`` broadcast over the ``S`` stacked samples,
    without materialising ``S`` copies of ``shared``.

    Example:
        >>> add_shared(torch.zeros(4, 1), torch.tensor([[1.0], [2.0]])).flatten().tolist()
        [1.0, 2.0, 1.0, 2.0]
    """
    if x.shape[0] == shared.shape[0]:
        return x + shared
    num_samples = x.shape[0] // shared.shape[0]
    return (x.reshape(num_samples, *shared.shape) + shared).reshape(x.shape)


# --------------------------------------------------------------------------- plane-sweep MVS pieces


def check_mvs_inputs(
    images: torch.Tensor,
    K: torch.Tensor,
    world_to_cam: torch.Tensor,
    depth_values: torch.Tensor,
    *,
    stride: int,
    depth_multiple: int = 1,
) -> tuple[int, int, int, int, int]:
    """Check the shapes of a network's inputs (reads no values).

    Args:
        images: ``(B, V, 3, H, W)``, view 0 the reference, ``V >= 2``.
        K: ``(B, V, 3, 3)`` at image resolution.
        world_to_cam: ``(B, V, 4, 4)``.
        depth_values: ``(B, D)``.
        stride: ``H`` and ``W`` must be multiples of it.
        depth_multiple: ``D`` must be a multiple of it.

    Returns:
        ``(B, V, H, W, D)``.

    Raises:
        ShapeError: naming the offending input and the expected shape.
    """
    if images.dim() != 5 or images.shape[2] != 3 or images.shape[1] < 2:
        raise ShapeError("images", "(B, V, 3, H, W) with V >= 2 views", tuple(images.shape))
    batch, views, _, height, width = images.shape
    if height % stride or width % stride:
        raise ShapeError("images", f"(B, V, 3, H, W) with H and W divisible by {stride} (the network's stride)", tuple(images.shape))
    if tuple(K.shape) != (batch, views, 3, 3):
        raise ShapeError("K", f"(B={batch}, V={views}, 3, 3), one per image", tuple(K.shape))
    if tuple(world_to_cam.shape) != (batch, views, 4, 4):
        raise ShapeError("world_to_cam", f"(B={batch}, V={views}, 4, 4), one per image", tuple(world_to_cam.shape))
    if depth_values.dim() != 2 or depth_values.shape[0] != batch or depth_values.shape[1] < 2:
        raise ShapeError("depth_values", f"(B={batch}, D) with D >= 2", tuple(depth_values.shape))
    num_depths = depth_values.shape[1]
    if num_depths % depth_multiple:
        raise ShapeError(
            "depth_values", f"(B, D) with D divisible by {depth_multiple} (the 3D U-Net halves D three times)", tuple(depth_values.shape)
        )
    return batch, views, height, width, num_depths


def validate_depth_values(depth_values: torch.Tensor) -> None:
    """Raise :class:`DepthHypothesesError` unless every row of ``depth_values (B, D)``
    is positive and strictly increasing. Reads the values (one device sync), which is
    why networks call it only when their config's ``validate_inputs`` is on."""
    steps = depth_values[:, 1:] - depth_values[:, :-1]
    bad = (steps <= 0).any(dim=1) | (depth_values[:, 0] <= 0) | ~torch.isfinite(depth_values).all(dim=1)
    if bool(bad.any()):
        rows = bad.nonzero().flatten().tolist()
        raise DepthHypothesesError(rows, depth_values[rows[0]].tolist())


class DepthHypothesesError(UMVSError, ValueError):
    """Depth hypotheses that are not positive and strictly increasing."""

    def __init__(self, rows: list[int], first_bad_row: list[float]):
        self.rows = rows
        self.first_bad_row = first_bad_row
        preview = ", ".join(f"{value:g}" for value in first_bad_row[:6]) + (", ..." if len(first_bad_row) > 6 else "")
        super().__init__(
            f"depth_values: expected positive, strictly increasing hypotheses in every row, rows {rows} are not (row {rows[0]}: {preview})"
        )

    def __reduce__(self):
        return (type(self), (self.rows, self.first_bad_row))


def variance_volume(
    ref_feature: torch.Tensor,
    src_features: list[torch.Tensor],
    K_ref: torch.Tensor,
    K_src: list[torch.Tensor],
    ref_to_src: list[torch.Tensor],
    depth_hypotheses: torch.Tensor,
) -> torch.Tensor:
    """MVSNet's variance cost volume over ``V = 1 + len(src_features)`` views,
    ``C = mean(F_i²) - mean(F_i)²`` with sources plane-swept into the reference view.

    Args:
        ref_feature: ``(B, C, H, W)``; ``src_features``: ``V-1`` of the same shape.
        K_ref: ``(B, 3, 3)`` at the features' resolution; ``K_src`` likewise per view.
        ref_to_src: ``V-1`` tensors ``(B, 4, 4)``.
        depth_hypotheses: ``(B, D)`` planes or ``(B, D, H, W)`` per pixel.

    Returns:
        ``(B, C, D, H, W)``, built with autocast off (float16 pixel coordinates would
        be off by up to half a pixel at 640 px).
    """
    num_views = 1 + len(src_features)
    num_depths = depth_hypotheses.shape[1]
    with torch.autocast(device_type=ref_feature.device.type, enabled=False):
        ref_feature = _full_precision(ref_feature)
        in_place = not torch.is_grad_enabled()
        batch, channels, height, width = ref_feature.shape
        volume_sum = ref_feature.unsqueeze(2).expand(batch, channels, num_depths, height, width).clone()
        volume_sq_sum = volume_sum**2
        for feature, K_j, transform in zip(src_features, K_src, ref_to_src):
            warped = homography_warp(_full_precision(feature), K_ref, K_j, transform, depth_hypotheses)
            if in_place:
                volume_sum += warped
                volume_sq_sum += warped.pow_(2)
            else:
                volume_sum = volume_sum + warped
                volume_sq_sum = volume_sq_sum + warped**2
            del warped
        if in_place:
            return volume_sq_sum.div_(num_views).sub_(volume_sum.div_(num_views).pow_(2))
        return volume_sq_sum / num_views - (volume_sum / num_views) ** 2


def reference_to_source(world_to_cam: torch.Tensor) -> torch.Tensor:
    """``ref_to_src`` of every source view, ``(B, V, 4, 4) → (B, V-1, 4, 4)``, with
    autocast off (float16 would round large translations)."""
    with torch.autocast(device_type=world_to_cam.device.type, enabled=False):
        world_to_cam = _full_precision(world_to_cam)
        return relative_transform(world_to_cam[:, :1], world_to_cam[:, 1:])


def depth_regression(prob_volume: torch.Tensor, depth_values: torch.Tensor) -> torch.Tensor:
    """Soft-argmin: the expected depth ``Σ_d P(d) · d`` under the probability volume.

    Args:
        prob_volume: ``(B, D, H, W)``, summing to 1 over ``D``.
        depth_values: ``(B, D)`` or ``(B, D, H, W)``.

    Returns:
        ``(B, H, W)`` in full precision (autocast off).

    Example:
        >>> prob = torch.zeros(1, 4, 1, 1); prob[0, 2] = 1.0
        >>> depth_regression(prob, torch.tensor([[1.0, 2.0, 3.0, 4.0]])).flatten().tolist()
        [3.0]
    """
    with torch.autocast(device_type=prob_volume.device.type, enabled=False):
        prob_volume, depth_values = _full_precision(prob_volume), _full_precision(depth_values)
        if depth_values.dim() == 2:
            return torch.einsum("bd,bdhw->bhw", depth_values.to(prob_volume.dtype), prob_volume)
        return (prob_volume * depth_values).sum(dim=1)


def photometric_confidence(prob_volume: torch.Tensor) -> torch.Tensor:
    """MVSNet's photometric confidence: the probability mass of bins ``i-1 .. i+2``
    (those inside the volume) around ``i = floor(Σ_d P(d) · d_index)``.

    Args:
        prob_volume: ``(B, D, H, W)``.

    Returns:
        ``(B, H, W)`` in ``[0, 1]``, without autograd.

    Example:
        >>> prob = torch.zeros(1, 8, 1, 1); prob[0, 3:5] = 0.5
        >>> photometric_confidence(prob).flatten().tolist()
        [1.0]
    """
    with torch.no_grad():
        batch, num_depths = prob_volume.shape[:2]
        bin_indices = torch.arange(num_depths, device=prob_volume.device, dtype=prob_volume.dtype)
        index = depth_regression(prob_volume, bin_indices.expand(batch, -1)).long().clamp(0, num_depths - 1)
        offsets = torch.arange(-1, CONFIDENCE_BINS - 1, device=prob_volume.device).reshape(1, -1, 1, 1)
        bins = index.unsqueeze(1) + offsets  # (B, 4, H, W): i-1 .. i+2
        inside = (bins >= 0) & (bins < num_depths)
        mass = prob_volume.gather(1, bins.clamp(0, num_depths - 1)) * inside
        return mass.sum(dim=1)


def resize_image(image: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
    """``(B, C, H, W)`` resized to ``size = (h, w)``: area averaging when shrinking by
    an integer factor (no aliasing), bilinear otherwise; unchanged when equal."""
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    height, width = image.shape[-2:]
    if height % size[0] == 0 and width % size[1] == 0:
        return F.interpolate(image, size=size, mode="area")
    return F.interpolate(image, size=size, mode="bilinear", align_corners=False)


# --------------------------------------------------------------------------- helpers


def _upsampling_deconv(in_channels: int, out_channels: int) -> nn.ConvTranspose3d:
    return nn.ConvTranspose3d(in_channels, out_channels, kernel_size=3, stride=2, padding=1, output_padding=1, bias=False)


def _dropout(layer: MCDropout | None, x: torch.Tensor) -> torch.Tensor:
    return x if layer is None else layer(x)


def _full_precision(x: torch.Tensor) -> torch.Tensor:
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x
