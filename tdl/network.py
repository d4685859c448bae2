"""The TDL network: time-sensitive dual-resolution learning (paper Sec. 3.2-3.3).

A SlowFast-R50 (Feichtenhofer et al. 2019, the paper's ref. [25]) adapted to regress one
force: a scene pathway (SlowFast's Slow) sees few frames with many channels, an action
pathway (SlowFast's Fast) sees many frames with few channels, lateral connections carry
action features into the scene pathway, and a dropout + linear + sigmoid head predicts the
normalised force of the clip's last frame.

Notation (docs/architecture.md, "Notation"): ``alpha`` is the scene-pathway frame interval
(SlowFast's tau), ``beta`` the frame-rate ratio of the two pathways and the lateral stride
(SlowFast's alpha), ``gamma`` the action/scene channel ratio (SlowFast's 1/beta).

What the paper leaves open, and what this module chooses:

- Block layout, kernel sizes, strides and widths: those of SlowFast-R50 as the reference
  implementation (pytorchvideo ``create_slowfast``) builds them; the parameter count
  matches it exactly (33,560,521 for ``tdl_full``, 8,409,701 for ``tdl_simplified`` with
  one output, T=32, 112x112).
- The spatial stride of a bottleneck sits on its 1x3x3 conv (pytorchvideo), not on the
  first 1x1 conv (original Caffe2 ResNet).
- Lateral connection: 5x1x1 kernel as the paper (Sec. 3.2.2) and the SlowFast paper
  state; the released SlowFast configurations use 7x1x1. ``lateral_kernel`` changes it.
- Head: global average pooling of each pathway over (T, H, W), concatenation, dropout 0.5
  (SlowFast's rate; the paper gives none), Linear(-> 1) with bias, sigmoid (Sec. 3.3).
- BatchNorm: PyTorch's defaults, eps 1e-5 and momentum 0.1 (as pytorchvideo).
- Weight init (ResNet style, as PySlowFast / pytorchvideo; ``bench.contract``'s
  ``initialise_weights``, shared by every model): convolutions Kaiming-normal (fan_out, ReLU
  gain), BatchNorm weight 1 and bias 0, except the last BatchNorm of each bottleneck, whose
  weight starts at 0 so every residual block starts as the identity
  (``zero_init_residual``); the linear layer N(0, 0.01) with bias 0, so an untrained
  network predicts 0.5 everywhere.
- ``tdl_simplified`` halves every channel count (Sec. 3.2.2): stem 32, inner widths
  32/64/128/256 on the scene pathway; the action pathway follows through ``gamma``.
- ``width`` multiplies every channel count for reduced-scale profiles: each layer's
  published width (the action pathway's already times ``gamma``) is rounded and kept at
  no fewer than min(published, 8) channels (``bench.contract``'s ``scale_channels``, as in
  every model).
- Arguments are checked as every model's are (docs/architecture.md, "The model contract"):
  a ValueError naming the model and the argument, a wrong type before a wrong range.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn

from bench.contract import (
    FinalNorm,
    check_choice,
    check_model_arguments,
    check_positive_int,
    check_positive_ints,
    check_positive_number,
    initialise_weights,
    ratio_channels,
    reduced_extent,
    scale_channels,
)
from bench.registry import register_model

PATHWAYS = ("both", "scene", "action")
#: Where each pathway's sampling is anchored in the window: "start" is the paper's Eq. 4-5
#: (first frame of the window), "end" aligns each pathway's last frame with the labelled
#: (last) frame of the window.
ANCHORS = ("start", "end")


def pathway_indices(
    window: int, alpha: int, beta: int, anchor: str = "start"
) -> tuple[list[int], list[int]]:
    """Frame indices (0-based) each pathway takes from a window, paper Eq. 4-5.

    Eq. 4 (scene pathway): frames 1, 1 + alpha, ..., 1 + window - alpha (1-based), i.e.
    ``window / alpha`` frames. Eq. 5 (action pathway): every ``alpha / beta`` frames, i.e.
    ``window * beta / alpha`` frames. Raises ValueError, naming the clashing numbers, when
    a pathway would get no frame or the sampling is not uniform over the window.

    >>> pathway_indices(32, 16, 8)
    ([0, 16], [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30])

    Eq. 4-5 start at the window's first frame, so with window 32 and alpha 16 the scene
    pathway's newest frame is 15 frames older than the labelled one. ``anchor="end"`` shifts
    each pathway so that its last frame is the window's last frame:

    >>> pathway_indices(32, 16, 8, anchor="end")
    ([15, 31], [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31])
    """
    if anchor not in ANCHORS:
        raise ValueError(f"anchor must be one of {ANCHORS}, got {anchor!r}")
    for name, value in (("window", window), ("alpha", alpha), ("beta", beta)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if alpha % beta != 0:
        raise ValueError(
            f"alpha/beta = {alpha}/{beta} is not a whole number: the action pathway "
            f"samples every alpha/beta frames (Eq. 5)"
        )
    action_interval = alpha // beta
    if action_interval > window:
        raise ValueError(
            f"the action pathway gets no frame: alpha/beta = {alpha}/{beta} = "
            f"{action_interval} > window = {window}"
        )
    if alpha > window:
        raise ValueError(f"the scene pathway gets no frame: alpha = {alpha} > window = {window}")
    if window % action_interval != 0:
        raise ValueError(
            f"window = {window} is not a multiple of alpha/beta = {alpha}/{beta} = "
            f"{action_interval} (Eq. 5 samples the window uniformly)"
        )
    if window % alpha != 0:
        raise ValueError(
            f"window = {window} is not a multiple of alpha = {alpha} (Eq. 4 samples the "
            f"window uniformly)"
        )
    scene_start, action_start = (alpha - 1, action_interval - 1) if anchor == "end" else (0, 0)
    return (
        list(range(scene_start, window, alpha)),
        list(range(action_start, window, action_interval)),
    )


class Stem(nn.Sequential):
    """Conv3d (stride 1x2x2, 'same' padding), BatchNorm, ReLU, MaxPool 1x3x3 stride 1x2x2."""

    def __init__(self, in_channels: int, out_channels: int, kernel: Sequence[int]) -> None:
        super().__init__()
        self.conv = nn.Conv3d(
            in_channels,
            out_channels,
            kernel_size=tuple(kernel),
            stride=(1, 2, 2),
            padding=tuple(k // 2 for k in kernel),
            bias=False,
        )
        self.norm = nn.BatchNorm3d(out_channels)
        self.act = nn.ReLU(inplace=True)
        self.pool = nn.MaxPool3d(kernel_size=(1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1))


class Bottleneck(nn.Module):
    """ResNet bottleneck: Tx1x1 conv, 1x3x3 conv (spatial stride here), 1x1x1 conv, + shortcut.

    The shortcut is a strided 1x1x1 conv with BatchNorm when the channel count or the
    resolution changes, or `project` asks for one (a stage's first block, which changes the
    channel count in the published network even where a reduced width leaves it equal), the
    identity otherwise. No temporal stride anywhere (SlowFast).
    """

    def __init__(
        self,
        in_channels: int,
        inner_channels: int,
        out_channels: int,
        temporal_kernel: int,
        spatial_stride: int,
        project: bool = False,
    ) -> None:
        super().__init__()
        self.conv_a = nn.Conv3d(
            in_channels,
            inner_channels,
            kernel_size=(temporal_kernel, 1, 1),
            padding=(temporal_kernel // 2, 0, 0),
            bias=False,
        )
        self.norm_a = nn.BatchNorm3d(inner_channels)
        self.conv_b = nn.Conv3d(
            inner_channels,
            inner_channels,
            kernel_size=(1, 3, 3),
            stride=(1, spatial_stride, spatial_stride),
            padding=(0, 1, 1),
            bias=False,
        )
        self.norm_b = nn.BatchNorm3d(inner_channels)
        self.conv_c = nn.Conv3d(inner_channels, out_channels, kernel_size=1, bias=False)
        self.norm_c = nn.BatchNorm3d(out_channels)
        self.act = nn.ReLU(inplace=True)
        self.shortcut: nn.Module
        if project or in_channels != out_channels or spatial_stride != 1:
            self.shortcut = nn.Sequential(
                nn.Conv3d(
                    in_channels,
                    out_channels,
                    kernel_size=1,
                    stride=(1, spatial_stride, spatial_stride),
                    bias=False,
                ),
                nn.BatchNorm3d(out_channels),
            )
        else:
            self.shortcut = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        residual = self.act(self.norm_a(self.conv_a(x)))
        residual = self.act(self.norm_b(self.conv_b(residual)))
        residual = self.norm_c(self.conv_c(residual))
        return self.act(self.shortcut(x) + residual)


class ResStage(nn.Sequential):
    """``depth`` bottlenecks; the first changes channels and resolution (and projects its
    shortcut, as in the published network, at any width), the rest keep them."""

    def __init__(
        self,
        depth: int,
        in_channels: int,
        inner_channels: int,
        out_channels: int,
        temporal_kernel: int,
        spatial_stride: int,
    ) -> None:
        super().__init__(
            *(
                Bottleneck(
                    in_channels if index == 0 else out_channels,
                    inner_channels,
                    out_channels,
                    temporal_kernel,
                    spatial_stride if index == 0 else 1,
                    project=index == 0,
                )
                for index in range(depth)
            )
        )


class Lateral(nn.Module):
    """Lateral connection (Sec. 3.2.2): time-strided Conv3d on action features, BN, ReLU.

    Its output has the scene pathway's frame count and is concatenated onto the scene
    features by the network. `offset` action frames are skipped first, so that with
    ``anchor="end"`` the conv's centres fall on the action frames that coincide with scene
    frames (the paper's anchor "start" needs none: frame 0 is shared).
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel: int, stride: int, offset: int = 0
    ) -> None:
        super().__init__()
        self.offset = offset
        self.conv = nn.Conv3d(
            in_channels,
            out_channels,
            kernel_size=(kernel, 1, 1),
            stride=(stride, 1, 1),
            padding=(kernel // 2, 0, 0),
            bias=False,
        )
        self.norm = nn.BatchNorm3d(out_channels)
        self.act = nn.ReLU(inplace=True)

    def forward(self, action_features: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(action_features[:, :, self.offset :])))


