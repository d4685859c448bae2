"""What a published export leaves out: who ran it, on which machine, and where its files were.

`bench runs export` writes runs for others to read (results/<profile>/runs/ is committed).
By default (`--keep-host` keeps them) it leaves out:

- the tags `mlflow.user`, `bench.host` and `bench.timing_host` (`HOST_TAGS`);
- every absolute path in a tag, a parameter or `config.json`: the dataset's folder becomes
  its reference, `NAME@HASH` (the dataset's name and the first 12 digits of its content
  hash, which is what identifies it: docs/architecture.md, "The run cache"), and any other
  absolute path (a cache folder, a home) becomes `<path>`.

Nothing a table or the run cache reads changes: the configuration hash, the data hash and
the code version are tags of their own, and the metrics and predictions are untouched.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

#: Tags that name a person or a machine.
HOST_TAGS = frozenset({"mlflow.user", "bench.host", "bench.timing_host"})
#: An absolute POSIX path in free text (not the tail of a URL or of a relative path).
_ABSOLUTE = re.compile(r"(?<![\w.:/~-])/[^\s`'\"(),;]+")
HIDDEN = "<path>"


def dataset_reference(description: dict) -> tuple[str, str] | None:
    """(the dataset folder, `NAME@HASH12`) of a run's config.json, or None without one."""
    data = description.get("data") if isinstance(description, dict) else None
    if not isinstance(data, dict) or not data.get("path"):
        return None
    name, digest = data.get("name", "dataset"), str(data.get("content_hash", ""))[:12]
    return str(data["path"]), f"{name}@{digest}"


def redact_text(text: str, dataset: tuple[str, str] | None) -> str:
    """`text` with the dataset's folder as its reference and every other absolute path
    hidden."""
    if dataset is not None:
        text = text.replace(dataset[0], dataset[1])
    return _ABSOLUTE.sub(HIDDEN, text)


def redact_run(meta: dict, description: dict | None) -> dict:
    """A run.json's fields (`meta`) without HOST_TAGS and absolute paths."""
    dataset = dataset_reference(description or {})
    out = dict(meta)
    out["tags"] = {k: redact_text(v, dataset) for k, v in meta["tags"].items()
                   if k not in HOST_TAGS}  # fmt: skip
    out["params"] = {k: redact_text(v, dataset) for k, v in meta["params"].items()}
    if "inputs" in meta:  # a dataset input's source is the dataset's folder
        out["inputs"] = redact_json(meta["inputs"], dataset)
    return out


def redact_json(value, dataset: tuple[str, str] | None):
    """Every string of a JSON value (config.json) redacted as `redact_text` does."""
    if isinstance(value, str):
        return redact_text(value, dataset)
    if isinstance(value, list):
        return [redact_json(v, dataset) for v in value]
    if isinstance(value, dict):
        return {k: redact_json(v, dataset) for k, v in value.items()}
    return value


def redact_folder(run_folder: Path) -> None:
    """One exported run folder (run.json, artifacts/config.json) redacted in place."""
    config_path = run_folder / "artifacts" / "config.json"
    description = None
    if config_path.is_file():
        description = json.loads(config_path.read_text(encoding="utf-8"))
    meta = json.loads((run_folder / "run.json").read_text(encoding="utf-8"))
    dataset = dataset_reference(description or {})
    (run_folder / "run.json").write_text(
        json.dumps(redact_run(meta, description), indent=1, sort_keys=True) + "\n"
    )
    if description is not None:
        config_path.write_text(json.dumps(redact_json(description, dataset), indent=2) + "\n")


__all__ = ["HIDDEN", "HOST_TAGS", "dataset_reference", "redact_folder", "redact_json",
           "redact_run", "redact_text"]  # fmt: skip
