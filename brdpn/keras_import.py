"""Import the original release's Keras weights (``PN_*.hdf5``, ``TPN_*.hdf5``) into torch.

The released layer sizes become a ``release_*`` config (``brdpn.configs``) and every
Keras ``Dense`` becomes an ``nn.Linear`` (weight = kernel.T). Input rows are permuted
into this package's canonical feature layouts (``brdpn.features``):

- PN edge input: release ``[relation, r-s pos, r-s vel, r(d, hand), s(d, hand)]`` equals
  the canonical layout; the fixed model's single sigmoid bit becomes the "fixed" column
  of a 2-class one-hot (the "none" column gets zero weights, the same function).
- TPN edge input: release ``[s-r pos, s-r vel, d_s, d_r, hand_s, hand_r]`` -> negated
  and permuted rows. TPN object input: release ``[d, hand, vx, vy]`` -> permuted rows.
- CuDNNLSTM: each gate block (i, f, c, o) of a kernel is stored cuDNN-style, so the torch
  weight is ``vstack([blk.reshape(S, in) for blk in hsplit(kernel, 4)])``; bias_ih is
  ``bias[:4S]`` and bias_hh ``bias[4S:]``.
- TPN fixed head: sigmoid(z) == softmax([0, z])[1], so the 1-unit head becomes a 2-class
  head with a zero "none" row.

Files are read with h5py only; nothing is unpickled. The scalers come from the JSON
transcription (``scalers.json``) of the release's pickles.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import h5py
import numpy as np
import torch
from torch import nn

from brdpn.api import BRDPN
from brdpn.belief_net import BeliefNet
from brdpn.configs import release_belief_config, release_physics_config
from brdpn.features import Scaler
from brdpn.physics import PhysicsNet

log = logging.getLogger(__name__)

# canonical TPN edge column k <- (sign, release column)
_TPN_EDGE_ROWS: tuple[tuple[float, int], ...] = (
    (-1.0, 0),  # dx  (r - s) <- -(s - r)
    (-1.0, 1),  # dy
    (-1.0, 2),  # dvx
    (-1.0, 3),  # dvy
    (1.0, 5),  # r_diameter <- d_r
    (1.0, 7),  # r_is_hand  <- hand_r
    (1.0, 4),  # s_diameter <- d_s
    (1.0, 6),  # s_is_hand  <- hand_s
)
_TPN_OBJECT_ROWS: tuple[int, ...] = (2, 3, 0, 1)  # canonical [vx, vy, d, hand] <- release


def read_scaler(scalers_json: str | os.PathLike, joints: str) -> Scaler:
    """The release's multiply-only scaler for ``joints`` ("fixed" or "mixed").

    Raises:
        ValueError: if the file has no entry for ``joints`` or its multiplier is malformed.
    """
    data = json.loads(Path(scalers_json).read_text())
    if joints not in data:
        raise ValueError(f"{scalers_json}: no scaler for joints={joints!r}")
    m = data[joints]["multiplier"]
    if len(m) != 6 or m[2] != m[3] or m[4] != m[5]:
        raise ValueError(f"{scalers_json}: {joints}.multiplier must be 6 values, x=y, vx=vy")
    return Scaler(diameter=float(m[0]), position=float(m[2]), velocity=float(m[4]))


def _dense(group: h5py.Group, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(kernel (in, out), bias (out,)) of a Dense layer found anywhere under ``group``."""
    found: list[h5py.Group] = []
    group.visititems(
        lambda n, o: (
            found.append(o) if isinstance(o, h5py.Group) and n.split("/")[-1] == name else None
        )
    )
    for g in found:
        if "kernel:0" in g and "bias:0" in g:
            return np.asarray(g["kernel:0"]), np.asarray(g["bias:0"])
    raise ValueError(f"{group.file.filename}: no Dense layer {name!r}")


def _set_linear(layer: nn.Linear, kernel: np.ndarray, bias: np.ndarray) -> None:
    if tuple(layer.weight.shape) != (kernel.shape[1], kernel.shape[0]):
        raise ValueError(
            f"kernel shape {kernel.shape} does not fit Linear{tuple(layer.weight.shape)}"
        )
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(kernel.T.astype(np.float32)))
        layer.bias.copy_(torch.from_numpy(bias.astype(np.float32)))


