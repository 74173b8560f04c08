"""Checkpoints: safetensors weights plus a JSON file with the configs and metadata.

A checkpoint ``stem`` is two files, ``stem.safetensors`` (tensors only, flat names such as
``physics.relation_encoder.layers.0.weight``) and ``stem.json`` (configs, recipe, metrics,
and the non-tensor part of an optimiser state). Nothing is ever unpickled.

The JSON names the SHA-256 of the weights it belongs with (``weights_sha256``), so a
pair from two different saves is never loaded as one: `save` writes both to temporary
files and renames the weights first, then the JSON, and `load` takes the pending JSON of
a save cut between the two renames (it is still in its temporary file; nothing on disk is
changed by a load, so readers never race a saver) or refuses the pair. Checkpoints
written before the digest (the shipped models') load unchecked.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat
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
    _finish_cut_save(weights, mpath)  # its pending JSON is about to be overwritten
    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    save_file(flat, str(_tmp(weights)))
    try:
        digest = hashlib.sha256(_tmp(weights).read_bytes()).hexdigest()
        text = json.dumps(
            {"format_version": FORMAT_VERSION, **meta, "weights_sha256": digest},
            indent=1, sort_keys=True,
        )  # fmt: skip
        _tmp(mpath).write_text(text)
        # safetensors writes through a private temporary file (mode 0600): give the
        # weights the JSON's mode (the umask's), so that another user (a service's) reads them
        os.chmod(_tmp(weights), stat.S_IMODE(_tmp(mpath).stat().st_mode))
    except BaseException:
        _tmp(weights).unlink(missing_ok=True)
        _tmp(mpath).unlink(missing_ok=True)
        raise
    os.replace(_tmp(weights), weights)
    os.replace(_tmp(mpath), mpath)  # the pair is committed here
    return stem


def _finish_cut_save(weights: Path, mpath: Path) -> None:
    """Commit the pending JSON of a save cut between its two renames (the writer's side;
    `load` only reads it), so that the next save's temporary files cannot lose it."""
    pending = _try_meta(_tmp(mpath))
    if pending is None or not weights.is_file():
        return
    if pending.get("weights_sha256") == hashlib.sha256(weights.read_bytes()).hexdigest():
        log.warning("%s: committing the JSON of a save cut before its last rename", mpath)
        os.replace(_tmp(mpath), mpath)


def _read_meta(path: Path) -> dict[str, Any]:
    meta = json.loads(path.read_text())
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version must be {FORMAT_VERSION}")
    return meta


def _try_meta(path: Path) -> dict[str, Any] | None:
    """A JSON file's checkpoint metadata, or None when it is missing or unreadable (a
    pending file being renamed or written by a concurrent save)."""
    try:
        return _read_meta(path)
    except (OSError, ValueError):
        return None


def load(stem: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a checkpoint written by ``save``, as one pair.

    The JSON that names the weights' SHA-256 is the one taken: ``stem.json``, or the
    pending ``stem.json.tmp`` of a save cut between its two renames (read, not renamed:
    the disk is left to the next save). A save landing while this reads is retried once.
    Checkpoints without a digest (written before it, such as the shipped models) load as
    they are, unless a pending JSON names the weights now on disk.

    Raises:
        FileNotFoundError: if the weights or every JSON for them is missing.
        ValueError: if the JSON is not a checkpoint of a known format version, or no JSON
            names the weights the file holds (the pair comes from two saves).
    """
    stem = stem_of(stem)
    weights, mpath = weights_path(stem), meta_path(stem)
    for attempt in range(2):
        if not weights.is_file():
            raise FileNotFoundError(f"checkpoint file missing: {weights}")
        meta = _read_meta(mpath) if mpath.is_file() else None
        data = weights.read_bytes()
        got = hashlib.sha256(data).hexdigest()
        if meta is not None and meta.get("weights_sha256") in (None, got):
            pending = _try_meta(_tmp(mpath)) if "weights_sha256" not in meta else None
            if pending is not None and pending.get("weights_sha256") == got:
                meta = pending  # a cut save over a checkpoint written before the digest
            return load_bytes(data), meta
        pending = _try_meta(_tmp(mpath))
        if pending is not None and pending.get("weights_sha256") == got:
            log.warning("%s: taking the JSON of a save cut before its last rename", stem)
            return load_bytes(data), pending
        if attempt == 0:
            continue  # a save may have renamed both files between the two reads
        if meta is None:
            raise FileNotFoundError(f"checkpoint file missing: {mpath}")
        raise ValueError(
            f"{weights}: the weights are not the ones {mpath.name} names (sha256 "
            f"{got[:12]}..., expected {str(meta.get('weights_sha256'))[:12]}...): the pair "
            "comes from two saves"
        )
    raise AssertionError("unreachable")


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
