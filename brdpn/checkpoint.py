"""Checkpoints: safetensors weights plus a JSON file with the configs and metadata.

A checkpoint ``stem`` is two files, ``stem.safetensors`` (tensors only, flat names such as
``physics.relation_encoder.layers.0.weight``) and ``stem.json`` (configs, recipe, metrics,
and the non-tensor part of an optimiser state). Nothing is ever unpickled.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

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


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save(
    stem: str | os.PathLike,
    tensors: dict[str, torch.Tensor],
    meta: dict[str, Any],
) -> Path:
    """Write ``stem.safetensors`` and ``stem.json`` (atomically, each via a temp file).

    Returns the stem path.
    """
    stem = stem_of(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    tmp = stem.with_name(stem.name + ".safetensors.tmp")
    save_file(flat, str(tmp))
    os.replace(tmp, weights_path(stem))
    meta = {"format_version": FORMAT_VERSION, **meta}
    _atomic_write_text(meta_path(stem), json.dumps(meta, indent=1, sort_keys=True))
    return stem


def load(stem: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a checkpoint written by ``save``.

    Raises:
        FileNotFoundError: if either file is missing.
        ValueError: if the JSON is not a checkpoint of a known format version.
    """
    stem = stem_of(stem)
    weights, mpath = weights_path(stem), meta_path(stem)
    for p in (weights, mpath):
        if not p.is_file():
            raise FileNotFoundError(f"checkpoint file missing: {p}")
    meta = json.loads(mpath.read_text())
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{mpath}: format_version must be {FORMAT_VERSION}")
    return load_file(str(weights)), meta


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
