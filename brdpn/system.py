"""The two nets around their physics: batched rollouts and belief updates over scene batches.

Everything here works on padded batches of B scenes with up to N objects (``counts``
gives the real number per scene) and flattens them into graphs (``brdpn.graph``).
The hand is node 0 of every scene: its positions are imposed from the given path and
its displacement ``hand[t+1] - hand[t]`` is the action at frame t. Objects carry their
previous displacement (the release's convention); rollouts feed back their own
predictions.

Shapes: B scenes, N objects (padded), T frames, P ordered pairs, C joint classes of the model.
"""

from __future__ import annotations

import math
import os
import threading
from collections import deque
from collections.abc import Callable
from typing import Any, TypeVar

import torch

from brdpn.belief_net import BeliefNet
from brdpn.features import displacement_from_output, edge_features, object_features
from brdpn.graph import (
    SceneGraph,
    active_pairs,
    build_scene_graph,
    pair_relations,
    reverse_pairs,
)
from brdpn.physics import FAST_EDGE_DYNAMIC, FastPhysics, PhysicsNet

T = TypeVar("T")


def _counts(counts: torch.Tensor | None, B: int, N: int, device: torch.device) -> torch.Tensor:
    if counts is None:
        return torch.full((B,), N, dtype=torch.long, device=device)
    return counts.to(device=device, dtype=torch.long)