class TDLNetwork(nn.Module):
    """The dual-pathway network (paper Fig. 1, Sec. 3.2-3.3); build it with `create_tdl` (or
    the registered factories), whose arguments name every setting drawn here::

                         clip (B, 3, window, H, W)
                    Eq. 4 ↙                     ↘ Eq. 5
        scene frames: every alpha           action frames: every alpha/beta
        (window/alpha frames)               (window*beta/alpha frames)
                  ↓                                   ↓
        stem 1x7x7, C=64, maxpool           stem 5x7x7, C=64*gamma, maxpool
                  ↓ ⭠──────── lateral ─────────────── ↓
        res2 (x3) 1x1x1, 64 → 256           res2 (x3) 3x1x1, (64 → 256)*gamma
                  ↓ ⭠──────── lateral ─────────────── ↓
        res3 (x4) 1x1x1, 128 → 512, /2      res3 (x4) 3x1x1, (128 → 512)*gamma, /2
                  ↓ ⭠──────── lateral ─────────────── ↓
        res4 (x6) 3x1x1, 256 → 1024, /2     res4 (x6) 3x1x1, (256 → 1024)*gamma, /2
                  ↓ ⭠──────── lateral ─────────────── ↓
        res5 (x3) 3x1x1, 512 → 2048, /2     res5 (x3) 3x1x1, (512 → 2048)*gamma, /2
                  ↓                                   ↓
            global avg pool                     global avg pool
                  └──────────── concat ───────────────┘
                      dropout → Linear(→ 1) → sigmoid → (B,)

    Stage rows give the temporal kernel of each block's first conv and inner → output
    channels (scene pathway at width 1.0); "/2" is the spatial stride of the stage's first
    block. A lateral is Conv3d(C_action → lateral_ratio*gamma*C_scene, lateral_kernel x1x1,
    stride (lateral_stride or beta), 1, 1) + BN + ReLU, concatenated onto the scene features,
    so the next scene stage takes C_scene * (1 + lateral_ratio*gamma) channels.

    ``forward(clip)`` takes ``(B, C, window, H, W)`` and returns ``(B,)`` in (0, 1).
    Either pathway may be absent (``pathways="scene"`` or ``"action"``), and then so are
    the laterals.
    """

    def __init__(
        self,
        *,
        window: int,
        alpha: int,
        beta: int,
        in_channels: int,
        scene_stem: Stem | None,
        action_stem: Stem | None,
        scene_stages: Sequence[ResStage] | None,
        action_stages: Sequence[ResStage] | None,
        laterals: Sequence[Lateral] | None,
        head_features: int,
        dropout: float,
        anchor: str = "start",
    ) -> None:
        super().__init__()
        self.window = window
        self.in_channels = in_channels
        self.scene_interval = alpha
        self.action_interval = alpha // beta
        # First sampled frame of each pathway (Eq. 4-5: 0; anchor "end": interval - 1).
        self.scene_offset = alpha - 1 if anchor == "end" else 0
        self.action_offset = alpha // beta - 1 if anchor == "end" else 0
        self.scene_stem = scene_stem
        self.action_stem = action_stem
        self.scene_stages = nn.ModuleList(scene_stages) if scene_stages is not None else None
        self.action_stages = nn.ModuleList(action_stages) if action_stages is not None else None
        self.laterals = nn.ModuleList(laterals) if laterals is not None else None
        self.dropout = nn.Dropout(dropout)
        self.proj = nn.Linear(head_features, 1)

    @property
    def frames_read(self) -> tuple[int, ...]:
        """The window positions the pathways sample (Eq. 4-5; `bench.contract.frames_read`):
        the recipe prepares no other frame."""
        scene = range(self.scene_offset, self.window, self.scene_interval)
        action = range(self.action_offset, self.window, self.action_interval)
        taken = set(scene if self.scene_stem is not None else ())
        taken |= set(action if self.action_stem is not None else ())
        return tuple(sorted(taken))

    def sample_pathways(self, clip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Dual-resolution sampling, Eq. 4-5: (scene frames, action frames), as strided views."""
        if clip.dim() != 5 or clip.shape[1] != self.in_channels or clip.shape[2] != self.window:
            raise ValueError(
                f"clip must have shape (B, {self.in_channels}, window={self.window}, H, W), "
                f"got {tuple(clip.shape)}"
            )
        return (
            clip[:, :, self.scene_offset :: self.scene_interval],
            clip[:, :, self.action_offset :: self.action_interval],
        )

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        scene_frames, action_frames = self.sample_pathways(clip)
        pooled = []
        scene = self.scene_stem(scene_frames) if self.scene_stem is not None else None
        action = self.action_stem(action_frames) if self.action_stem is not None else None
        if self.scene_stages is not None:
            for index, stage in enumerate(self.scene_stages):
                if self.laterals is not None:
                    scene = torch.cat([scene, self.laterals[index](action)], dim=1)
                scene = stage(scene)
                if self.action_stages is not None:
                    action = self.action_stages[index](action)
            pooled.append(scene.mean(dim=(2, 3, 4)))
        elif self.action_stages is not None:
            for stage in self.action_stages:
                action = stage(action)
        if action is not None:
            pooled.append(action.mean(dim=(2, 3, 4)))
        features = torch.cat(pooled, dim=1)
        return torch.sigmoid(self.proj(self.dropout(features))).squeeze(1)


# The residual block of both pathways and its last norm, zeroed at initialisation.
RESIDUAL_BLOCKS: dict[type[nn.Module], FinalNorm] = {Bottleneck: "norm_c"}


@dataclass(frozen=True)
class PathwaySettings:
    """One pathway's settings, as pytorchvideo's ``create_slowfast`` takes one entry per
    pathway in each of its lists: the stem, then per stage (res2..res5) the depth, spatial
    stride, temporal kernel, inner and output channels, and the channels a lateral
    concatenates onto the stage's input (the scene pathway's, when both pathways run)."""

    name: str
    stem_kernel: tuple[int, ...]
    stem_channels: int
    depths: tuple[int, ...]
    spatial_strides: tuple[int, ...]
    temporal_kernels: tuple[int, ...]
    inner_channels: tuple[int, ...]
    out_channels: tuple[int, ...]
    lateral_channels: tuple[int, ...] = (0, 0, 0, 0)

    @property
    def stage_in_channels(self) -> tuple[int, ...]:
        """What each stage reads: the stem's or the previous stage's output, plus a lateral's."""
        own = (self.stem_channels, *self.out_channels[:-1])
        return tuple(c + extra for c, extra in zip(own, self.lateral_channels))


