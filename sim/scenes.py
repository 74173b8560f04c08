"""Scenes: upright cylinders on the table and the joints between them, and their families.

A scene is an immutable value: object diameters and initial positions (table frame,
metres) and a tuple of joints. The joint graph is a forest (each connected group is one
PyBullet multibody, so every joint type, limits included, holds exactly in reduced
coordinates). Families, each seeded and reproducible from one `numpy.random.Generator`:

- sparse: objects scattered at random over a disc (the paper's training distribution);
- dense: objects on a 2x3, 2x4 or 3x3 grid, joints between grid neighbours (test only);
- shifted: 2-5 sparse objects with 1-3 fixed joints, perturbed physics (sim-to-real stand-in).

Joints per scene: N - 3 by default (MODEL_NOTES), fixed-only or mixed (fixed, prismatic,
revolute with equal probability).

Shapes: N objects, J joints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from brdpn.joints import JointType

OBJECT_HEIGHT: float = 0.08
DIAMETER_RANGE: tuple[float, float] = (0.08, 0.16)
SPARSE_RADIUS: float = 0.30
"""Object centres of sparse scenes lie in this disc about the table centre [m]."""
WORKSPACE_RADIUS: float = 0.45
"""The pusher stays in this disc about the table centre (reachable by the arm) [m]."""
JOINT_VARIANTS: tuple[str, ...] = ("fixed", "mixed")
FAMILIES: tuple[str, ...] = ("sparse", "dense", "shifted")
DENSE_GRIDS: dict[str, tuple[int, int]] = {"2x3": (2, 3), "2x4": (2, 4), "3x3": (3, 3)}
OVERLAP_TOL: float = 0.01
"""`Scene` refuses two objects that are not joined and overlap by more than this [m]
(surface to surface). The generators keep every pair at least 5 mm apart; states read
back from the simulator interpenetrate by up to about 4 mm at their contacts (measured
between the pushes of chained dense scenes), so a scene built from one is accepted."""


@dataclass(frozen=True, eq=False)
class JointSpec:
    """A joint between objects i and j (i is the parent in the multibody tree).

    pivot (2,): revolute: the hinge point (vertical axis through it); fixed and prismatic:
    the midpoint of the two centres. axis (2,): prismatic: unit vector from i's centre to
    j's; otherwise zeros. limits (2,): prismatic: min and max change of the centre distance
    from its initial value [m]; revolute: min and max relative rotation [rad]; fixed: 0.
    All at the scene's initial state, in the table frame.

    Raises ValueError (naming the field) for equal or negative indices, type none,
    non-finite or misshapen pivot/axis/limits, limits whose lower end is above the upper,
    or a prismatic axis that is not a unit vector.
    """

    i: int
    j: int
    type: JointType
    pivot: np.ndarray
    axis: np.ndarray
    limits: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        if self.i == self.j or self.i < 0 or self.j < 0:
            raise ValueError(f"i, j: need two distinct object indices, got {self.i}, {self.j}")
        object.__setattr__(self, "type", JointType(self.type))
        if self.type == JointType.NONE:
            raise ValueError("type: a joint cannot be of type none")
        for name in ("pivot", "axis", "limits"):
            v = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if v.shape != (2,):
                raise ValueError(f"{name}: expected shape (2,), got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: must be finite, got {v.tolist()}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        if self.limits[0] > self.limits[1]:
            raise ValueError(f"limits: lower above upper, got {self.limits.tolist()}")
        if self.type == JointType.PRISMATIC and abs(np.linalg.norm(self.axis) - 1.0) > 1e-6:
            raise ValueError(
                f"axis: a prismatic joint needs a unit axis, got {self.axis.tolist()} "
                f"(norm {np.linalg.norm(self.axis):.3g})"
            )


@dataclass(frozen=True, eq=False)
class Physics:
    """Physical parameters of a scene (the shifted family perturbs them).

    Shapes: mass_scale (N,), friction (N,).
    """

    density: float = 500.0
    mass_scale: np.ndarray | None = None
    friction: np.ndarray | None = None
    pusher_friction: float = 0.3
    linear_damping: float = 0.04
    angular_damping: float = 0.04
    joint_damping: float = 0.02
    position_noise: float = 0.0
    """Standard deviation of the observation noise on positions and the hand [m]."""


@dataclass(frozen=True, eq=False)
class Scene:
    """Objects and joints. Shapes: diameters (N,), positions (N, 2).

    Raises ValueError (naming the field) for diameters that are not positive and finite,
    positions that are not finite, a joint index out of range, a joint graph that is not
    a forest, or two objects that are not joined and overlap by more than `OVERLAP_TOL`.
    """

    diameters: np.ndarray
    positions: np.ndarray
    joints: tuple[JointSpec, ...] = ()
    physics: Physics = field(default_factory=Physics)
    family: str = "sparse"
    variant: str = "fixed"
    grid: str = ""

    def __post_init__(self) -> None:
        d = np.asarray(self.diameters, dtype=float).reshape(-1)
        x = np.asarray(self.positions, dtype=float)
        if x.shape != (len(d), 2):
            raise ValueError(f"positions: expected shape ({len(d)}, 2), got {x.shape}")
        if len(d) == 0 or not np.all(np.isfinite(d) & (d > 0)):
            raise ValueError("diameters: need at least one object, all diameters positive and "
                             f"finite, got {d.tolist()}")  # fmt: skip
        if not np.all(np.isfinite(x)):
            raise ValueError("positions: must be finite")
        for jt in self.joints:
            if max(jt.i, jt.j) >= len(d):
                raise ValueError(f"joints: index out of range in joint ({jt.i}, {jt.j})")
        _check_forest(len(d), [(jt.i, jt.j) for jt in self.joints])
        _check_overlap(d, x, {frozenset((jt.i, jt.j)) for jt in self.joints})
        d.setflags(write=False)
        x.setflags(write=False)
        object.__setattr__(self, "diameters", d)
        object.__setattr__(self, "positions", x)
        object.__setattr__(self, "joints", tuple(self.joints))

    @property
    def n(self) -> int:
        return len(self.diameters)

    def relation_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ground truth per ordered pair, symmetric.

        Shapes: -> joint_type (N, N) int8, joint_pivot (N, N, 2), joint_axis (N, N, 2)
        (the axis of (j, i) is minus that of (i, j)), joint_limits (N, N, 2).
        """
        N = self.n
        jt = np.zeros((N, N), dtype=np.int8)
        piv = np.zeros((N, N, 2))
        ax = np.zeros((N, N, 2))
        lim = np.zeros((N, N, 2))
        for s in self.joints:
            jt[s.i, s.j] = jt[s.j, s.i] = int(s.type)
            piv[s.i, s.j] = piv[s.j, s.i] = s.pivot
            ax[s.i, s.j], ax[s.j, s.i] = s.axis, -s.axis
            lim[s.i, s.j] = lim[s.j, s.i] = s.limits
        return jt, piv, ax, lim


