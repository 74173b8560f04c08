"""Checkpoints: safetensors weights plus a JSON file with the configs and metadata.

A checkpoint ``stem`` is two files, ``stem.safetensors`` (tensors only, flat names such as
``physics.relation_encoder.layers.0.weight``) and ``stem.json`` (configs, recipe, metrics,
and the non-tensor part of an optimiser state). Nothing is ever unpickled.

The JSON names the SHA-256 of the weights it belongs with (``weights_sha256``), so a
pair from two different saves is never loaded as one: `save` writes both to temporary
files and renames the weights first, then the JSON, and `load` completes a save that was
cut between the two renames (the new JSON is still in its temporary file) or refuses the
pair. Checkpoints written before the digest (the shipped models') load unchecked.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_bytes
from safetensors.torch import save_file

log = logging.getLogger(__name__)

FORMAT_VERSION = 1


def stem_of(path: str | os.PathLike) -> Path:
    """Strip a ``.json`` or ``.safetensors`` suffix: the checkpoint's common stem.

    Any other dot in the name is part of the stem (``model-alpha0.25``)."""
    p = Path(path)
    for ext in (".json", ".safetensors"):
        if p.name.endswith(ext) and len(p.name) > len(ext):
            return p.with_name(p.name[: -len(ext)])
    return p


def weights_path(stem: str | os.PathLike) -> Path:
    """``stem.safetensors`` (appended, so a dotted stem keeps all of its name)."""
    s = stem_of(stem)
    return s.with_name(s.name + ".safetensors")


def meta_path(stem: str | os.PathLike) -> Path:
    """``stem.json`` (appended, so a dotted stem keeps all of its name)."""
    s = stem_of(stem)
    return s.with_name(s.name + ".json")


def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def save(
    stem: str | os.PathLike,
    tensors: dict[str, torch.Tensor],
    meta: dict[str, Any],
) -> Path:
    """Write ``stem.safetensors`` and ``stem.json`` as one pair (see the module docstring):
    a failure before the renames (a tensor or a JSON value that cannot be written) leaves
    the old pair as it was; a crash between them is completed by the next `load`.

    Returns the stem path.

    Raises:
        TypeError, ValueError: ``meta`` is not JSON-able (nothing was replaced).
    """
    stem = stem_of(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    weights, mpath = weights_path(stem), meta_path(stem)
    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    save_file(flat, str(_tmp(weights)))
    try:
        digest = hashlib.sha256(_tmp(weights).read_bytes()).hexdigest()
        text = json.dumps(
            {"format_version": FORMAT_VERSION, **meta, "weights_sha256": digest},
            indent=1, sort_keys=True,
        )  # fmt: skip
        _tmp(mpath).write_text(text)
    except BaseException:
        _tmp(weights).unlink(missing_ok=True)
        raise
    os.replace(_tmp(weights), weights)
    os.replace(_tmp(mpath), mpath)  # the pair is committed here
    return stem


def _read_meta(path: Path) -> dict[str, Any]:
    meta = json.loads(path.read_text())
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version must be {FORMAT_VERSION}")
    return meta


def load(stem: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a checkpoint written by ``save``.

    Raises:
        FileNotFoundError: if either file is missing.
        ValueError: if the JSON is not a checkpoint of a known format version, or it names
            other weights than the file holds (and no cut save can be completed).
    """
    stem = stem_of(stem)
    weights, mpath = weights_path(stem), meta_path(stem)
    for p in (weights, mpath):
        if not p.is_file():
            raise FileNotFoundError(f"checkpoint file missing: {p}")
    meta = _read_meta(mpath)
    data = weights.read_bytes()
    want = meta.get("weights_sha256")
    if want is not None:
        got = hashlib.sha256(data).hexdigest()
        if got != want:
            pending = _tmp(mpath)
            if pending.is_file() and _read_meta(pending).get("weights_sha256") == got:
                log.warning("%s: completing a save that was cut before its JSON", stem)
                os.replace(pending, mpath)
                meta = _read_meta(mpath)
            else:
                raise ValueError(
                    f"{weights}: the weights are not the ones {mpath.name} names (sha256 "
                    f"{got[:12]}..., expected {want[:12]}...): the pair comes from two saves"
                )
    return load_bytes(data), meta


def prefixed(prefix: str, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``{prefix.key: tensor}`` for a module state dict."""
    return {f"{prefix}.{k}": v for k, v in state.items()}


def unprefixed(prefix: str, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The entries of ``tensors`` under ``prefix.``, with the prefix removed."""
    n = len(prefix) + 1
    return {k[n:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}


def optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimiser state into tensors (for safetensors) and JSON-able rest.

    Shapes:
        -> ({"optim.<param>.<name>": tensor}, {"param_groups": [...], "scalars": {...}})
    """
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, float]] = {}
    for pid, st in sd["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{pid}.{name}"] = v
            else:
                scalars.setdefault(str(pid), {})[name] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_flat(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], rest: dict
) -> None:
    """Restore an optimiser state written by ``optimizer_to_flat``."""
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if not key.startswith("optim."):
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    for pid, st in rest.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(st)
    opt.load_state_dict({"state": state, "param_groups": rest["param_groups"]})