def pathway_settings(args: Mapping[str, Any]) -> list[PathwaySettings]:
    """The settings of the pathways that ``args["pathways"]`` names, scene first, from
    `create_tdl`'s checked arguments: the action pathway has the scene's channels times
    ``gamma``; with both pathways, each lateral adds ``lateral_ratio * gamma`` times the
    channels of the scene features it joins. Every width is worked out for the published
    network first and then scaled by ``width`` (`scale_channels`), so that a layer keeps
    at least min(its published width, 8) channels at any width: the action pathway is not
    scaled twice."""
    base_width, width, gamma = args["base_width"], args["width"], args["gamma"]
    inner_full = tuple(base_width * 2**stage for stage in range(4))
    out_full = tuple(4 * channels for channels in inner_full)
    lateral_full = tuple(ratio_channels(c, args["lateral_ratio"] * gamma)
                         for c in (base_width, *out_full[:3]))  # fmt: skip

    def scaled(channels: tuple[int, ...]) -> tuple[int, ...]:
        return tuple(scale_channels(c, width) for c in channels)

    def of_action(channels: tuple[int, ...]) -> tuple[int, ...]:
        return tuple(ratio_channels(c, gamma) for c in channels)

    stem = scale_channels(base_width, width)
    inner, out, lateral = scaled(inner_full), scaled(out_full), scaled(lateral_full)
    shared = dict(depths=args["depths"], spatial_strides=args["spatial_strides"])
    scene = PathwaySettings(
        name="scene",
        stem_kernel=args["scene_stem_kernel"],
        stem_channels=stem,
        temporal_kernels=args["scene_temporal_kernels"],
        inner_channels=inner,
        out_channels=out,
        lateral_channels=lateral if args["pathways"] == "both" else (0, 0, 0, 0),
        **shared,
    )
    action = PathwaySettings(
        name="action",
        stem_kernel=args["action_stem_kernel"],
        stem_channels=scale_channels(ratio_channels(base_width, gamma), width),
        temporal_kernels=args["action_temporal_kernels"],
        inner_channels=scaled(of_action(inner_full)),
        out_channels=scaled(of_action(out_full)),
        **shared,
    )
    return [pathway for pathway in (scene, action) if args["pathways"] in ("both", pathway.name)]


