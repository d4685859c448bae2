"""A run's dataset inputs across `bench runs export` and `import`: what the MLflow UI's
Dataset column shows.

A run trained here logs its dataset as an MLflow dataset input (`bench.lifecycle.describe`:
the dataset's name, the first 16 digits of its content hash as the digest, its folder as a
local source, the split as the input's context and the whole content hash as its tag). An
export writes each input to `run.json` as `inputs` (its source redacted like every other
path, `bench.store.redact`), and an import logs them again through MLflow's client. An
export written before inputs were exported has none: its runs' inputs are made again from
the tags every run carries (`bench.data_name`, `bench.data_hash`, `bench.split`), with the
dataset's reference (`NAME@HASH12`) as the source.
"""

from __future__ import annotations

import json
from pathlib import Path

#: MLflow's input tag that holds the context of a dataset input (training, a split name...).
CONTEXT_TAG = "mlflow.data.context"
#: The fields of one exported input, all strings except `tags` (a {str: str} object).
FIELDS = ("name", "digest", "source_type", "source", "tags")


def exported(run, keep_host: bool = False) -> list[dict]:
    """The dataset inputs of an MLflow run as run.json's `inputs`. A local source (the
    dataset's folder on the machine that trained the run) becomes the dataset's reference,
    `{"uri": "NAME@HASH12"}` (`reference`), unless `keep_host`."""
    inputs = getattr(run, "inputs", None)
    found = []
    for item in getattr(inputs, "dataset_inputs", None) or []:
        dataset, tags = item.dataset, {tag.key: tag.value for tag in item.tags or []}
        source = dataset.source
        if dataset.source_type == "local" and not keep_host:
            source = reference(dataset.name, tags.get("bench.data_hash") or dataset.digest)
        found.append({"name": dataset.name, "digest": dataset.digest,
                      "source_type": dataset.source_type, "source": source, "tags": tags})  # fmt: skip
    return found


def reference(name: str, content_hash: str) -> str:
    """A local dataset source that names the dataset, not a folder: `NAME@HASH12`, as an
    export names the dataset everywhere (`bench.store.redact`)."""
    return json.dumps({"uri": f"{name}@{content_hash[:12]}"})


def check(path: Path, value) -> None:
    """Refuse a malformed `inputs` field of `path` (run.json), naming the input and field."""
    if not isinstance(value, list):
        raise ValueError(f"{path}: field 'inputs' must be a list, got {value!r}")
    for number, item in enumerate(value):
        where = f"{path}: inputs[{number}]"
        if not isinstance(item, dict) or set(item) != set(FIELDS):
            raise ValueError(f"{where}: expected an object with the fields {list(FIELDS)}")
        for name in FIELDS[:-1]:
            if not isinstance(item[name], str) or not item[name]:
                raise ValueError(f"{where}: field {name!r} must be a non-empty string")
        tags = item["tags"]
        if not isinstance(tags, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in tags.items()
        ):
            raise ValueError(f"{where}: field 'tags' must map strings to strings")


def from_tags(meta: dict) -> list[dict]:
    """The dataset input of an exported run that has no `inputs` field, made from its tags
    as `bench.lifecycle.describe` logs it (none without a dataset name and hash)."""
    tags = meta["tags"]
    name, digest = tags.get("bench.data_name"), tags.get("bench.data_hash")
    if not name or not digest:
        return []
    input_tags = {"bench.data_hash": digest}
    if tags.get("bench.split"):
        input_tags[CONTEXT_TAG] = tags["bench.split"]
    return [{"name": name, "digest": digest[:16], "source_type": "local",
             "source": reference(name, digest), "tags": input_tags}]  # fmt: skip


def log(client, run_id: str, meta: dict) -> None:
    """Log the dataset inputs of exported run `meta` (its `inputs`, else `from_tags`) to
    run `run_id` of this store."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    wanted = meta["inputs"] if "inputs" in meta else from_tags(meta)
    datasets = [
        DatasetInput(Dataset(item["name"], item["digest"], item["source_type"], item["source"]),
                     tags=[InputTag(k, v) for k, v in sorted(item["tags"].items())])
        for item in wanted
    ]  # fmt: skip
    if datasets:
        client.log_inputs(run_id, datasets=datasets)


__all__ = ["CONTEXT_TAG", "FIELDS", "check", "exported", "from_tags", "log", "reference"]
