"""What a run records of its own health, beside its losses: whether it still learns or has
collapsed to a constant (docs/architecture.md, "What a run knows of its collapse").

Per epoch (the epoch record that `fit` hands to the harness):

    val_pred_spread     std(predictions) / std(targets) on the validation fold: 0 for a
                        constant predictor, about 1 for a good one (`prediction_spread`)
    grad_norm/<group>   the L2 norm of the gradients of each top-level child of the network,
                        after `backward()`, averaged over the epoch's steps (`GradientNorms`)
    dead_units          the fraction of the ReLU units (a channel, dim 1, of a ReLU's output
                        at one call site) that are never > 0 on any validation clip
                        (`DeadUnits`); a network without `nn.ReLU` modules logs none

After testing, the test fold's spread (`test_pred_spread`) decides the run's verdict:
collapsed when it is below `COLLAPSE_SPREAD` (`is_collapsed`).

None of these changes a number of the run: the gradients are read, never written, and the
hooks only look at the validation pass's activations. torch is imported where it is used, so
that the tables and the results page read `COLLAPSE_SPREAD` without loading it.
"""

from __future__ import annotations

import math
import weakref
from collections import defaultdict
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch
    import torch.nn as nn

#: A run is collapsed when its test predictions vary by less than 1% of the targets' spread
#: (std(predictions) / std(targets) < 0.01): its R2 is then that of a constant, not a
#: measurement. On the committed quick Table 1 (test target std 0.245) the degenerate rows
#: lie below it (VGG19, a saturated sigmoid predicting exactly 0.0: spread 0 in all three
#: seeds; VGG19 + LSTM, predicting the mean: 4e-7, 1.3e-6 and 0.0029), and the weakest row
#: that learns something lies well above it (TDL full on 10% of the targets, R2 -0.014:
#: 0.049 to 0.088); every other row is above 0.69.
COLLAPSE_SPREAD = 0.01


def prediction_spread(y_true, y_pred) -> float:
    """std(y_pred) / std(y_true) (population standard deviations); NaN when the targets do
    not vary (no scale to measure the predictions against)."""
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    if y_true.shape != y_pred.shape or y_true.ndim != 1 or y_true.size == 0:
        raise ValueError(f"expected two 1-D arrays of the same non-zero length, got "
                         f"{y_true.shape} and {y_pred.shape}")  # fmt: skip
    scale = float(np.std(y_true))
    return float(np.std(y_pred)) / scale if scale > 0 else float("nan")


def is_collapsed(spread: float) -> bool:
    """Whether predictions of this spread are constant within `COLLAPSE_SPREAD`; a NaN
    spread (targets that do not vary) is no evidence of a collapse."""
    return math.isfinite(spread) and spread < COLLAPSE_SPREAD