def _fill_mlp(mlp: nn.Module, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
    if len(layers) != len(mlp.layers):
        raise ValueError(f"expected {len(mlp.layers)} Dense layers, got {len(layers)}")
    for lin, (k, b) in zip(mlp.layers, layers, strict=True):
        _set_linear(lin, k, b)


def _weights_root(f: h5py.File) -> h5py.Group:
    return f.get("model_weights", f)


def detect_joints(path: str | os.PathLike) -> str:
    """ "fixed" or "mixed" from a released file's first relation layer / output head."""
    with h5py.File(path, "r") as f:
        root = _weights_root(f)
        k, _ = _dense(root, "dense_1")
        if k.shape[0] in (9, 12):  # PN: relation one-hot width 1 or 4
            return "fixed" if k.shape[0] == 9 else "mixed"
        k, _ = _dense(root, "dense_11")
        return "fixed" if k.shape[1] == 1 else "mixed"


def import_physics(path: str | os.PathLike, scaler: Scaler, joints: str) -> PhysicsNet:
    """A released ``PN_*.hdf5`` as a ``PhysicsNet`` with the release config."""
    net = PhysicsNet(release_physics_config(joints, scaler))
    with h5py.File(path, "r") as f:
        root = _weights_root(f)
        enc = [_dense(root, f"dense_{i}") for i in (1, 2, 3, 4)]
        k1, b1 = enc[0]
        if joints == "fixed":  # one "fixed" bit -> [none, fixed] one-hot, none row = 0
            k1 = np.concatenate([np.zeros((1, k1.shape[1])), k1], axis=0)
        enc[0] = (k1, b1)
        _fill_mlp(net.relation_encoder, enc)
        _fill_mlp(net.object_encoder, [_dense(root, f"dense_{i}") for i in (5, 6)])
        _fill_mlp(net.relation_propagator, [_dense(root, f"dense_{i}") for i in (7, 8, 9)])
        _fill_mlp(net.object_propagator, [_dense(root, f"dense_{i}") for i in (10, 11)])
    return net.eval()


def _cudnn_lstm_to_torch(
    lstm: nn.LSTM, kernel: np.ndarray, rec: np.ndarray, bias: np.ndarray
) -> None:
    S = lstm.hidden_size
    w_ih = np.vstack([blk.reshape(S, kernel.shape[0]) for blk in np.hsplit(kernel, 4)])
    w_hh = np.vstack([blk.reshape(S, rec.shape[0]) for blk in np.hsplit(rec, 4)])
    with torch.no_grad():
        lstm.weight_ih_l0.copy_(torch.from_numpy(w_ih.astype(np.float32)))
        lstm.weight_hh_l0.copy_(torch.from_numpy(w_hh.astype(np.float32)))
        lstm.bias_ih_l0.copy_(torch.from_numpy(bias[: 4 * S].astype(np.float32)))
        lstm.bias_hh_l0.copy_(torch.from_numpy(bias[4 * S :].astype(np.float32)))


def import_belief(path: str | os.PathLike, scaler: Scaler, joints: str) -> BeliefNet:
    """A released ``TPN_*.hdf5`` as a ``BeliefNet`` with the release config."""
    net = BeliefNet(release_belief_config(joints, scaler))
    with h5py.File(path, "r") as f:
        root = _weights_root(f)
        enc = [_dense(root, f"dense_{i}") for i in (1, 2, 3, 4)]
        k1, b1 = enc[0]
        enc[0] = (np.stack([s * k1[i] for s, i in _TPN_EDGE_ROWS]), b1)
        _fill_mlp(net.relation_encoder, enc)
        obj = [_dense(root, f"dense_{i}") for i in (5, 6)]
        obj[0] = (obj[0][0][list(_TPN_OBJECT_ROWS)], obj[0][1])
        _fill_mlp(net.object_encoder, obj)
        _fill_mlp(net.relation_propagator, [_dense(root, f"dense_{i}") for i in (7, 8)])
        _fill_mlp(net.object_propagator, [_dense(root, f"dense_{i}") for i in (9, 10)])
        lstm_group: list[h5py.Group] = []
        root.visititems(
            lambda n, o: lstm_group.append(o) if n.split("/")[-1] == "cu_dnnlstm_1" else None
        )
        if not lstm_group:
            raise ValueError(f"{path}: no cu_dnnlstm_1 layer")
        g = lstm_group[0]
        _cudnn_lstm_to_torch(
            net.lstm,
            np.asarray(g["kernel:0"]),
            np.asarray(g["recurrent_kernel:0"]),
            np.asarray(g["bias:0"]),
        )
        k, b = _dense(root, "dense_11")
        if joints == "fixed":  # sigmoid(z) = softmax([0, z])[1]
            k = np.concatenate([np.zeros((k.shape[0], 1)), k], axis=1)
            b = np.concatenate([np.zeros(1), b])
        _set_linear(net.head, k, b)
    return net.eval()


def import_release(
    pn_path: str | os.PathLike,
    tpn_path: str | os.PathLike,
    scalers_json: str | os.PathLike,
    device: str = "cpu",
) -> BRDPN:
    """Both released nets of one variant as a ``BRDPN`` (paper-compatible configs).

    Raises:
        ValueError: if the two files are of different joint variants.
    """
    joints = detect_joints(pn_path)
    if detect_joints(tpn_path) != joints:
        raise ValueError(f"{pn_path} and {tpn_path} are of different joint variants")
    scaler = read_scaler(scalers_json, joints)
    physics = import_physics(pn_path, scaler, joints)
    belief = import_belief(tpn_path, scaler, joints)
    meta = {
        "version": f"release-{joints}",
        "source": {"physics": str(pn_path), "belief": str(tpn_path), "scalers": str(scalers_json)},
    }
    log.info("imported release %s model from %s, %s", joints, pn_path, tpn_path)
    return BRDPN(physics, belief, meta, device)
