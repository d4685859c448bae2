"""The eight comparison models of the paper (Tables 1-2): topology, width, initialisation,
family-specific arguments.

What every model owes (shapes, range, gradients, the common arguments' refusals, the
paper-size build) is tested once for every registered model in `test_model_contract.py`;
this file holds what is particular to the baselines. CPU only, small sizes (32x32 images,
width 1/8); the paper-size checks (T=32, 112x112, width 1.0) build on the meta device, which
allocates nothing and runs shapes only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction

import pytest
import torch
import torch.nn as nn
import torchvision
from torchvision.models import resnet as tv_resnet
from torchvision.models.video import resnet as tv_video_resnet
from torchvision.ops import StochasticDepth

from baselines.c3d_attention_lstm import SPATIAL_ATTENTION_KERNEL, c3d_attention_lstm
from baselines.cnn_lstm import resnet50_lstm, vgg19_lstm
from baselines.densenet3d import c3d_densenet3d
from baselines.frame_cnn import resnet50, vgg19
from baselines.t3d import (
    MBConv3d,
    TemporalBranch,
    TemporalTransitionLayer,
    t3d_efficientnet_b0,
    t3d_resnet50,
)
from bench import registry

FACTORIES: dict[str, Callable[..., nn.Module]] = {
    "vgg19": vgg19,
    "resnet50": resnet50,
    "vgg19_lstm": vgg19_lstm,
    "resnet50_lstm": resnet50_lstm,
    "c3d_attention_lstm": c3d_attention_lstm,
    "c3d_densenet3d": c3d_densenet3d,
    "t3d_efficientnet_b0": t3d_efficientnet_b0,
    "t3d_resnet50": t3d_resnet50,
}
FAMILIES = {
    "vgg19": "frame_cnn",
    "resnet50": "frame_cnn",
    "vgg19_lstm": "cnn_lstm",
    "resnet50_lstm": "cnn_lstm",
    "c3d_attention_lstm": "c3d_attention_lstm",
    "c3d_densenet3d": "densenet3d",
    "t3d_efficientnet_b0": "t3d",
    "t3d_resnet50": "t3d",
}
SINGLE_FRAME = ["vgg19", "resnet50"]
TEMPORAL = [name for name in FACTORIES if name not in SINGLE_FRAME]
SMALL = {"image_size": 32, "width": 0.125}


def build(name: str, **kwargs) -> nn.Module:
    torch.manual_seed(0)
    return FACTORIES[name](**kwargs)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def meta_parameter_count(name: str, **kwargs) -> int:
    with torch.device("meta"):
        return parameter_count(FACTORIES[name](**kwargs))


def deterministic(model: nn.Module) -> nn.Module:
    """The model in float64, training mode for its batch norms, with dropout and stochastic
    depth off: no random masks, and no running statistics that would need training first.

    Batch norm in training mode normalises with the batch's own statistics, which is fine
    for input-dependence tests: a frame the network never reads cannot move them either.
    float64 resolves the small changes an untrained LSTM passes on from early frames.
    """
    model.double().train()
    for module in model.modules():
        if isinstance(module, nn.Dropout | StochasticDepth):
            module.eval()
    return model


def first_conv(model: nn.Module) -> nn.Module:
    return next(m for m in model.modules() if isinstance(m, nn.Conv2d | nn.Conv3d))


def test_every_baseline_is_registered_under_its_family():
    for name, family in FAMILIES.items():
        entry = registry.get_entry(name)
        assert entry.factory is FACTORIES[name]
        assert entry.family == family
        assert entry.description


# ---- which frames are read (the shape and range contract: test_model_contract.py) ------------


def test_a_clip_of_another_shape_is_refused():
    model = build("resnet50", window=16, **SMALL)
    with pytest.raises(ValueError, match=r"\(B, 3, 16, 32, 32\)"):
        model(torch.randn(1, 3, 8, 32, 32))
    with pytest.raises(ValueError, match="resnet50"):
        model(torch.randn(1, 3, 16, 64, 64))


@pytest.mark.parametrize("name", SINGLE_FRAME)
def test_single_frame_models_see_only_the_last_frame(name):
    model = deterministic(build(name, window=16, **SMALL))
    clip = torch.randn(2, 3, 16, 32, 32, dtype=torch.float64)
    earlier_changed = clip.clone()
    earlier_changed[:, :, :-1] = torch.randn(2, 3, 15, 32, 32, dtype=torch.float64)
    last_changed = clip.clone()
    last_changed[:, :, -1] = torch.randn(2, 3, 32, 32, dtype=torch.float64)
    with torch.no_grad():
        reference = model(clip)
        assert torch.equal(model(earlier_changed), reference)
        assert not torch.allclose(model(last_changed), reference, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", TEMPORAL)
def test_temporal_models_depend_on_earlier_frames(name):
    model = deterministic(build(name, window=16, **SMALL))
    clip = torch.randn(2, 3, 16, 32, 32, dtype=torch.float64)
    first_changed = clip.clone()
    first_changed[:, :, 0] += 3.0
    with torch.no_grad():
        reference = model(clip)
        assert bool(((reference > 0.01) & (reference < 0.99)).all())  # a change can show
        assert not torch.allclose(model(first_changed), reference, rtol=0, atol=1e-9)


# ---- width ---------------------------------------------------------------------------------

# Parameters that do not depend on width: the regression layer's bias, and in the attention
# model the spatial-attention conv, whose two inputs are channel-pooled maps (2 x 3x7x7 + 1).
WIDTH_FREE = {name: 1 for name in FACTORIES}
WIDTH_FREE["c3d_attention_lstm"] = 1 + (2 * math.prod(SPATIAL_ATTENTION_KERNEL) + 1)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_width_scales_parameters_quadratically(name):
    """Every weight is (channels in) x (channels out) or (channels), so the count is
    P(w) = a w^2 + b w + c, c = the width-free parameters; at widths 1, 2, 4 every scaled
    size is a whole number and no layer is held at its floor of min(published, 8) channels
    (`bench.contract.scale_channels`), so the fit through those three counts must be exact."""
    p_one, p_two, p_four = (Fraction(meta_parameter_count(name, width=w)) for w in (1, 2, 4))
    a = ((p_four - p_two) - 2 * (p_two - p_one)) / 6
    b = (p_two - p_one) - 3 * a
    c = p_one - a - b
    assert c == WIDTH_FREE[name]
    assert a > 0 and b > 0
    # Width 1/2 keeps more than a quarter of width 1, and at most half (plus the bias) where
    # no layer of the published network is narrower than 16 channels (none is held at 8).
    p_half = meta_parameter_count(name, width=0.5)
    assert p_one / 4 < p_half
    if name != "t3d_efficientnet_b0":  # its squeeze-excitation reductions of 4 and 6 stay
        assert p_half <= p_one / 2 + 1


def test_lstm_hidden_size_is_512_times_width():
    for name in ["vgg19_lstm", "resnet50_lstm", "c3d_attention_lstm"]:
        with torch.device("meta"):
            assert FACTORIES[name]().lstm.hidden_size == 512
            assert FACTORIES[name](width=0.125).lstm.hidden_size == 64


# ---- width 1.0 is the published topology ----------------------------------------------------


def shapes(model: nn.Module, skip: type[nn.Module] | None = None) -> list[tuple[int, ...]]:
    """Parameter shapes in order, 3D conv weights without their temporal extent."""
    skipped = set()
    if skip is not None:
        for module in model.modules():
            if isinstance(module, skip):
                skipped |= {id(p) for p in module.parameters()}
    result = []
    for module in model.modules():
        for p in module.parameters(recurse=False):
            if id(p) in skipped:
                continue
            shape = tuple(p.shape)
            result.append(shape[:2] + shape[3:] if isinstance(module, nn.Conv3d) else shape)
    return result


@pytest.mark.parametrize(
    ("name", "options", "reference"),
    [
        ("vgg19", {}, torchvision.models.vgg19),
        ("vgg19", {"batch_norm": True}, torchvision.models.vgg19_bn),
        ("resnet50", {}, torchvision.models.resnet50),
    ],
)
def test_frame_networks_at_width_one_are_torchvisions(name, options, reference):
    with torch.device("meta"):
        ours = FACTORIES[name](**options).frame_network.state_dict()
        theirs = reference(weights=None, num_classes=1).state_dict()
    assert {k: v.shape for k, v in ours.items()} == {k: v.shape for k, v in theirs.items()}


@pytest.mark.parametrize(
    ("name", "reference", "head"),
    [
        ("vgg19_lstm", torchvision.models.vgg19, ("classifier.",)),
        ("resnet50_lstm", torchvision.models.resnet50, ("fc.",)),
    ],
)
def test_lstm_models_use_torchvisions_backbone_without_its_head(name, reference, head):
    with torch.device("meta"):
        ours = FACTORIES[name]().frame_network.state_dict()
        theirs = reference(weights=None, num_classes=1).state_dict()
    theirs = {k: v.shape for k, v in theirs.items() if not k.startswith(head)}
    assert {k: v.shape for k, v in ours.items()} == theirs


@pytest.mark.parametrize(
    ("name", "reference"),
    [
        ("c3d_densenet3d", torchvision.models.densenet121),
        ("t3d_resnet50", torchvision.models.resnet50),
        ("t3d_efficientnet_b0", torchvision.models.efficientnet_b0),
    ],
)
def test_3d_networks_inflate_the_2d_topology(name, reference):
    """Drop the temporal extent of every 3D kernel (and the TTLs): torchvision's 2D network
    with one output, layer for layer (DenseNet-121, ResNet-50, EfficientNet-B0's stage table)."""
    with torch.device("meta"):
        ours = shapes(FACTORIES[name](), skip=TemporalTransitionLayer)
        theirs = shapes(reference(weights=None, num_classes=1))
    assert ours == theirs


def test_3d_kernels_have_their_temporal_depths():
    with torch.device("meta"):
        densenet = c3d_densenet3d()
        resnet = t3d_resnet50()
    assert first_conv(densenet).kernel_size == (7, 7, 7)
    assert first_conv(densenet).stride == (1, 2, 2)
    assert first_conv(resnet).kernel_size == (7, 7, 7)
    dense_layer_convs = [m for m in densenet.features.modules() if isinstance(m, nn.Conv3d)]
    assert {m.kernel_size for m in dense_layer_convs} == {(1, 1, 1), (3, 3, 3)}


# ---- the Temporal Transition Layer ------------------------------------------------------------


@pytest.mark.parametrize("frames", [1, 5, 8])
@pytest.mark.parametrize("depth", [1, 2, 3, 4, 6])
def test_temporal_branch_keeps_frames_for_odd_and_even_depths(depth, frames):
    branch = TemporalBranch(2, 3, depth)
    assert branch(torch.randn(1, 2, frames, 5, 5)).shape == (1, 3, frames, 5, 5)


@pytest.mark.parametrize(
    ("depth", "responding_frames"),
    # Padding (depth-1)//2 before, depth//2 after: an impulse at frame 4 reaches outputs
    # 4 + before - (depth - 1) ... 4 + before.
    [(1, [4]), (2, [3, 4]), (3, [3, 4, 5]), (4, [2, 3, 4, 5]), (6, [1, 2, 3, 4, 5, 6])],
)
def test_temporal_branch_pads_even_depths_one_frame_more_after(depth, responding_frames):
    branch = TemporalBranch(1, 1, depth)
    nn.init.ones_(branch.conv.weight)
    impulse = torch.zeros(1, 1, 10, 3, 3)
    impulse[0, 0, 4, 1, 1] = 1.0
    with torch.no_grad():
        response = branch(impulse)[0, 0, :, 1, 1]
    assert torch.nonzero(response).flatten().tolist() == responding_frames


def test_ttl_concatenates_branches_then_halves_time_and_space():
    ttl = TemporalTransitionLayer(8, 6, branch_channels=4, depths=(1, 3, 6))
    assert ttl.fuse.in_channels == 12
    assert ttl(torch.randn(2, 8, 8, 6, 6)).shape == (2, 6, 4, 3, 3)


def test_ttls_sit_where_the_backbone_downsamples():
    with torch.device("meta"):
        for factory, count in [(t3d_resnet50, 3), (t3d_efficientnet_b0, 4)]:
            model = factory()
            positions = [
                i for i, m in enumerate(model.features) if isinstance(m, TemporalTransitionLayer)
            ]
            # ResNet: before res3, res4, res5; EfficientNet-B0: before stages 2, 3, 4, 6.
            expected = [1, 3, 5] if count == 3 else [1, 3, 5, 8]
            assert positions == expected
            # The TTLs' pools replace the backbone's strides: no conv after the stem strides.
            strides = {m.stride for m in model.features.modules() if isinstance(m, nn.Conv3d)}
            assert strides == {(1, 1, 1)}


# ---- residual blocks start as the identity ---------------------------------------------------


def _final_norms(model: nn.Module) -> dict[str, list[nn.Module]]:
    """The last norm of every residual block, by kind of block."""
    found: dict[str, list[nn.Module]] = {"residual": [], "plain": []}
    for module in model.modules():
        if isinstance(module, tv_resnet.Bottleneck):
            found["residual"].append(module.bn3)
        elif isinstance(module, tv_video_resnet.Bottleneck):
            found["residual"].append(module.conv3[1])
        elif isinstance(module, MBConv3d):
            found["residual" if module.residual else "plain"].append(module.block[-1])
    return found


@pytest.mark.parametrize(
    ("name", "residual", "plain"),
    # ResNet-50: 3 + 4 + 6 + 3 bottlenecks. EfficientNet-B0 at width 1/8: 16 MBConv blocks,
    # of which the 9 that keep their width (every repeat after a stage's first) add their input.
    [
        ("resnet50", 16, 0),
        ("resnet50_lstm", 16, 0),
        ("t3d_resnet50", 16, 0),
        ("t3d_efficientnet_b0", 9, 7),
        ("vgg19", 0, 0),
        ("c3d_densenet3d", 0, 0),
    ],
)
def test_residual_blocks_start_with_their_last_norm_at_zero(name, residual, plain):
    model = build(name, window=32, **SMALL)
    found = _final_norms(model)
    assert (len(found["residual"]), len(found["plain"])) == (residual, plain)
    zeroed = {id(norm) for norm in found["residual"]}
    for norm in found["residual"]:
        assert not norm.weight.any()
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d | nn.BatchNorm3d) and id(module) not in zeroed:
            assert bool((module.weight == 1).all())
            assert not module.bias.any()