def _check_overlap(d: np.ndarray, x: np.ndarray, joined: set[frozenset[int]]) -> None:
    """Refuse two objects that are not joined and overlap by more than `OVERLAP_TOL`.

    Shapes: d (N,), x (N, 2).
    """
    gap = np.linalg.norm(x[:, None] - x[None], axis=-1) - (d[:, None] + d[None]) / 2  # (N, N)
    for i, j in zip(*np.nonzero(np.triu(gap < -OVERLAP_TOL, k=1)), strict=True):
        if frozenset((int(i), int(j))) not in joined:
            raise ValueError(
                f"positions: objects {i} and {j} overlap by {-gap[i, j] * 100:.1f} cm (more "
                f"than {OVERLAP_TOL * 100:.1f} cm) and are not joined"
            )


def _check_forest(n: int, edges: list[tuple[int, int]]) -> None:
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in edges:
        ri, rj = find(i), find(j)
        if ri == rj:
            raise ValueError(f"joints: the joint graph must be a forest; ({i}, {j}) closes a loop")
        parent[ri] = rj


def _joint_type(rng: np.random.Generator, variant: str) -> JointType:
    if variant == "fixed":
        return JointType.FIXED
    return JointType(int(rng.choice([JointType.FIXED, JointType.PRISMATIC, JointType.REVOLUTE])))