def create_stem(in_channels: int, pathway: PathwaySettings) -> Stem:
    """A pathway's stem, reading the clip's ``in_channels``."""
    return Stem(in_channels, pathway.stem_channels, pathway.stem_kernel)


def create_stage(pathway: PathwaySettings, stage: int) -> ResStage:
    """Stage ``stage`` (0 for res2 ... 3 for res5) of a pathway."""
    return ResStage(
        pathway.depths[stage],
        pathway.stage_in_channels[stage],
        pathway.inner_channels[stage],
        pathway.out_channels[stage],
        pathway.temporal_kernels[stage],
        pathway.spatial_strides[stage],
    )


def create_lateral_fusion(
    action: PathwaySettings, scene: PathwaySettings, stage: int, args: Mapping[str, Any]
) -> Lateral:
    """The lateral that carries the action features entering stage ``stage`` into the scene
    features entering it."""
    return Lateral(
        action.stage_in_channels[stage],
        scene.lateral_channels[stage],
        args["lateral_kernel"],
        args["lateral_stride"],
        args["lateral_offset"],
    )


def head_features(pathways: Sequence[PathwaySettings]) -> int:
    """Features the head's linear layer reads: the pooled last stage of every pathway."""
    return sum(pathway.out_channels[-1] for pathway in pathways)