# ---- argument checks (the four common ones: test_model_contract.py) ----------------------------


# Smallest input each network's downsampling survives (worked out from its strides, see the
# model docstrings), or None where the extent never reaches zero.
SMALLEST_IMAGE = {
    "vgg19": 32,  # five 2x2 max-pools
    "vgg19_lstm": 32,
    "c3d_attention_lstm": 16,  # four 1x2x2 max-pools
    "c3d_densenet3d": 29,  # 29 -> 15 -> 8 -> 4 -> 2 -> 1
    "t3d_resnet50": 29,
    "t3d_efficientnet_b0": 31,  # 31 -> 16 -> 8 -> 4 -> 2 -> 1
}
SMALLEST_WINDOW = {"c3d_densenet3d": 15, "t3d_resnet50": 15, "t3d_efficientnet_b0": 16}


@pytest.mark.parametrize("name", list(SMALLEST_IMAGE))
def test_image_size_too_small_for_the_downsampling(name):
    smallest = SMALLEST_IMAGE[name]
    window = SMALLEST_WINDOW.get(name, 2)
    with pytest.raises(ValueError, match=f"image_size must be at least {smallest}"):
        FACTORIES[name](window=window, image_size=smallest - 1, width=0.125)
    with torch.device("meta"):
        model = FACTORIES[name](window=window, image_size=smallest, width=0.125)
        assert model(torch.empty(2, 3, window, smallest, smallest)).shape == (2,)


