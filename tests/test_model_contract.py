"""The model contract (docs/architecture.md, "The model contract"), for every registered model.

Parametrised over `bench.registry.list_models()` (timm's test style): a model registered
tomorrow is held to the contract without a line changed here. CPU, small size (window 32,
32x32 images, width 1/8, batch 2); the paper-size build runs on the meta device, which
allocates nothing and runs shapes only, and once for real (slow).

The helpers of `bench.contract` themselves are tested at the end.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn as nn

from bench import contract, registry

MODELS = registry.list_models()
SMALL = {"window": 32, "image_size": 32, "width": 0.125}
BATCH = 2
CONTRACT_ARGUMENTS = ("window", "image_size", "width", "dropout")


def build(name: str, **overrides) -> nn.Module:
    torch.manual_seed(0)
    return registry.create_model(name, **{**SMALL, **overrides})


def random_clip(kind: str, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    draw = torch.rand if kind == "uniform" else torch.randn
    shape = (BATCH, 3, SMALL["window"], SMALL["image_size"], SMALL["image_size"])
    return draw(*shape, generator=generator)


# ---- what every model accepts ---------------------------------------------------------------


@pytest.mark.parametrize("name", MODELS)
def test_every_model_takes_the_contract_arguments(name):
    accepted = registry.model_arguments(name)
    assert set(CONTRACT_ARGUMENTS) <= set(accepted)
    assert "name" not in accepted  # TDL's name for messages is set by its factories


PAPER_SIZE = {"window": 32, "image_size": 112, "width": 1.0}


@pytest.mark.parametrize("name", MODELS)
def test_builds_and_runs_at_the_papers_size(name):
    with torch.device("meta"):
        model = registry.create_model(name, **PAPER_SIZE)
        force = model(torch.empty(1, 3, 32, 112, 112))
    assert force.shape == (1,)


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_one_real_forward_at_the_papers_size(name):
    """The published network (width 1.0), one clip of 32 frames at 112x112, on the CPU."""
    torch.manual_seed(0)
    model = registry.create_model(name, **PAPER_SIZE).eval()
    clip = torch.randn(1, 3, 32, 112, 112, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        force = model(clip)
    assert force.shape == (1,) and force.dtype == torch.float32
    assert 0 < force.item() < 1


# ---- (B, 3, T, H, W) -> (B,), finite, strictly inside (0, 1) ---------------------------------


@pytest.mark.parametrize("kind", ["uniform", "normal"])
@pytest.mark.parametrize("name", MODELS)
def test_untrained_eval_output_is_finite_and_strictly_inside_0_1(name, kind):
    """Strictly: a sigmoid that rounds to 0.0 or 1.0 in float32 has a zero gradient and a
    loss that cannot move it (an untrained `t3d_resnet50` once gave exactly 1.0 here)."""
    model = build(name).eval()
    with torch.no_grad():
        force = model(random_clip(kind))
    assert force.shape == (BATCH,)
    assert force.dtype == torch.float32
    assert bool(torch.isfinite(force).all())
    assert 0 < force.min().item() and force.max().item() < 1
    # Far from saturation, too: weights start so that the logit is small (|logit| < 1).
    logit = torch.logit(force.double())
    assert logit.abs().max().item() < 1


@pytest.mark.parametrize("name", MODELS)
def test_gradients_reach_every_parameter(name):
    """Every trainable parameter gets a gradient; the first conv and the regression layer a
    non-zero one. (Inside a residual branch whose last norm starts at zero the gradient is
    zero at the first step, by design: that is what starts the block as the identity.)"""
    model = build(name).train()
    force = model(random_clip("normal"))
    assert force.shape == (BATCH,)
    ((force - torch.tensor([0.2, 0.7])) ** 2).mean().backward()
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    assert trainable
    assert [n for n, p in trainable if p.grad is None] == []
    assert [n for n, p in trainable if not bool(torch.isfinite(p.grad).all())] == []
    first = next(m for m in model.modules() if isinstance(m, nn.Conv2d | nn.Conv3d))
    last = [m for m in model.modules() if isinstance(m, nn.Linear)][-1]
    for parameter in (first.weight, last.weight, last.bias):
        assert parameter.grad.abs().sum().item() > 0


@pytest.mark.parametrize("name", MODELS)
def test_the_same_seed_gives_the_same_weights(name):
    first, second = build(name).state_dict(), build(name).state_dict()
    assert first.keys() == second.keys()
    assert [k for k in first if not torch.equal(first[k], second[k])] == []


# ---- bad arguments: ValueError naming the model and the argument ------------------------------

BAD_ARGUMENTS = [
    ("width", 0),
    ("width", -0.5),
    ("width", "abc"),
    ("width", math.nan),
    ("width", math.inf),
    ("window", 0),
    ("window", 16.0),
    ("window", None),
    ("dropout", 1.5),
    ("dropout", -0.1),
    ("dropout", "0.5"),
    ("image_size", True),
    ("image_size", 0),
]


@pytest.mark.parametrize(("argument", "value"), BAD_ARGUMENTS)
@pytest.mark.parametrize("name", MODELS)
def test_bad_contract_arguments_raise_value_error_naming_model_and_argument(name, argument, value):
    with pytest.raises(ValueError, match=rf"^{name}: {argument} must ") as info:
        registry.create_model(name, **{**SMALL, argument: value})
    assert repr(value) in str(info.value) or str(value) in str(info.value)


@pytest.mark.parametrize("name", MODELS)
def test_a_wrong_type_is_named_before_a_wrong_range(name):
    with pytest.raises(ValueError, match=rf"^{name}: width must be a number, got 'abc'$"):
        registry.create_model(name, **{**SMALL, "window": 0, "width": "abc"})


@pytest.mark.parametrize("name", MODELS)
def test_an_unknown_argument_is_pythons_type_error(name):
    with pytest.raises(TypeError, match="no_such_argument"):
        registry.create_model(name, **SMALL, no_such_argument=1)


# ---- bench.contract's helpers -------------------------------------------------------------------


def test_scale_channels_rounds_and_keeps_min_of_the_published_width_and_8():
    assert contract.scale_channels(64, 0.125) == 8
    assert contract.scale_channels(160, 0.125) == 20
    assert contract.scale_channels(180, 0.125) == 22  # 22.5 rounds to even
    assert contract.scale_channels(20, 0.125) == 8  # 2.5 would be: the floor holds
    assert contract.scale_channels(32, 0.01) == 8
    assert contract.scale_channels(4, 0.125) == 4  # narrower than 8 as published: kept
    assert contract.scale_channels(1, 0.125) == 1  # an attention score
    assert contract.scale_channels(6, 2.0) == 12
    assert [contract.scale_channels(c, 1.0) for c in (1, 4, 8, 20, 2048)] == [1, 4, 8, 20, 2048]
    assert contract.MIN_CHANNELS == 8


def test_ratio_channels_rounds_and_keeps_one_channel():
    assert contract.ratio_channels(64, 1 / 8) == 8
    assert contract.ratio_channels(20, 1 / 8) == 2  # 2.5 rounds to even
    assert contract.ratio_channels(3, 0.01) == 1


#: Parameters of each model at the paper's size (window 32, 112 px, width 1.0), as
#: `bench list` reported them before the width floor: scaling down never changes them.
PAPER_SIZE_PARAMETERS = {
    "vgg19": 139_574_337, "resnet50": 23_510_081, "vgg19_lstm": 22_126_145,
    "resnet50_lstm": 28_755_521, "c3d_attention_lstm": 29_795_080,
    "c3d_densenet3d": 11_287_553, "t3d_efficientnet_b0": 5_964_733,
    "t3d_resnet50": 65_701_569, "tdl_full": 33_560_521, "tdl_simplified": 8_409_701,
}  # fmt: skip
#: The Table 4 and 5 ablations whose size differs from their model's (only the channel ratio
#: gamma and the pathways change a parameter): (model, arguments) -> parameters at the paper's size.
ABLATION_PARAMETERS = {
    ("tdl_simplified", (("gamma", 1 / 4),)): 9_252_777,
    ("tdl_simplified", (("gamma", 1 / 2),)): 12_014_897,
    ("tdl_simplified", (("gamma", 1 / 16),)): 8_122_659,
    ("tdl_full", (("pathways", "scene"),)): 31_636_545,
    ("tdl_full", (("pathways", "action"),)): 514_409,
}


def _convolutions(model: nn.Module) -> dict[str, nn.Module]:
    return {n: m for n, m in model.named_modules() if isinstance(m, (nn.Conv2d, nn.Conv3d))}


@pytest.mark.parametrize("name", MODELS)
def test_the_paper_size_parameter_count_is_the_published_networks(name):
    if name not in PAPER_SIZE_PARAMETERS:
        pytest.skip(f"{name}: a model of a plug-in, with no published count here")
    with torch.device("meta"):
        model = registry.create_model(name, window=32, image_size=112, width=1.0)
    assert sum(p.numel() for p in model.parameters()) == PAPER_SIZE_PARAMETERS[name]


@pytest.mark.parametrize(("name", "arguments"), list(ABLATION_PARAMETERS))
def test_the_paper_size_parameter_count_of_an_ablation_is_unchanged(name, arguments):
    with torch.device("meta"):
        model = registry.create_model(name, window=32, image_size=112, width=1.0,
                                      **dict(arguments))  # fmt: skip
    assert sum(p.numel() for p in model.parameters()) == ABLATION_PARAMETERS[(name, arguments)]


@pytest.mark.parametrize("width", [0.125, 0.25, 0.5, 1.0])
@pytest.mark.parametrize("name", MODELS)
def test_no_convolution_is_narrower_than_min_of_its_published_width_and_8(name, width):
    """Every convolution of the model at `width` against the same-named one of the published
    network (width 1.0): at least min(its published width, 8) channels, in and out; and the
    same convolutions (a block whose widths a reduced width makes equal keeps its projection
    shortcut, as published)."""
    with torch.device("meta"):
        published = _convolutions(registry.create_model(name, window=32, image_size=32))
        scaled = _convolutions(registry.create_model(name, window=32, image_size=32, width=width))
    assert scaled.keys() == published.keys()
    for layer, conv in scaled.items():
        full = published[layer]
        for side in ("out_channels", "in_channels"):
            floor = min(getattr(full, side), contract.MIN_CHANNELS)
            assert getattr(conv, side) >= floor, (layer, side, getattr(conv, side), floor)


def test_reduced_extent_and_check_extent():
    reductions = [(7, 2, 3), (3, 2, 1)]
    assert contract.reduced_extent(32, reductions) == [32, 16, 8]
    contract.check_extent("m", "image_size", 1, reductions)
    with pytest.raises(ValueError, match=r"window=0 is too small for m: .*at least 1"):
        contract.check_extent("m", "window", 0, reductions)


@pytest.mark.parametrize(
    ("check", "value", "message"),
    [
        (contract.check_positive_int, 2.0, "m: n must be an int, got 2.0"),
        (contract.check_positive_int, False, "m: n must be an int, got False"),
        (contract.check_positive_int, 0, "m: n must be >= 1, got 0"),
        (contract.check_positive_number, "1", "m: n must be a number, got '1'"),
        (contract.check_positive_number, 0.0, "m: n must be > 0, got 0.0"),
        (contract.check_probability, 1, "m: n must be in [0, 1), got 1"),
        (contract.check_positive_ints, "13", "m: n must be a sequence of ints, got '13'"),
        (contract.check_positive_ints, (), "m: n must hold at least one value"),
        (contract.check_positive_ints, (1, 0), "m: every n entry must be an int >= 1, got 0"),
    ],
)
def test_checks_raise_value_error_with_model_and_argument(check, value, message):
    with pytest.raises(ValueError) as info:
        check("m", "n", value)
    assert str(info.value) == message


def test_check_choice_and_lengths():
    contract.check_choice("m", "mode", "a", ("a", "b"))
    with pytest.raises(ValueError, match=r"^m: mode must be one of \('a', 'b'\), got 'c'$"):
        contract.check_choice("m", "mode", "c", ("a", "b"))
    assert contract.check_positive_ints("m", "k", [1, 3], length=2) == (1, 3)
    with pytest.raises(ValueError, match=r"^m: k needs 3 values, got 2: \(1, 3\)$"):
        contract.check_positive_ints("m", "k", [1, 3], length=3)


class _Residual(nn.Module):
    def __init__(self, channels: int, residual: bool = True) -> None:
        super().__init__()
        self.residual = residual
        self.conv = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.branch = nn.Sequential(nn.Conv2d(channels, channels, 1), nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.branch(self.conv(x))
        return out + x if self.residual else out


def _toy() -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(3, 4, 3),
        nn.BatchNorm2d(4),
        _Residual(4),
        _Residual(4, residual=False),
        nn.Flatten(),
        nn.Linear(4, 1),
    )


def test_zero_init_final_norm_by_name_or_function():
    model = _toy()
    assert contract.zero_init_final_norm(model, {_Residual: "branch.1"}) == 2
    assert not model[2].branch[1].weight.any() and not model[3].branch[1].weight.any()

    model = _toy()
    only_residual = {_Residual: lambda block: block.branch[1] if block.residual else None}
    assert contract.zero_init_final_norm(model, only_residual) == 1
    assert not model[2].branch[1].weight.any()
    assert model[3].branch[1].weight.all()
    assert model[1].weight.all()  # a norm outside the blocks is left alone

    with pytest.raises(TypeError, match="should be a batch norm, found Conv2d"):
        contract.zero_init_final_norm(_toy(), {_Residual: "conv"})


def test_zero_init_draws_no_random_numbers():
    """The same seed gives the same weights with or without residual blocks named, but for
    the zeroed norms: models without residual blocks keep their weights bit for bit."""
    states, rng_after = [], []
    for residual_blocks in (None, {_Residual: "branch.1"}):
        torch.manual_seed(0)
        model = _toy()
        contract.initialise_weights(model, residual_blocks=residual_blocks)
        states.append(model.state_dict())
        rng_after.append(torch.get_rng_state())
    plain, zeroed = states
    assert [k for k in plain if not torch.equal(plain[k], zeroed[k])] == [
        "2.branch.1.weight",
        "3.branch.1.weight",
    ]
    assert torch.equal(rng_after[0], rng_after[1])
