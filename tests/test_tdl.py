"""The TDL network (paper Sec. 3.2-3.3): sampling, shapes, gradients, sizes, refusals.

What every model owes (shape, range, gradients, the common arguments' refusals) is tested for
TDL with every other registered model in `test_model_contract.py`.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn

from bench import registry
from tdl.network import (
    Bottleneck,
    TDLNetwork,
    create_tdl,
    pathway_indices,
    tdl_full,
    tdl_simplified,
)

TINY = dict(width=0.125, image_size=32)


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --- Eq. 4-5: dual-resolution sampling -------------------------------------------------


def test_pathway_indices_paper_setting():
    # alpha=16, beta=8, window=32: scene frames 1 and 17 (1-based), action every 16/8 = 2.
    scene, action = pathway_indices(32, 16, 8)
    assert scene == [0, 16]
    assert action == [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30]


def test_pathway_indices_best_setting_of_sec_4_7():
    # alpha=8, beta=8, window=16: scene frames 1 and 9 (1-based), action every frame.
    scene, action = pathway_indices(16, 8, 8)
    assert scene == [0, 8]
    assert action == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]


def test_forward_samples_the_frames_of_eq_4_5():
    model = tdl_full(window=32, **TINY)
    # Frame t of the clip holds the value t everywhere, so a sampled frame names itself.
    clip = torch.arange(32.0).view(1, 1, 32, 1, 1).expand(2, 3, 32, 4, 4)
    scene, action = model.sample_pathways(clip)
    assert scene[0, 0, :, 0, 0].tolist() == [0.0, 16.0]
    assert action[0, 0, :, 0, 0].tolist() == [float(t) for t in range(0, 32, 2)]


# --- the forward contract ----------------------------------------------------------------


@pytest.mark.parametrize("factory", [tdl_full, tdl_simplified])
@pytest.mark.parametrize("window", [16, 32])
def test_forward_backward_reaches_both_stems(factory, window):
    torch.manual_seed(0)
    model = factory(window=window, **TINY)
    clip = torch.randn(2, 3, window, 32, 32)
    force = model(clip)
    assert force.shape == (2,)
    assert torch.all((force > 0) & (force < 1))
    ((force - torch.tensor([0.2, 0.7])) ** 2).mean().backward()
    for stem in (model.scene_stem, model.action_stem):
        assert stem.conv.weight.grad is not None
        assert stem.conv.weight.grad.abs().sum() > 0
    for lateral in model.laterals:
        assert lateral.conv.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("pathways", "head_features"),
    # width 0.125: res5 of the scene pathway outputs 2048 * 0.125 = 256 channels, the
    # action pathway 256 / 8 = 32.
    [("scene", 256), ("action", 32), ("both", 256 + 32)],
)
def test_single_pathway_ablations(pathways, head_features):
    model = create_tdl(window=16, pathways=pathways, **TINY)
    assert model.proj.in_features == head_features
    assert (model.laterals is None) == (pathways != "both")
    assert (model.scene_stem is None) == (pathways == "action")
    assert (model.action_stem is None) == (pathways == "scene")
    force = model.eval()(torch.randn(3, 3, 16, 32, 32))
    assert force.shape == (3,)
    assert torch.all((force > 0) & (force < 1))


def test_untrained_network_predicts_one_half_in_eval_mode():
    # The linear layer starts with zero bias and the residual blocks as identities, so the
    # prediction is sigmoid(small) ~ 0.5: training starts from the middle of the range.
    model = tdl_simplified(window=16, **TINY).eval()
    force = model(torch.randn(2, 3, 16, 32, 32))
    assert torch.allclose(force, torch.full((2,), 0.5), atol=0.05)


def test_clip_of_the_wrong_window_is_refused():
    model = tdl_simplified(window=32, **TINY)
    with pytest.raises(ValueError, match=r"window=32.*\(1, 3, 16, 32, 32\)"):
        model(torch.randn(1, 3, 16, 32, 32))


# --- sizes ------------------------------------------------------------------------------


def test_parameter_counts_match_the_reference_slowfast():
    # pytorchvideo create_slowfast, one output, 5x1x1 laterals with stride 8, channel
    # reduction 8, fusion ratio 2; stem 64 (full) or 32 (simplified).
    assert n_params(tdl_full()) == 33_560_521
    assert n_params(tdl_simplified()) == 8_409_701


def _conv_widths(model: nn.Module) -> dict[str, tuple[int, int]]:
    return {n: (m.in_channels, m.out_channels) for n, m in model.named_modules()
            if isinstance(m, nn.Conv3d)}  # fmt: skip


def test_simplified_halves_every_channel_of_full():
    full, simplified = _conv_widths(tdl_full()), _conv_widths(tdl_simplified())
    assert full.keys() == simplified.keys()
    for layer, (c_in, c_out) in full.items():
        expected_in = 3 if c_in == 3 else c_in // 2  # the stems read the RGB frames
        assert simplified[layer] == (expected_in, c_out // 2), layer
    simplified = tdl_simplified()
    assert simplified.scene_stem.conv.out_channels == 32
    assert simplified.action_stem.conv.out_channels == 4
    assert simplified.proj.in_features == 1024 + 128
    # tdl_full at width 0.5 is not tdl_simplified: its 8-channel action layers keep 8
    # (scale_channels keeps min(published, 8)), where the simplified network has 4.
    assert tdl_full(width=0.5).action_stem.conv.out_channels == 8


def test_width_scales_parameters_quadratically_except_the_linear_parts():
    full, double = tdl_full(), tdl_full(width=2.0)
    # At width 2 every channel count doubles exactly (the floor of 8 channels binds only
    # below width 1). Parameters that join two channel counts (all convs but the stems)
    # scale by 4; those on one channel count (stem convs fed by the 3 RGB channels,
    # BatchNorm weights and biases, the linear weights) by 2; the linear bias stays.
    linear = sum(
        p.numel() for m in full.modules() if isinstance(m, nn.BatchNorm3d) for p in m.parameters()
    )
    linear += full.scene_stem.conv.weight.numel() + full.action_stem.conv.weight.numel()
    linear += full.proj.weight.numel()
    quadratic = n_params(full) - linear - 1
    assert n_params(double) == 4 * quadratic + 2 * linear + 1
    ratio = n_params(double) / n_params(full)
    assert 3.99 < ratio < 4.0  # the linear parts are about 0.2 % of the network


def test_small_widths_keep_min_of_the_published_width_and_8_channels():
    model = tdl_simplified(width=0.05, window=16, image_size=32)
    assert model.scene_stem.conv.out_channels == 8  # 32 published: 1.6 would be, 8 kept
    assert model.action_stem.conv.out_channels == 4  # 4 published (32 * 1/8): kept
    assert [s[0].conv_a.out_channels for s in model.action_stages] == [4, 8, 8, 8]
    assert model(torch.randn(2, 3, 16, 32, 32)).shape == (2,)


def test_stage_inputs_carry_the_lateral_channels_of_slowfast_r50():
    # Width 1.0: a lateral adds 2 * 1/8 of the scene channels it joins, so the scene stages
    # read 64 + 16, 256 + 64, 512 + 128 and 1024 + 256 channels (SlowFast-R50's 80, 320,
    # 640, 1280); the action stages read its own 8, 32, 64 and 128.
    full = tdl_full()
    assert [stage[0].conv_a.in_channels for stage in full.scene_stages] == [80, 320, 640, 1280]
    assert [stage[0].conv_a.in_channels for stage in full.action_stages] == [8, 32, 64, 128]
    assert [lateral.conv.out_channels for lateral in full.laterals] == [16, 64, 128, 256]
    assert full.proj.in_features == 2048 + 256
    # Without laterals the scene stages read only their own pathway.
    scene = create_tdl(pathways="scene")
    assert [stage[0].conv_a.in_channels for stage in scene.scene_stages] == [64, 256, 512, 1024]
    assert scene.proj.in_features == 2048


def test_the_same_seed_builds_the_same_weights():
    torch.manual_seed(0)
    first = create_tdl(window=32, **TINY).state_dict()
    torch.manual_seed(0)
    second = create_tdl(window=32, **TINY).state_dict()
    torch.manual_seed(1)
    other = create_tdl(window=32, **TINY).state_dict()
    assert list(first) == list(second)
    assert all(torch.equal(first[key], second[key]) for key in first)
    assert not torch.equal(first["scene_stem.conv.weight"], other["scene_stem.conv.weight"])


def test_registered_factories_build_tdl_networks():
    assert isinstance(tdl_full(window=16, **TINY), TDLNetwork)


# --- refusals ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("window", "alpha", "beta", "message"),
    [
        (32, 48, 8, r"scene pathway gets no frame: alpha = 48 > window = 32"),
        (32, 128, 2, r"action pathway gets no frame: alpha/beta = 128/2 = 64 > window = 32"),
        (32, 16, 3, r"alpha/beta = 16/3 is not a whole number"),
        (32, 8, 16, r"alpha/beta = 8/16 is not a whole number"),
        (31, 16, 8, r"window = 31 is not a multiple of alpha/beta = 16/8 = 2"),
        (24, 16, 8, r"window = 24 is not a multiple of alpha = 16"),
    ],
)
def test_sampling_that_clashes_is_refused(window, alpha, beta, message):
    with pytest.raises(ValueError, match=message):
        pathway_indices(window, alpha, beta)
    with pytest.raises(ValueError, match="^tdl: .*" + message):
        create_tdl(window=window, alpha=alpha, beta=beta, **TINY)


@pytest.mark.parametrize(
    ("alpha", "beta", "sampling_message", "model_message"),
    [
        (0, 8, r"alpha must be a positive integer, got 0", r"tdl: alpha must be >= 1, got 0"),
        (
            16,
            2.5,
            r"beta must be a positive integer, got 2.5",
            r"tdl: beta must be an int, got 2.5",
        ),
    ],
)
def test_sampling_parameters_that_are_no_count_are_refused(
    alpha, beta, sampling_message, model_message
):
    with pytest.raises(ValueError, match=sampling_message):
        pathway_indices(32, alpha, beta)
    with pytest.raises(ValueError, match="^" + model_message):
        create_tdl(window=32, alpha=alpha, beta=beta, **TINY)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        # 16 action frames, kernel 5, padding 2, stride 4 -> 4 frames; the scene has 2.
        (
            dict(lateral_stride=4),
            r"16 action frames through a 5x1x1 conv with stride 4 give 4 frames, "
            r"the scene pathway has 2 \(window=32, alpha=16, beta=8\)",
        ),
        # An even kernel with padding 2 adds a frame: (16 + 4 - 4) // 8 + 1 = 3.
        (
            dict(lateral_kernel=4),
            r"4x1x1 conv with stride 8 give 3 frames, the scene pathway has 2",
        ),
        (
            dict(pathways="slow"),
            r"pathways must be one of \('both', 'scene', 'action'\), got 'slow'",
        ),
        (dict(pathways=None), r"pathways must be one of .*, got None"),
        (dict(width=0.0), r"width must be > 0 \(1.0 = the published network\), got 0.0"),
        (dict(width=-1.0), r"width must be > 0 \(1.0 = the published network\), got -1.0"),
        (dict(width="abc"), r"width must be a number, got 'abc'"),
        (dict(dropout=1.0), r"dropout must be in \[0, 1\), got 1.0"),
        (dict(dropout=-0.1), r"dropout must be in \[0, 1\), got -0.1"),
        (dict(image_size=True), r"image_size must be an int, got True"),
        (dict(gamma=0), r"gamma must be > 0, got 0"),
        (dict(gamma="1/8"), r"gamma must be a number, got '1/8'"),
        (dict(base_width=32.0), r"base_width must be an int, got 32.0"),
        (dict(in_channels=0), r"in_channels must be >= 1, got 0"),
        (dict(lateral_kernel=0), r"lateral_kernel must be >= 1, got 0"),
        (dict(lateral_stride=0), r"lateral_stride must be >= 1, got 0"),
        (dict(lateral_ratio=-2.0), r"lateral_ratio must be > 0, got -2.0"),
        (dict(depths=(3, 4, 6)), r"depths needs 4 values, got 3: \(3, 4, 6\)"),
        (dict(depths=(3, 4, 0, 3)), r"every depths entry must be an int >= 1, got 0"),
        (dict(spatial_strides="1222"), r"spatial_strides must be a sequence of ints"),
        (dict(scene_stem_kernel=(1, 7)), r"scene_stem_kernel needs 3 values, got 2"),
    ],
)
def test_bad_settings_are_refused(kwargs, message):
    settings = dict(window=32, width=0.125, image_size=32) | kwargs
    with pytest.raises(ValueError, match="^tdl: .*" + message):
        create_tdl(**settings)


@pytest.mark.parametrize("factory", [tdl_full, tdl_simplified])
def test_refusals_name_the_registered_model(factory):
    name = factory.__name__
    with pytest.raises(ValueError, match=rf"^{name}: width must be a number, got 'abc'$"):
        factory(window=32, width="abc")
    with pytest.raises(ValueError, match=rf"^{name}: the scene pathway gets no frame"):
        factory(window=8, **TINY)
    assert "name" not in registry.model_arguments(name)
    with pytest.raises(TypeError):
        factory(name="other", **TINY)


@pytest.mark.parametrize("zero_init_residual", [True, False])
def test_every_bottleneck_starts_as_the_identity(zero_init_residual):
    model = create_tdl(window=32, zero_init_residual=zero_init_residual, **TINY)
    bottlenecks = [m for m in model.modules() if isinstance(m, Bottleneck)]
    assert len(bottlenecks) == 2 * (3 + 4 + 6 + 3)  # res2..res5 of both pathways
    for block in bottlenecks:
        assert bool((block.norm_c.weight == 0).all()) == zero_init_residual
        assert bool((block.norm_a.weight == 1).all()) and bool((block.norm_b.weight == 1).all())


def test_single_pathway_needs_no_lateral_match():
    # Without laterals the lateral stride is unused, so it cannot clash.
    model = create_tdl(window=32, pathways="scene", lateral_stride=4, **TINY)
    assert model.laterals is None
