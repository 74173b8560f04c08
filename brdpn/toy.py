"""A kinematic toy push world: literal, hand-checkable trajectories for tests and benches.

The hand moves along +x at ``speed`` m/frame. Object A sits on the hand's line; once the
hand touches it, A moves with the hand. Object B touches A's side; if the pair is
jointed (fixed) B moves with A, otherwise B stays put. Object C is far away and never
moves. No physics engine: positions are exact by construction.
"""

from __future__ import annotations

import numpy as np

from brdpn.data import Record
from brdpn.joints import JointType


def toy_push(
    T: int = 40,
    jointed: bool = True,
    speed: float = 0.01,
    side: float = 1.0,
    hand_diameter: float = 0.10,
    diameters: tuple[float, float, float] = (0.10, 0.12, 0.10),
    origin: tuple[float, float] = (0.0, 0.0),
) -> Record:
    """One toy trajectory (see the module docstring).

    Shapes:
        -> Record with pos (T, 3, 2), hand (T, 2), joint_type (3, 3)
    """
    dA, dB, _ = diameters
    ox, oy = origin
    hand = np.stack([ox - 0.2 + speed * np.arange(T), np.full(T, oy)], 1)
    contact_x = ox - 0.5 * (hand_diameter + dA)  # hand x at first contact
    move = np.clip(hand[:, 0] - contact_x, 0.0, None)
    a = np.stack([ox + move, np.full(T, oy)], 1)
    b0 = np.array([ox, oy + side * 0.5 * (dA + dB)])
    b = a + (b0 - a[0]) if jointed else np.tile(b0, (T, 1))
    c = np.tile([ox + 0.2, oy - 0.6], (T, 1))
    joints = np.zeros((3, 3), dtype=np.int64)
    if jointed:
        joints[0, 1] = joints[1, 0] = int(JointType.FIXED)
    return Record(
        diameters=np.array(diameters, dtype=float),
        pos=np.stack([a, b, c], 1),
        hand=hand,
        joint_type=joints,
        hand_diameter=hand_diameter,
    )


def toy_set(n: int, T: int = 40, seed: int = 0) -> list[Record]:
    """``n`` toy trajectories alternating jointed / unjointed, with random sizes and sides."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        d = tuple(float(x) for x in rng.uniform(0.08, 0.14, 3))
        out.append(
            toy_push(
                T=T,
                jointed=k % 2 == 0,
                speed=float(rng.uniform(0.008, 0.012)),
                side=float(rng.choice([-1.0, 1.0])),
                diameters=d,  # type: ignore[arg-type]
                origin=(float(rng.uniform(-0.2, 0.2)), float(rng.uniform(-0.2, 0.2))),
            )
        )
    return out
