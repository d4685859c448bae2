"""Every row of Tables 2 and 4 resolves at the smoke profile to a configuration whose model
trains: one optimiser step on a batch of the row's own size, window and image size.

The trained smoke store (tests/stores.py `TRAINED`) trains Tables 1, 3 and 5 for real, but
not Tables 2 and 4, which nothing of the tests reads from it; this is what those tables'
rows add to the rows trained there: their models (the 3-D baselines) and their settings
(Table 4's alpha, beta, gamma and batch sizes)."""

from __future__ import annotations

import pytest
import torch

from bench.lifecycle import harness
from bench.lifecycle.preflight import output_problem
from bench.recipe.config import PROFILES
from bench.registry import create_model
from bench.tables import TABLES

ROWS = [(number, row.key) for number in ("2", "4") for row in TABLES[number].rows]


@pytest.mark.parametrize(("number", "key"), ROWS, ids=[f"table{n}-{k}" for n, k in ROWS])
def test_the_row_resolves_and_its_model_takes_a_training_step(number, key):
    row = TABLES[number].row(key)
    config = harness.resolve_config(row.model, profile="smoke", window=row.window,
                                    sets=row.run_sets(PROFILES["smoke"]))  # fmt: skip
    torch.manual_seed(0)
    model = create_model(config.model, **config.model_kwargs()).train()
    shape = (config.batch_size, 3, config.window, config.image_size, config.image_size)
    generator = torch.Generator().manual_seed(1)
    clips = torch.randn(shape, generator=generator)
    target = torch.rand(config.batch_size, generator=generator)

    output = model(clips)
    # The output contract (one force per clip, inside (0, 1)), as `bench run` checks it.
    assert output_problem(output, config.batch_size) is None, (number, key)
    loss = torch.nn.functional.mse_loss(output, target)
    loss.backward()
    grads = {name: p.grad for name, p in model.named_parameters() if p.requires_grad}
    missing = sorted(name for name, grad in grads.items() if grad is None)
    assert not missing, (number, key, missing[:5])  # every parameter takes part
    assert all(torch.isfinite(grad).all() for grad in grads.values()), (number, key)
    assert any(grad.abs().sum() > 0 for grad in grads.values()), (number, key)

    before = [p.detach().clone() for p in model.parameters()]
    torch.optim.SGD(model.parameters(), lr=0.1).step()
    moved = sum(not torch.equal(a, p) for a, p in zip(before, model.parameters(), strict=True))
    assert moved > 0, (number, key)