#: The sequence arguments of `create_tdl` and their lengths, in the order they are checked.
SEQUENCE_LENGTHS = {
    "depths": 4,
    "scene_temporal_kernels": 4,
    "action_temporal_kernels": 4,
    "spatial_strides": 4,
    "scene_stem_kernel": 3,
    "action_stem_kernel": 3,
}


def _checked_arguments(args: dict[str, Any]) -> dict[str, Any]:
    """`create_tdl`'s arguments checked, types before ranges (``bench.contract``), and
    normalised: sequences as tuples, ``lateral_stride`` resolved, ``lateral_offset`` added.
    Each refusal is a ValueError that starts with the model's name."""
    name = args["name"]
    common = {key: args[key] for key in ("window", "image_size", "width", "dropout")}
    check_model_arguments(name, **common)
    check_positive_int(name, "alpha", args["alpha"])
    check_positive_int(name, "beta", args["beta"])
    check_positive_number(name, "gamma", args["gamma"])
    check_choice(name, "pathways", args["pathways"], PATHWAYS)
    check_choice(name, "anchor", args["anchor"], ANCHORS)
    for key in ("base_width", "in_channels", "lateral_kernel"):
        check_positive_int(name, key, args[key])
    if args["lateral_stride"] is not None:
        check_positive_int(name, "lateral_stride", args["lateral_stride"])
    check_positive_number(name, "lateral_ratio", args["lateral_ratio"])
    args = dict(args)
    for key, length in SEQUENCE_LENGTHS.items():
        args[key] = check_positive_ints(name, key, args[key], length=length)
    if args["lateral_stride"] is None:
        args["lateral_stride"] = args["beta"]
    args["lateral_offset"] = args["lateral_stride"] - 1 if args["anchor"] == "end" else 0
    _check_sampling(args)
    return args