def make_joint(
    rng: np.random.Generator, kind: JointType, i: int, j: int, xi: np.ndarray, xj: np.ndarray,
    ri: float, rj: float,
) -> JointSpec:  # fmt: skip
    """A joint of type `kind` between objects at xi, xj (radii ri, rj), parameters drawn."""
    axis = (xj - xi) / np.linalg.norm(xj - xi)
    mid = 0.5 * (xi + xj)
    if kind == JointType.PRISMATIC:
        gap = np.linalg.norm(xj - xi) - ri - rj
        return JointSpec(i, j, kind, mid, axis, np.array([-gap, rng.uniform(0.04, 0.08)]))
    if kind == JointType.REVOLUTE:
        # the hinge sits between the two surfaces, a little off the centre line
        surf_i = xi + axis * ri
        surf_j = xj - axis * rj
        t = rng.uniform(0.3, 0.7)
        normal = np.array([-axis[1], axis[0]])
        pivot = surf_i + t * (surf_j - surf_i) + normal * rng.uniform(-0.01, 0.01)
        return JointSpec(i, j, kind, pivot, np.zeros(2), np.array([-np.pi, np.pi]))
    return JointSpec(i, j, JointType.FIXED, mid, np.zeros(2))


def _random_forest_edges(
    rng: np.random.Generator, n: int, n_edges: int, candidates: list[tuple[int, int]] | None
) -> list[tuple[int, int]]:
    """`n_edges` edges forming a forest, drawn uniformly from `candidates` (default: all).

    Each edge is (parent, child) with the parent already in its tree (root-first order).
    """
    cand = candidates if candidates is not None else [(i, j) for i in range(n) for j in range(n)
                                                       if i < j]  # fmt: skip
    order = rng.permutation(len(cand))
    comp = list(range(n))
    chosen: list[tuple[int, int]] = []
    for k in order:
        i, j = cand[k]
        ci, cj = comp[i], comp[j]
        if ci == cj:
            continue
        chosen.append((i, j))
        comp = [ci if c == cj else c for c in comp]
        if len(chosen) == n_edges:
            break
    if len(chosen) < n_edges:
        raise ValueError(f"joints: cannot place {n_edges} joints as a forest on {n} objects")
    return orient_forest(n, chosen)