@pytest.mark.parametrize("name", list(SMALLEST_WINDOW))
def test_window_too_short_for_the_temporal_downsampling(name):
    smallest = SMALLEST_WINDOW[name]
    with pytest.raises(ValueError, match=f"window must be at least {smallest}"):
        FACTORIES[name](window=smallest - 1, **SMALL)
    with torch.device("meta"):
        model = FACTORIES[name](window=smallest, **SMALL)
        assert model(torch.empty(2, 3, smallest, 32, 32)).shape == (2,)


@pytest.mark.parametrize(
    ("factory", "argument", "value", "message"),
    [
        (vgg19_lstm, "lstm_layers", 0, "vgg19_lstm: lstm_layers must be >= 1, got 0"),
        (vgg19_lstm, "lstm_layers", 1.5, "vgg19_lstm: lstm_layers must be an int, got 1.5"),
        (
            c3d_attention_lstm,
            "lstm_layers",
            True,
            "c3d_attention_lstm: lstm_layers must be an int, got True",
        ),
        (
            t3d_efficientnet_b0,
            "stochastic_depth",
            1.0,
            "t3d_efficientnet_b0: stochastic_depth must be in [0, 1), got 1.0",
        ),
        (
            t3d_efficientnet_b0,
            "stochastic_depth",
            "0.2",
            "t3d_efficientnet_b0: stochastic_depth must be a number, got '0.2'",
        ),
        (t3d_resnet50, "ttl_depths", (), "t3d_resnet50: ttl_depths must hold at least one value"),
        (
            t3d_resnet50,
            "ttl_depths",
            (1, 0),
            "t3d_resnet50: every ttl_depths entry must be an int >= 1, got 0",
        ),
        (
            t3d_resnet50,
            "ttl_depths",
            "136",
            "t3d_resnet50: ttl_depths must be a sequence of ints, got '136'",
        ),
    ],
)
def test_family_specific_arguments_are_checked(factory, argument, value, message):
    with pytest.raises(ValueError) as info:
        factory(**SMALL, **{argument: value})
    assert str(info.value) == message


def test_an_argument_of_another_family_is_unknown():
    with pytest.raises(TypeError, match="stochastic_depth"):
        t3d_resnet50(**SMALL, stochastic_depth=0.1)