def network(model: nn.Module) -> nn.Module:
    """The network inside a DistributedDataParallel or `torch.compile` wrapper (itself
    otherwise)."""
    import torch.nn as nn
    from torch.nn.parallel import DistributedDataParallel

    while True:
        if isinstance(model, DistributedDataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod") and isinstance(model._orig_mod, nn.Module):
            model = model._orig_mod
        else:
            return model


class GradientNorms:
    """Per top-level child of the network (`named_children`, a wrapper looked through), the
    L2 norm of its parameters' gradients, summed over the steps `add` is called at.

    `add` is one pass over the gradients after `backward()` (and before the optimiser
    steps): one fused norm per gradient tensor (`torch._foreach_norm`, what
    `torch.nn.utils.clip_grad_norm_` uses), their squares summed by group, all kept on the
    device, so that no step waits for it. A child without parameters has no group; a
    parameter without a gradient adds nothing."""

    def __init__(self, model: nn.Module) -> None:
        groups = [(name, [p for p in child.parameters() if p.requires_grad])
                  for name, child in network(model).named_children()]  # fmt: skip
        self.groups = [(name, params) for name, params in groups if params]
        self._params = [(p, i) for i, (_, params) in enumerate(self.groups) for p in params]
        self._index: dict[tuple[int, ...], torch.Tensor] = {}  # group of each gradient
        self._sum: torch.Tensor | None = None
        self.steps = 0

    def add(self) -> None:
        """Add this step's norms (call it after `backward()`)."""
        import torch

        if not self.groups:
            return
        present = [(p.grad, i) for p, i in self._params if p.grad is not None]
        device = self._params[0][0].device
        step = torch.zeros(len(self.groups), device=device)
        if present:
            grads, groups = zip(*present)
            if groups not in self._index:  # the same every step, unless a gradient is missing
                self._index[groups] = torch.tensor(groups, device=device)
            squares = torch.stack(torch._foreach_norm(list(grads))).to(device, torch.float32) ** 2
            step = step.index_add_(0, self._index[groups], squares).sqrt_()
        self._sum = step if self._sum is None else self._sum + step
        self.steps += 1

    def means(self) -> dict[str, float]:
        """`grad_norm/<group>`: each group's norm averaged over the steps (none without any)."""
        if self._sum is None:
            return {}
        values = (self._sum / self.steps).cpu().tolist()
        return {f"grad_norm/{name}": v for (name, _), v in zip(self.groups, values)}


# The training pass and the validation pass of an epoch are two calls that `fit` makes; the
# training pass leaves its gradient norms here, by network, and the validation pass puts
# them in the epoch's evidence (`epoch_evidence`).
_EPOCH_GRADIENTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def note_gradients(model: nn.Module, norms: GradientNorms) -> None:
    """Keep the epoch's gradient norms of `model`'s network until `epoch_evidence`."""
    _EPOCH_GRADIENTS[network(model)] = norms.means()


class DeadUnits:
    """Forward hooks on every `nn.ReLU` of a network, for one pass over clips (a `with`
    block); `fraction` is then the share of its units that never activated.

    A unit is a channel (dim 1) of a ReLU's output (the whole output of a 1-D one); it is
    dead when it is never > 0 on any clip. A ReLU module called several times in one
    forward pass (a ResNet block's `self.relu`) counts each call site as units of its own:
    the units are keyed by (module, its call number within the forward pass)."""

    def __init__(self, model: nn.Module) -> None:
        self.model = network(model)
        self.active: dict[tuple[str, int], torch.Tensor] = {}
        self._calls: defaultdict[str, int] = defaultdict(int)
        self._handles: list = []

    def __enter__(self) -> DeadUnits:
        import torch.nn as nn

        relus = [(n, m) for n, m in self.model.named_modules() if isinstance(m, nn.ReLU)]
        if relus:
            self._handles.append(self.model.register_forward_pre_hook(self._new_pass))
        for name, module in relus:
            self._handles.append(module.register_forward_hook(self._hook(name)))
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles.clear()

    def _new_pass(self, module, args) -> None:
        self._calls.clear()

    def _hook(self, name: str):
        def seen(module, args, output: torch.Tensor) -> None:
            call = self._calls[name]
            self._calls[name] += 1
            values = output.detach()
            dims = [d for d in range(values.ndim) if d != 1]
            now = (values.amax(dim=dims) > 0) if values.ndim > 1 else (values > 0).any()[None]
            key = (name, call)
            self.active[key] = now if key not in self.active else self.active[key] | now

        return seen

    @property
    def units(self) -> int:
        return sum(int(a.numel()) for a in self.active.values())

    def fraction(self) -> float | None:
        """Dead units / all units seen; None when no ReLU ran."""
        if not self.active:
            return None
        dead = sum(int((~a).sum()) for a in self.active.values())
        return dead / self.units


def epoch_evidence(model: nn.Module, y_true, y_pred, units: DeadUnits | None) -> dict:
    """The epoch's evidence for its record: `val_pred_spread`, `dead_units` (when the
    network has ReLU units) and the training pass's `grad_norm/<group>` (`note_gradients`)."""
    evidence = {"val_pred_spread": prediction_spread(y_true, y_pred)}
    dead = None if units is None else units.fraction()
    if dead is not None:
        evidence["dead_units"] = dead
    evidence.update(_EPOCH_GRADIENTS.pop(network(model), {}))
    return evidence