def orient_forest(n: int, edges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Orient forest edges as (parent, child), breadth-first from the lowest index of each
    tree, listed so that every parent is reached before its children."""
    adj: dict[int, list[int]] = {}
    for a, b in edges:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    seen: set[int] = set()
    out: list[tuple[int, int]] = []
    for root in range(n):
        if root in seen:
            continue
        seen.add(root)
        queue = [root]
        while queue:
            a = queue.pop(0)
            for b in sorted(adj.get(a, [])):
                if b not in seen:
                    seen.add(b)
                    out.append((a, b))
                    queue.append(b)
    return out


def sparse_scene(
    rng: np.random.Generator,
    n_objects: int,
    variant: str = "mixed",
    n_joints: int | None = None,
    radius: float = SPARSE_RADIUS,
) -> Scene:
    """Objects scattered at random; jointed pairs placed next to each other (gap 0.5-3 cm).

    The joint forest is drawn first; each tree grows from a random root position, every
    child at a random bearing from its parent. A root is placed at least 1 cm (surface to
    surface) from every object placed before it, a child at least 0.5 cm, so two objects
    that are not joined can be as close as 0.5 cm; all centres lie within `radius`.
    """
    _check_variant(variant)
    if n_objects < 1:
        raise ValueError(f"n_objects: must be >= 1, got {n_objects}")
    n_joints = max(n_objects - 3, 0) if n_joints is None else n_joints
    if not 0 <= n_joints <= n_objects - 1:
        raise ValueError(f"n_joints: must be in [0, {n_objects - 1}], got {n_joints}")
    for _attempt in range(200):
        d = rng.uniform(*DIAMETER_RANGE, size=n_objects)
        r = d / 2
        edges = _random_forest_edges(rng, n_objects, n_joints, None)
        kinds = [_joint_type(rng, variant) for _ in edges]
        children: dict[int, list[int]] = {}
        parent_of: dict[int, int] = {}
        for a, b in edges:
            children.setdefault(a, []).append(b)
            parent_of[b] = a
        roots = [k for k in range(n_objects) if k not in parent_of]
        x = np.full((n_objects, 2), np.nan)
        ok = True
        for root in rng.permutation(roots):
            stack = [int(root)]
            placed = False
            for _ in range(50):
                ang, rad = rng.uniform(0, 2 * np.pi), radius * np.sqrt(rng.uniform())
                cand = rad * np.array([np.cos(ang), np.sin(ang)])
                if _free(x, r, cand, r[root], 0.01):
                    x[root] = cand
                    placed = True
                    break
            if not placed:
                ok = False
                break
            while stack and ok:
                a = stack.pop()
                for b in children.get(a, []):
                    placed = False
                    for _ in range(50):
                        ang = rng.uniform(0, 2 * np.pi)
                        dist = r[a] + r[b] + rng.uniform(0.005, 0.03)
                        cand = x[a] + dist * np.array([np.cos(ang), np.sin(ang)])
                        if np.linalg.norm(cand) <= radius and _free(x, r, cand, r[b], 0.005):
                            x[b] = cand
                            placed = True
                            break
                    if not placed:
                        ok = False
                        break
                    stack.append(b)
        if not ok:
            continue
        joints = tuple(
            make_joint(rng, k, a, b, x[a], x[b], r[a], r[b])
            for (a, b), k in zip(edges, kinds, strict=True)
        )
        return Scene(d, x, joints, Physics(), "sparse", variant)
    raise ValueError(f"n_objects: could not place {n_objects} objects within radius {radius}")


def _free(x: np.ndarray, r: np.ndarray, cand: np.ndarray, rc: float, gap: float) -> bool:
    """No placed object (rows of x that are not NaN) closer than `gap` to the candidate."""
    placed = ~np.isnan(x[:, 0])
    if not placed.any():
        return True
    dist = np.linalg.norm(x[placed] - cand, axis=1) - r[placed] - rc
    return bool(np.all(dist >= gap))


def dense_scene(
    rng: np.random.Generator, grid: str, variant: str = "mixed", n_joints: int | None = None
) -> Scene:
    """Objects on a grid (spacing: largest diameter + 1-2 cm), joints between neighbours."""
    _check_variant(variant)
    if grid not in DENSE_GRIDS:
        raise ValueError(f"grid: expected one of {tuple(DENSE_GRIDS)}, got {grid!r}")
    rows, cols = DENSE_GRIDS[grid]
    n = rows * cols
    n_joints = max(n - 3, 0) if n_joints is None else n_joints
    if not 0 <= n_joints <= n - 1:
        raise ValueError(f"n_joints: must be in [0, {n - 1}] for a {grid} grid, got {n_joints}")
    d = rng.uniform(*DIAMETER_RANGE, size=n)
    pitch = DIAMETER_RANGE[1] + rng.uniform(0.01, 0.02)
    gx, gy = np.meshgrid(np.arange(cols) - (cols - 1) / 2, np.arange(rows) - (rows - 1) / 2)
    x = pitch * np.stack([gx.ravel(), gy.ravel()], axis=1)
    rot = rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    x = x @ R.T + rng.normal(0, 0.003, size=x.shape)
    neigh = [(k, k + 1) for k in range(n) if (k + 1) % cols != 0]
    neigh += [(k, k + cols) for k in range(n - cols)]
    edges = _random_forest_edges(rng, n, n_joints, neigh)
    r = d / 2
    joints = tuple(
        make_joint(rng, _joint_type(rng, variant), a, b, x[a], x[b], r[a], r[b]) for a, b in edges
    )
    return Scene(d, x, joints, Physics(), "dense", variant, grid)


def shifted_scene(rng: np.random.Generator, n_objects: int | None = None) -> Scene:
    """The sim-to-real stand-in: 2-5 objects, 1-3 fixed joints, perturbed physics and
    observation noise (friction x0.6-1.5, mass x0.7-1.4, more damping, 2-4 mm noise)."""
    n = int(rng.integers(2, 6)) if n_objects is None else n_objects
    if not 2 <= n <= 5:
        raise ValueError(f"n_objects: the shifted family has 2-5 objects, got {n}")
    n_joints = int(rng.integers(1, min(3, n - 1) + 1))
    base = sparse_scene(rng, n, "fixed", n_joints, radius=0.22)
    phys = Physics(
        mass_scale=rng.uniform(0.7, 1.4, size=n),
        friction=rng.uniform(0.6, 1.5, size=n) * 0.4,
        pusher_friction=float(rng.uniform(0.2, 0.5)),
        linear_damping=float(rng.uniform(0.04, 0.5)),
        angular_damping=float(rng.uniform(0.04, 0.5)),
        position_noise=float(rng.uniform(0.002, 0.004)),
    )
    return Scene(base.diameters, base.positions, base.joints, phys, "shifted", "fixed")


def _check_variant(variant: str) -> None:
    if variant not in JOINT_VARIANTS:
        raise ValueError(f"variant: expected one of {JOINT_VARIANTS}, got {variant!r}")