def _check_sampling(args: Mapping[str, Any]) -> None:
    """Refuse a sampling (Eq. 4-5) that leaves a pathway no frame or, with both pathways, a
    lateral whose output does not have the scene pathway's frame count."""
    name, window, alpha, beta = args["name"], args["window"], args["alpha"], args["beta"]
    try:
        scene_idx, action_idx = pathway_indices(window, alpha, beta, args["anchor"])
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
    if args["pathways"] != "both":
        return
    kernel, stride = args["lateral_kernel"], args["lateral_stride"]
    lateral_frames = reduced_extent(
        len(action_idx) - args["lateral_offset"], [(kernel, stride, kernel // 2)]
    )[-1]
    if lateral_frames != len(scene_idx):
        raise ValueError(
            f"{name}: the lateral connection does not map action frames onto scene frames: "
            f"{len(action_idx)} action frames through a {kernel}x1x1 conv with "
            f"stride {stride} give {lateral_frames} frames, the scene pathway has "
            f"{len(scene_idx)} (window={window}, alpha={alpha}, beta={beta})"
        )


def _build_network(args: Mapping[str, Any]) -> TDLNetwork:
    """The network of `create_tdl`'s checked arguments, its weights as PyTorch leaves them.

    Modules are built in one fixed order (scene stem and stages, action stem and stages,
    laterals, head) so that a seed always gives the same weights.
    """
    settings = pathway_settings(args)
    built: dict[str, tuple[Stem, list[ResStage]]] = {}
    for pathway in settings:
        stem = create_stem(args["in_channels"], pathway)
        built[pathway.name] = (stem, [create_stage(pathway, stage) for stage in range(4)])
    laterals = None
    if args["pathways"] == "both":
        scene, action = settings
        laterals = [create_lateral_fusion(action, scene, stage, args) for stage in range(4)]
    scene_stem, scene_stages = built.get("scene", (None, None))
    action_stem, action_stages = built.get("action", (None, None))
    return TDLNetwork(
        window=args["window"],
        alpha=args["alpha"],
        beta=args["beta"],
        in_channels=args["in_channels"],
        scene_stem=scene_stem,
        action_stem=action_stem,
        scene_stages=scene_stages,
        action_stages=action_stages,
        laterals=laterals,
        head_features=head_features(settings),
        dropout=args["dropout"],
        anchor=args["anchor"],
    )


def create_tdl(
    *,
    window: int = 32,
    image_size: int = 112,
    alpha: int = 16,
    beta: int = 8,
    gamma: float = 1 / 8,
    width: float = 1.0,
    base_width: int = 64,
    depths: Sequence[int] = (3, 4, 6, 3),
    pathways: str = "both",
    anchor: str = "start",
    in_channels: int = 3,
    scene_stem_kernel: Sequence[int] = (1, 7, 7),
    action_stem_kernel: Sequence[int] = (5, 7, 7),
    scene_temporal_kernels: Sequence[int] = (1, 1, 3, 3),
    action_temporal_kernels: Sequence[int] = (3, 3, 3, 3),
    spatial_strides: Sequence[int] = (1, 2, 2, 2),
    lateral_kernel: int = 5,
    lateral_stride: int | None = None,
    lateral_ratio: float = 2.0,
    dropout: float = 0.5,
    zero_init_residual: bool = True,
    name: str = "tdl",
) -> TDLNetwork:
    """Build a TDL network (paper Fig. 1, Sec. 3.2-3.3, drawn in `TDLNetwork`'s docstring).

    Args:
        window: frames per clip (the paper's delta t).
        image_size: clip height and width; checked (the registry contract), though the
            network ends in a global average pool and runs at any size.
        alpha, beta, gamma: the paper's hyperparameters (see module docstring).
        width: multiplier on every channel count (1.0 is the paper's network).
        base_width: scene stem width before ``width`` (64 ``tdl_full``, 32 ``tdl_simplified``);
            inner widths of res2..res5 are 1, 2, 4, 8 times it.
        depths, spatial_strides: bottlenecks per stage (ResNet-50: 3, 4, 6, 3), and the
            spatial stride of each stage's first block; both pathways share them.
        pathways: "both" (the paper), or "scene" / "action" alone without laterals
            (Table 5 ablations (1) and (2)).
        anchor: "start" samples Eq. 4-5 from the window's first frame (the paper); "end"
            shifts each pathway so its last sampled frame is the labelled last frame.
        in_channels, *_stem_kernel, *_temporal_kernels: the clip's channels, each pathway's
            stem kernel, and the temporal kernel of each stage's first conv.
        lateral_kernel, lateral_stride, lateral_ratio: the lateral convolution; the stride
            defaults to ``beta`` and must map action frames onto scene frames.
        dropout: dropout rate before the linear layer, in [0, 1).
        zero_init_residual: start the last BatchNorm of every bottleneck at zero.
        name: the model's name in error messages; ``tdl_full`` and ``tdl_simplified`` pass
            theirs (it is no model argument: their signatures leave it out).

    Every argument is checked before anything is built; a bad one raises ValueError naming
    the model and the argument (``bench.contract``).
    """
    # Taken first, so it holds exactly this function's parameters.
    arguments = _checked_arguments(locals())
    model = _build_network(arguments)
    initialise_weights(model, residual_blocks=RESIDUAL_BLOCKS if zero_init_residual else None)
    return model


def _with_defaults(factory, **overrides):
    """Give a factory `create_tdl`'s signature (with its own defaults, and without `name`,
    which the factory sets), so that the registry can tell a model argument from an unknown
    key and a default from a change."""
    signature = inspect.signature(create_tdl)
    factory.__signature__ = signature.replace(
        parameters=[
            p.replace(default=overrides.get(argument, p.default))
            for argument, p in signature.parameters.items()
            if argument != "name"
        ]
    )
    return factory


@register_model(family="tdl")
def tdl_full(**kwargs) -> TDLNetwork:
    """TDL with the full SlowFast-R50 backbone (Table 1 (g)); 33.56 M parameters."""
    return create_tdl(**kwargs, name="tdl_full")


@register_model(family="tdl")
def tdl_simplified(**kwargs) -> TDLNetwork:
    """TDL simplified: every channel count halved (Sec. 3.2.2, Table 1 (h)); 8.41 M parameters."""
    return create_tdl(**{"base_width": 32, **kwargs}, name="tdl_simplified")


_with_defaults(tdl_full)
_with_defaults(tdl_simplified, base_width=32)
