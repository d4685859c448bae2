"""What is refused before a run exists (or continues): a `--resume` id the store does not hold,
a checkpoint damaged since its epoch was written, and a model that breaks the output
contract. Both raise a ValueError naming the argument, which the
`bench run` command prints in one line (exit 2), with no MLflow run left behind.

Orchestration, not recipe: this module is outside the code fingerprint (it decides whether a
run starts, never what it computes).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from bench.recipe.config import RunConfig

#: The checkpoint's keys that `bench.recipe.checkpoint.load_checkpoint` reads.
CHECKPOINT_KEYS = ("model", "optimizer", "state", "torch_rng")


def _digest_path(checkpoint: Path) -> Path:
    return checkpoint.with_name(checkpoint.name + ".sha256")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def record_checkpoint_digest(checkpoint: Path) -> None:
    """Write the sha256 of the checkpoint just saved beside it (`<name>.sha256`)."""
    if checkpoint.exists():
        _digest_path(checkpoint).write_text(_sha256(checkpoint) + "\n")


def verify_checkpoint(checkpoint: Path, run_id: str, state: str) -> None:
    """Refuse, in one line, a checkpoint that `--resume` could not continue from: its bytes
    differ from the digest recorded when its epoch ended (overwritten, truncated), or it
    does not load as a checkpoint, or its contents differ from the checksum written inside
    it (which guards every checkpoint, a digest beside it or not). The run keeps its state
    (`state`)."""
    from bench.recipe.checkpoint import CheckpointError, read_checkpoint

    def refuse(why: str) -> None:
        raise ValueError(f"--resume {run_id}: the checkpoint {checkpoint} {why}; the run stays "
                         f"{state}. Start the configuration anew (without --resume)")  # fmt: skip

    recorded = _digest_path(checkpoint)
    if recorded.exists() and recorded.read_text().strip() != _sha256(checkpoint):
        refuse("has changed since its epoch was recorded (its sha256 differs)")
    try:
        payload = read_checkpoint(checkpoint)
    except CheckpointError:
        refuse("differs from the sha256 written inside it when it was saved")
    except Exception as err:  # truncated or not a torch file: any loader error
        refuse(f"does not load ({type(err).__name__}: {str(err).splitlines()[0][:200]})")
    if not isinstance(payload, dict) or not set(CHECKPOINT_KEYS) <= set(payload):
        refuse(f"is not a checkpoint of a run (expected the keys {', '.join(CHECKPOINT_KEYS)})")


def resumed_run(resume: str):
    """The run `--resume` names, or a ValueError naming it: MLflow answers an unknown id
    with an exception whose traceback says less than this."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from bench.store.tracking import open_store

    uri = open_store()
    try:
        return MlflowClient().get_run(resume)
    except MlflowException as err:
        reason = str(err.message).splitlines()[0] if str(err.message) else type(err).__name__
        raise ValueError(f"--resume {resume}: no such run in the tracking store {uri} "
                         f"({reason})") from None  # fmt: skip


def check_model_output(config: RunConfig, runtime) -> None:
    """Refuse a model that breaks the output contract before any run exists: on a batch of
    two standardised random clips of the run's window and size (eval mode, no grad), the
    output must be a tensor of shape (2,) with every value strictly inside (0, 1)
    (docs/architecture.md, "The model contract"). A wrong shape would otherwise fail deep in
    the loss, and an output outside (0, 1) would train to a meaningless R2 without a word.
    A model that raises while it is built or run is no answer to judge: it is left to the
    run, which fails with that error and records it (FAILED, `bench.error`), as it always
    has. The global RNG is left as it was (the recipe seeds the model it trains anyway)."""
    import torch

    from bench.registry import create_model

    shape = (2, 3, config.window, config.image_size, config.image_size)
    clips = torch.randn(shape, generator=torch.Generator().manual_seed(0))
    try:
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            model = runtime.model(create_model(config.model, **config.model_kwargs())).eval()
            output = model(runtime.inputs(clips.to(runtime.device)))
    except Exception:  # a model file's code may raise anything; the run reports it
        return
    problem = output_problem(output, len(clips))
    if problem is not None:
        raise ValueError(
            f"model {config.model}: expected an output of shape ({len(clips)},) in (0, 1) "
            f"(a sigmoid) on clips of shape {shape}, got {problem}"
        )


def output_problem(output, batch: int) -> str | None:
    """What is wrong with a model's output for a batch of `batch` clips, or None."""
    import torch

    if not isinstance(output, torch.Tensor):
        return f"a {type(output).__name__}, not a tensor"
    if tuple(output.shape) != (batch,):
        return f"shape {tuple(output.shape)}"
    values = output.detach().float()
    if not torch.isfinite(values).all():
        return f"non-finite values {values.tolist()}"
    if not ((values > 0) & (values < 1)).all():
        return f"values {values.min().item():.4g} .. {values.max().item():.4g}"
    return None