def _node_statics(
    graph: SceneGraph, diameters: torch.Tensor, hand_diameter: torch.Tensor, N: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-node diameter and is_hand, plus the padded object-node index and mask."""
    idx, mask = graph.object_nodes(N)
    V = graph.n_nodes
    diameter = diameters.new_zeros(V)
    diameter[idx[mask]] = diameters[mask]
    diameter[graph.hand_nodes] = hand_diameter
    is_hand = diameters.new_zeros(V)
    is_hand[graph.hand_nodes] = 1.0
    return diameter, is_hand, idx, mask


def _scatter_nodes(
    graph: SceneGraph, idx: torch.Tensor, mask: torch.Tensor, obj: torch.Tensor, hand: torch.Tensor
) -> torch.Tensor:
    """Padded object values (B, N, F) and hand values (B, F) -> node values (V, F)."""
    out = obj.new_zeros(graph.n_nodes, obj.shape[-1])
    out = out.index_put((idx[mask],), obj[mask])
    return out.index_put((graph.hand_nodes,), hand)


def physics_features(
    net: PhysicsNet,
    graph: SceneGraph,
    diameter: torch.Tensor,
    is_hand: torch.Tensor,
    pos: torch.Tensor,
    disp: torch.Tensor,
    rel: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gate the pairs by distance and build the physics net's inputs.

    Shapes:
        diameter (V,), is_hand (V,), pos (V, 2), disp (V, 2), rel (P, C)
        -> object_in (V, 4), edge_in (E, C + 8 [+ 2]), senders (E,), receivers (E,)
    """
    c = net.config
    act = active_pairs(pos, graph.senders, graph.receivers, c.cutoff)
    e = torch.nonzero(act, as_tuple=True)[0]
    s, r = graph.senders[e], graph.receivers[e]
    obj_in = object_features(diameter, is_hand, disp, c.scaler)
    edge_in = edge_features(diameter, is_hand, pos, disp, s, r, c.scaler, rel[e], c.edge_extra)
    return obj_in, edge_in, s, r


def physics_step(
    net: PhysicsNet,
    graph: SceneGraph,
    diameter: torch.Tensor,
    is_hand: torch.Tensor,
    pos: torch.Tensor,
    disp: torch.Tensor,
    rel: torch.Tensor,
) -> torch.Tensor:
    """One physics-net step on a flattened graph: gate edges, build features, predict.

    Returns the predicted displacement (m/frame) of every node (the hand's is meaningless).

    Shapes:
        diameter (V,), is_hand (V,), pos (V, 2), disp (V, 2), rel (P, C) -> (V, 2)
    """
    obj_in, edge_in, s, r = physics_features(net, graph, diameter, is_hand, pos, disp, rel)
    out = net.denormalise_output(net(obj_in, edge_in, s, r))
    return displacement_from_output(out, net.config.scaler)


def prepare_nodes(
    pos0: torch.Tensor,
    disp0: torch.Tensor,
    hand: torch.Tensor,
    diameters: torch.Tensor,
    hand_diameter: torch.Tensor,
    relations: torch.Tensor,
    counts: torch.Tensor | None,
) -> tuple[SceneGraph, dict[str, torch.Tensor]]:
    """Flatten padded scenes into a graph and node tensors at the start frame.

    Shapes:
        pos0 (B, N, 2), disp0 (B, N, 2), hand (B, T+1, 2), diameters (B, N), hand_diameter (B,),
        relations (B, N, N, C) -> graph, {diameter (V,), is_hand (V,), pos (V, 2),
        disp (V, 2), rel (P, C), index (B, N), mask (B, N)}
    """
    B, N, _ = pos0.shape
    graph = build_scene_graph(_counts(counts, B, N, pos0.device))
    diameter, is_hand, idx, mask = _node_statics(graph, diameters, hand_diameter, N)
    return graph, {
        "diameter": diameter,
        "is_hand": is_hand,
        "pos": _scatter_nodes(graph, idx, mask, pos0, hand[:, 0]),
        "disp": _scatter_nodes(graph, idx, mask, disp0, hand[:, 1] - hand[:, 0]),
        "rel": pair_relations(graph, relations),
        "index": idx,
        "mask": mask,
    }


def rollout(
    net: PhysicsNet,
    pos0: torch.Tensor,
    disp0: torch.Tensor,
    hand: torch.Tensor,
    diameters: torch.Tensor,
    hand_diameter: torch.Tensor,
    relations: torch.Tensor,
    counts: torch.Tensor | None = None,
    chunk: int | None = None,
    workers: int = 1,
    min_parallel_rows: int | None = None,
) -> torch.Tensor:
    """Roll the physics net out along given hand paths.

    Differentiable when gradients are enabled (or the net is in training mode): then it is
    `rollout_reference`. Otherwise (inference) it runs `fast_rollout` over chunks of at
    most ``chunk`` scenes (default `ROLLOUT_CHUNK`; scenes are independent, so the result
    is the same), equal to `rollout_reference` to float32 rounding. With ``workers`` > 1
    and at least ``min_parallel_rows`` scenes, the scenes are split into contiguous,
    near-equal parts (at most ``chunk`` each, a multiple of ``workers`` of them) that the
    calling thread and ``workers - 1`` persistent helper threads roll out concurrently
    (`parallel_map`; the frames run in TorchScript without the GIL). Rollouts already
    running in this process (other callers, e.g. concurrent service queries) count as
    busy threads: with 2 workers a rollout splits only when it is the only one, so that
    concurrent calls keep their throughput. The result equals the serial one to float32
    rounding.

    Args:
        pos0: object positions at the start frame (m).
        disp0: objects' previous displacement pos[t0] - pos[t0 - 1] (m/frame).
        hand: hand path; ``hand[:, 0]`` is its position at the start frame.
        diameters: object diameters (m); hand_diameter: per-scene hand diameter (m).
        relations: joint distribution per object pair (one-hot or probabilities) in the
            model's classes.
        counts: objects per scene (None: all N).
        chunk: scenes per chunk of the inference path (None: `ROLLOUT_CHUNK`).
        workers: threads rolling the chunks out (1: serial, the caller alone).
        min_parallel_rows: fewest scenes worth splitting over threads (None:
            `PARALLEL_MIN_ROWS`).

    Shapes:
        pos0 (B, N, 2), disp0 (B, N, 2), hand (B, T+1, 2), diameters (B, N), hand_diameter (B,),
        relations (B, N, N, C), counts (B,) -> positions (B, T, N, 2) (padding is 0)
    """
    if chunk is not None and chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    args = (pos0, disp0, hand, diameters, hand_diameter, relations, counts)
    if net.training or (torch.is_grad_enabled() and _needs_grad(net, args)):
        return rollout_reference(net, *args)
    B = pos0.shape[0]
    size = chunk or ROLLOUT_CHUNK
    fewest = max(2, PARALLEL_MIN_ROWS if min_parallel_rows is None else min_parallel_rows)
    with _ACTIVE, torch.no_grad():
        # threads other rollouts of this process are not already using (they fill cores too)
        workers = max(1, workers - _ACTIVE.others())
        parallel = workers > 1 and fewest <= B
        fast = net.fast()
        if size >= B and not parallel:
            return fast_rollout(fast, *args)
        bounds = _part_bounds(B, size, workers if parallel else 1)

        def part(a: int, b: int) -> torch.Tensor:
            return fast_rollout(fast, *[x if x is None else x[a:b] for x in args])

        if not parallel:
            return torch.cat([part(a, b) for a, b in bounds], 0)
        inference = torch.is_inference_mode_enabled()

        def task(a: int, b: int) -> torch.Tensor:
            with torch.inference_mode(inference), torch.no_grad():  # thread-local modes
                return part(a, b)

        fns = [lambda a=a, b=b: task(a, b) for a, b in bounds]
        return torch.cat(parallel_map(fns, workers), 0)


ROLLOUT_CHUNK: int = 64
"""Scenes per chunk of an inference rollout (keeps the per-frame working set in cache)."""

PARALLEL_MIN_ROWS: int = 4
"""Default fewest scenes a rollout with ``workers`` > 1 splits over threads."""


def _part_bounds(B: int, size: int, workers: int) -> list[tuple[int, int]]:
    """Contiguous [a, b) parts of B scenes: at most ``size`` each, near-equal, and a
    multiple of ``workers`` of them (when B allows), so that every thread gets as much."""
    n = min(B, workers * math.ceil(B / (workers * size)))
    q, r = divmod(B, n)
    out, a = [], 0
    for i in range(n):
        b = a + q + (1 if i < r else 0)
        out.append((a, b))
        a = b
    return out


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask; at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def auto_workers() -> int:
    """Rollout threads that fill the cores without oversubscribing torch's own threads:
    the available cores divided by torch's intra-op thread count (at least 1)."""
    return max(1, available_cores() // max(1, torch.get_num_threads()))


class _ActiveRollouts:
    """How many inference rollouts of this process are running (a context manager)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._n = 0

    def __enter__(self) -> _ActiveRollouts:
        with self._lock:
            self._n += 1
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._n -= 1

    def others(self) -> int:
        """Running rollouts besides the caller's own (call inside the context)."""
        with self._lock:
            return self._n - 1


_ACTIVE = _ActiveRollouts()


class _Helpers:
    """Persistent daemon threads that run posted jobs (drains of `parallel_map` calls)."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._jobs: deque[Callable[[], None]] = deque()
        self._threads: list[threading.Thread] = []

    @property
    def size(self) -> int:
        """Helper threads started so far (they are started on demand and never stop)."""
        with self._cv:
            return len(self._threads)

    def post(self, job: Callable[[], None], copies: int, threads: int) -> None:
        """Queue ``copies`` runs of ``job``; start helpers until there are ``threads``."""
        with self._cv:
            while len(self._threads) < threads:
                t = threading.Thread(
                    target=self._loop, name=f"brdpn-rollout-{len(self._threads)}", daemon=True
                )
                t.start()
                self._threads.append(t)
            self._jobs.extend([job] * copies)
            self._cv.notify(copies)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._jobs:
                    self._cv.wait()
                job = self._jobs.popleft()
            job()  # never raises: `parallel_map`'s drain keeps its own errors


_HELPERS = _Helpers()


def _reset_after_fork() -> None:
    """A forked child has none of the parent's threads: start with fresh helpers and locks."""
    global _HELPERS, _ACTIVE
    _HELPERS, _ACTIVE = _Helpers(), _ActiveRollouts()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def parallel_map(fns: list[Callable[[], T]], workers: int) -> list[T]:
    """Call every function of ``fns`` on the calling thread and ``workers - 1`` helpers.

    The caller and the helpers take the next not yet started function until none is
    left, so a helper busy with another call never delays this one: the caller then runs
    the rest itself and waits only for functions a helper has already started. Results
    come back in order; the first exception raised by any of them is re-raised here.
    """
    n = len(fns)
    if workers <= 1 or n <= 1:
        return [f() for f in fns]
    results: list[Any] = [None] * n
    errors: list[BaseException] = []
    lock = threading.Lock()
    finished = threading.Event()
    progress = {"next": 0, "done": 0}

    def drain() -> None:
        while True:
            with lock:
                i = progress["next"]
                if i >= n:
                    return
                progress["next"] = i + 1
            try:
                results[i] = fns[i]()
            except BaseException as e:  # re-raised by the caller
                errors.append(e)
            with lock:
                progress["done"] += 1
                if progress["done"] == n:
                    finished.set()

    helpers = min(workers, n) - 1
    _HELPERS.post(drain, helpers, workers - 1)
    drain()
    finished.wait()
    if errors:
        raise errors[0]
    return results


def _needs_grad(net: PhysicsNet, args: tuple) -> bool:
    if any(p.requires_grad for p in net.parameters()):
        return True
    return any(isinstance(x, torch.Tensor) and x.requires_grad for x in args)


def fast_rollout(
    fast: FastPhysics,
    pos0: torch.Tensor,
    disp0: torch.Tensor,
    hand: torch.Tensor,
    diameters: torch.Tensor,
    hand_diameter: torch.Tensor,
    relations: torch.Tensor,
    counts: torch.Tensor | None = None,
) -> torch.Tensor:
    """`rollout` in inference: what is constant over the rollout is computed once.

    Per frame only the pair differences, the gating and the net run: the relation and
    diameter inputs of every pair and the object encoder's static part are built once,
    the hand's steps are applied in place and the positions are written into one buffer
    that is gathered to the padded layout at the end. The T frames are one call of
    `FastPhysics.roll` (TorchScript: no Python and no GIL between operations, so rollouts
    on several threads run in parallel). No gradients.

    Shapes:
        as `rollout` -> (B, T, N, 2)
    """
    B, N, _ = pos0.shape
    T = hand.shape[1] - 1
    graph, nodes = prepare_nodes(pos0, disp0, hand, diameters, hand_diameter, relations, counts)
    s_all, r_all = graph.senders, graph.receivers
    diameter, is_hand = nodes["diameter"], nodes["is_hand"]
    hand_nodes = graph.hand_nodes
    hand_step = (hand[:, 1:] - hand[:, :-1]).transpose(0, 1).contiguous()  # (T, B, 2)
    static = fast.edge_static(nodes["rel"], diameter, is_hand, s_all, r_all)
    n_static = static.shape[1]
    n_dyn = len(FAST_EDGE_DYNAMIC)
    # per-pair input buffer: static columns once, dynamic ones rewritten every frame
    x_all = static.new_empty(static.shape[0], n_static + n_dyn + int(fast.extra))
    x_all[:, :n_static] = static
    obj_pre = fast.object_static(diameter, is_hand)
    traj = pos0.new_empty(T + 1, graph.n_nodes, 2)
    traj[0] = nodes["pos"]
    fast.roll(
        traj, nodes["disp"].clone(), hand_nodes, hand_step, x_all, n_static, s_all, r_all, obj_pre
    )
    idx, mask = nodes["index"], nodes["mask"]
    out = traj[1:].index_select(1, idx.reshape(-1)).reshape(T, B, N, 2).transpose(0, 1)
    return torch.where(mask[:, None, :, None], out, 0.0)


def rollout_reference(
    net: PhysicsNet,
    pos0: torch.Tensor,
    disp0: torch.Tensor,
    hand: torch.Tensor,
    diameters: torch.Tensor,
    hand_diameter: torch.Tensor,
    relations: torch.Tensor,
    counts: torch.Tensor | None = None,
) -> torch.Tensor:
    """`rollout` step by step through ``PhysicsNet.forward`` (differentiable, any mode).

    The straightforward implementation; `rollout` takes it whenever gradients or
    training-mode dropout are needed, and tests compare the fast path against it.
    Arguments as `rollout` (without ``chunk``).

    Shapes:
        as `rollout` -> positions (B, T, N, 2) (padding is 0)
    """
    T = hand.shape[1] - 1
    graph, nodes = prepare_nodes(pos0, disp0, hand, diameters, hand_diameter, relations, counts)
    diameter, is_hand, rel = nodes["diameter"], nodes["is_hand"], nodes["rel"]
    idx, mask = nodes["index"], nodes["mask"]
    hand_node = is_hand.bool().unsqueeze(-1)
    pos, prev = nodes["pos"], nodes["disp"]
    out = []
    for t in range(T):
        hand_step = pos.new_zeros(pos.shape).index_put(
            (graph.hand_nodes,), hand[:, t + 1] - hand[:, t]
        )
        disp = torch.where(hand_node, hand_step, prev)
        pred = physics_step(net, graph, diameter, is_hand, pos, disp, rel)
        step = torch.where(hand_node, hand_step, pred)
        pos = pos + step
        prev = step
        out.append(torch.where(mask.unsqueeze(-1), pos[idx], 0.0))
    return torch.stack(out, dim=1)


def belief_features(
    net: BeliefNet,
    pos: torch.Tensor,
    hand: torch.Tensor,
    diameters: torch.Tensor,
    hand_diameter: torch.Tensor,
    counts: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, SceneGraph, SceneGraph]:
    """Per-step belief-net inputs of W steps made of W + 1 consecutive frames.

    Step t sees positions ``pos[:, t]`` and displacements ``pos[:, t+1] - pos[:, t]`` (hand
    included), the release's convention. The W x B frames are flattened frame-major (all
    scenes at step 0, then step 1, ...) into one big graph.

    Shapes:
        pos (B, W+1, N, 2), hand (B, W+1, 2), diameters (B, N), hand_diameter (B,), counts (B,)
        -> object_in (W V, 4), edge_in (W P, 8 [+ 2]), active (W P,) bool,
           big graph (all steps), graph (one step's scenes)
    """
    c = net.config
    B, W1, N, _ = pos.shape
    W = W1 - 1
    if W < 1:
        raise ValueError(f"pos needs at least 2 frames, got {W1}")
    counts = _counts(counts, B, N, pos.device)
    graph = build_scene_graph(counts)
    big = build_scene_graph(counts.repeat(W))
    d1, h1, _, _ = _node_statics(graph, diameters, hand_diameter, N)
    idx, mask = big.object_nodes(N)
    pos_t = pos[:, :-1].transpose(0, 1).reshape(W * B, N, 2)
    disp_t = (pos[:, 1:] - pos[:, :-1]).transpose(0, 1).reshape(W * B, N, 2)
    hand_t = hand[:, :-1].transpose(0, 1).reshape(W * B, 2)
    hand_d = (hand[:, 1:] - hand[:, :-1]).transpose(0, 1).reshape(W * B, 2)
    p = _scatter_nodes(big, idx, mask, pos_t, hand_t)
    d = _scatter_nodes(big, idx, mask, disp_t, hand_d)
    diameter, is_hand = d1.repeat(W), h1.repeat(W)
    act = active_pairs(p, big.senders, big.receivers, c.cutoff)
    obj_in = object_features(diameter, is_hand, d, c.scaler)
    edge_in = edge_features(
        diameter, is_hand, p, d, big.senders, big.receivers, c.scaler, None, c.edge_extra
    )
    return obj_in, edge_in, act, big, graph


def belief_logits(
    net: BeliefNet,
    pos: torch.Tensor,
    hand: torch.Tensor,
    diameters: torch.Tensor,
    hand_diameter: torch.Tensor,
    counts: torch.Tensor | None = None,
    state: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor], SceneGraph]:
    """Run the belief net over W steps made of W + 1 consecutive frames.

    All frames are encoded as one batch (``belief_features``); the LSTM then runs over
    time per ordered pair, continuing from ``state``.

    Shapes:
        pos (B, W+1, N, 2), hand (B, W+1, 2), diameters (B, N), hand_diameter (B,), counts (B,),
        state ((1, P, S), (1, P, S)) -> logits (P, W, C), new state, graph (one step's pairs)
    """
    obj_in, edge_in, act, big, graph = belief_features(
        net, pos, hand, diameters, hand_diameter, counts
    )
    x = net.frame_effects(obj_in, edge_in, big.senders, big.receivers, act)
    W, P = pos.shape[1] - 1, graph.senders.shape[0]
    x = x.reshape(W, P, -1).transpose(0, 1)  # (P, W, F)
    logits, new_state = net.temporal(x, state)
    if net.config.symmetric_logits:
        logits = net.symmetrise(logits, reverse_pairs(graph))
    return logits, new_state, graph


def pair_matrix(graph: SceneGraph, values: torch.Tensor, N: int) -> torch.Tensor:
    """Scatter per-pair values of object pairs into a padded (B, N, N, F) matrix.

    Shapes:
        values (P, F) -> (B, N, N, F) (hand pairs dropped, diagonal and padding 0)
    """
    keep = (graph.pair_i >= 0) & (graph.pair_j >= 0)
    out = values.new_zeros(graph.n_scenes, N, N, values.shape[-1])
    return out.index_put(
        (graph.pair_scene[keep], graph.pair_i[keep], graph.pair_j[keep]), values[keep]
    )
