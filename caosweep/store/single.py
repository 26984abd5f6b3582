"""A single simulation stored as a one-job results file (the same schema as a sweep)."""

from __future__ import annotations

from pathlib import Path

from caosweep.params import params_of_config
from caosweep.store.hdf5 import append_records, create_file, record_from_result
from caosweep.store.provenance import provenance, text_hash


def write_single_result(path, cfg, result) -> None:
    """Write ``result`` of the job ``cfg`` to ``path`` (replacing it atomically)."""
    text = cfg.to_json()
    key = text_hash(text)[:16]
    attrs = provenance(text, cfg.run.seed, "simulate")
    attrs["axes"] = "[]"
    attrs["config_json"] = text
    jobs = {"key": [key], "index": [0], "seed": [cfg.run.seed],
            **{name: [v] for name, v in params_of_config(cfg).items()}}
    path = Path(path)
    tmp = path.with_name(path.name + ".new")
    create_file(tmp, attrs, {}, jobs)
    append_records(tmp, [record_from_result(key, result)])
    tmp.replace(path)
