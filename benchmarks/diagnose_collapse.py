"""Where a collapsed run's signal dies: layer by layer, on its validation clips.

    python benchmarks/diagnose_collapse.py RUN_ID [--clips 128]

The run's `bench.collapsed` tag says that its predictions are constant; its per-epoch
evidence (`val_pred_spread`, `grad_norm/<group>`, `dead_units`) says when. This script says
where: it rebuilds the run's configuration (its model, profile, seed and every logged
setting), loads the weights the run logged (`model/state_dict.pt`) and, beside them, the
weights that the same seed draws at initialisation, and passes the first validation clips
through both. For every ReLU call site it prints the share of its channels that are never
> 0 on those clips, and for every top-level child of the network the spread of its output
across clips (the std over clips, averaged over features, divided by the mean |value|):
0 where every clip gives the same output, so where the input's information is gone.

It changes nothing: no run is started and nothing is written to the store.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def configuration(run_id: str):
    """The run's RunConfig, as its `config.json` logged it, and the path of its weights."""
    import mlflow

    from bench.recipe.config import RunConfig

    def artifact(path: str) -> Path:
        return Path(mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=path))

    logged = json.loads(artifact("config.json").read_text())["config"]
    logged["budgets"] = tuple(logged["budgets"])
    return RunConfig(**logged), artifact("model/state_dict.pt")


def _spread(values) -> float:
    x = values.detach().double().flatten(1)
    scale = x.abs().mean().item()
    return x.std(dim=0).mean().item() / scale if scale > 0 else 0.0


def profile_network(model, clips) -> tuple[dict, dict]:
    """({ReLU call site: (dead share, spread of its channel means)}, {module: spread of its
    output}) on `clips`, for the modules two levels deep at most."""
    import torch
    import torch.nn as nn

    alive: dict[str, torch.Tensor] = {}
    calls: defaultdict[str, int] = defaultdict(int)
    outputs: dict[str, list] = defaultdict(list)
    means: dict[str, list] = defaultdict(list)  # per ReLU call site: (samples, channels)
    handles = [model.register_forward_pre_hook(lambda m, a: calls.clear())]

    def relu_hook(name):
        def seen(module, args, out):
            key = f"{name}#{calls[name]}"
            calls[name] += 1
            dims = [d for d in range(out.ndim) if d != 1]
            now = out.detach().amax(dim=dims) > 0
            alive[key] = now if key not in alive else alive[key] | now
            means[key].append(out.detach().flatten(2).mean(2) if out.ndim > 2 else out.detach())

        return seen

    def child_hook(name):
        def seen(module, args, out):
            out = out[0] if isinstance(out, tuple) else out
            outputs[name].append(out.detach()[:, -1] if out.ndim == 3 else out.detach())

        return seen

    for name, module in model.named_modules():
        if isinstance(module, nn.ReLU):
            handles.append(module.register_forward_hook(relu_hook(name)))
    for name, child in model.named_modules():
        if name and name.count(".") <= 1 and not isinstance(child, nn.ReLU | nn.Dropout):
            handles.append(child.register_forward_hook(child_hook(name)))
    model.eval()
    with torch.no_grad():
        for start in range(0, clips.shape[0], 16):
            model(clips[start : start + 16])
    for handle in handles:
        handle.remove()
    dead = {k: (float((~v).float().mean()), _spread(torch.cat(means[k]))) for k, v in alive.items()}
    spread = {k: (_spread(torch.cat(v)), torch.cat(v).abs().mean().item())
              for k, v in outputs.items() if v and v[0].ndim >= 2}  # fmt: skip
    return dead, spread


def validation_clips(config, n: int):
    """The first `n` validation clips, standardised as the run saw them (no augmentation)."""
    from bench.recipe.prepare import decode_frames, fit_normalisation, prepare_data
    from bench.recipe.runtime import Runtime
    from bench.recipe.train import Batches, _prepare

    data = prepare_data(config, progress=False)
    decode_frames(config, data, progress=False)
    norm = fit_normalisation(data)
    targets = np.asarray(norm.force.transform(data.frames["force"].to_numpy(np.float64)),
                         dtype=np.float32)  # fmt: skip
    runtime = Runtime.create("cpu", "off", False, 1)
    batches = Batches(config, data, targets)
    chunks = []
    for batch in batches.loader(data.split.val):
        chunks.append(_prepare(batch, runtime, norm.image)[0])
        if sum(c.shape[0] for c in chunks) >= n:
            break
    import torch

    return torch.cat(chunks)[:n], runtime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_id")
    parser.add_argument("--clips", type=int, default=128)
    args = parser.parse_args()
    import torch

    from bench.recipe.train import build_model

    torch.set_num_threads(1)
    config, weights = configuration(args.run_id)
    clips, runtime = validation_clips(config, args.clips)
    fresh = build_model(config, runtime)
    trained = build_model(config, runtime)
    trained.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    results = {"init": profile_network(fresh, clips), "trained": profile_network(trained, clips)}
    print(f"run {args.run_id}: {config.model} lr {config.lr} seed {config.seed}, "
          f"{clips.shape[0]} validation clips {tuple(clips.shape[1:])}")  # fmt: skip
    print(f"{'ReLU call site':36} {'dead: init':>10} {'trained':>8} {'spread: init':>13} "
          f"{'trained':>8}")  # fmt: skip
    init, trained = results["init"][0], results["trained"][0]
    for key in init:
        after = trained.get(key, (1.0, 0.0))
        print(f"{key:36} {init[key][0]:10.3f} {after[0]:8.3f} {init[key][1]:13.4f} {after[1]:8.4f}")
    print(f"{'module output':36} {'spread: init':>13} {'trained':>8} {'mean |x|: init':>15} "
          f"{'trained':>8}")  # fmt: skip
    init, trained = results["init"][1], results["trained"][1]
    for key in init:
        after = trained.get(key, (0.0, 0.0))
        print(f"{key:36} {init[key][0]:13.4f} {after[0]:8.4f} {init[key][1]:15.4f} {after[1]:8.4f}")


if __name__ == "__main__":
    main()
