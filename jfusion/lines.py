"""Line segments from a 2D laser scan: sphere-of-influence clustering, IEPF split-and-merge, TLS refit.

This is System 1's first stage (DESIGN.md §System 1, items 1–2). The extraction is discrete logic
(graph components, recursive splitting, greedy merging) with data-dependent sizes, so it runs on the
host in NumPy; its output, :class:`Segments`, is a fixed-capacity pytree (padding + ``valid`` mask)
so that everything downstream (the local model, the ray-cast kernels, the Hausdorff scan matcher)
compiles once per capacity and vmaps over frames.

Pipeline, for the valid readings of one scan in beam order (invalid readings are dropped, never
turned into points at the origin):

1. **Sphere-of-influence clustering** (Toussaint's SOI graph): rᵢ = distance from point i to its
   nearest neighbour among the valid points; i and j are linked when |pᵢ − pⱼ| ≤ rᵢ + rⱼ (and, when
   ``max_link_distance`` is set, |pᵢ − pⱼ| ≤ ``max_link_distance``). Clusters are the connected
   components of that graph.
2. **Iterative End-Point Fit** per cluster (points in beam order): the chord through the first and
   last point; split at the point farthest from it (relative to its threshold ``split_sigmas`` · σᵢ,
   σᵢ the range noise at the point's range) while that distance exceeds the threshold; the break
   point goes to the side whose chord it is closer to.
3. **Merge** collinear neighbours (consecutive groups in beam order, also across clusters, since the
   SOI graph can cut a noisy wall where two points happen to pair up): two groups are merged when
   the gap between them is at most ``merge_gap`` and one total-least-squares line explains them as
   well as two do, up to noise (a likelihood-ratio test on the σ-normalised residuals), best pair
   first until no pair qualifies. Fragments of fewer than ``min_points`` points are dropped, points
   at the boundary of two touching groups (a corner) move to the line they are nearer to, and
   merge / drop / move repeat (at most 4 rounds) until nothing changes.
4. **Total-least-squares refit** (orthogonal regression) of each group: the line through the
   centroid along the principal axis of the points' scatter; its RMS orthogonal residual is
   reported. End points are the extreme points (along the line) projected onto the fitted line
   along their beam, i.e. the ray from the sensor through the point — the sensor measures range
   along that ray, so this projection removes the range noise of the extreme point instead of
   keeping its along-wall component (σ·cos α for the orthogonal projection, 3.5 cm at 45° incidence
   with the SICK PLS). Where the beam grazes the line (angle below ``grazing_angle``), the
   orthogonal projection is used. Two touching segments meeting at more than ``corner_angle`` end
   at the intersection of their lines (the corner), when it lies within ``corner_distance``.
5. Segments shorter than ``min_length`` are dropped; when more than ``capacity`` remain, the ones
   with the most points are kept (then in beam order).

Based on: Toussaint, "A graph-theoretical primal sketch" (1988) for the SOI graph; Duda & Hart's
iterative end-point fit and Nguyen et al., "A comparison of line extraction algorithms using 2D
laser rangefinder for indoor mobile robotics" (IROS 2005) for split-and-merge; and the seed paper,
"Fusion of range and visual data for the extraction of scene structure information".
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .errors import InputError, check_array
from .geometry import SE2
from .scan import LaserScan, SensorProfile, profile_named

__all__ = [
    "LineParams",
    "Segments",
    "extract_lines",
    "extract_lines_from_points",
    "soi_clusters",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class LineParams:
    """Thresholds of the line extractor, in metres (angles in radians).

    The range noise model is σᵢ = max(``noise_abs``, ``noise_rel`` · rᵢ) at range rᵢ (the sensor
    profile's model: the URG-04LX's ±10 mm to 1 m, then 1 %). The bare defaults take the SICK PLS's
    "5 cm accuracy" as σ, three times the σ = 1.7 cm of its profile (``jfusion.scan.SICK_PLS``,
    which reads the figure as a 3σ bound): conservative for a scanner of unknown noise, but with a
    15 cm split threshold IEPF can leave the corner of a 0.45 m box unsplit when it lies near the
    end of an SOI cluster. Use :meth:`for_profile` for a known sensor.

    Attributes:
        noise_abs: range noise std at short range (m).
        noise_rel: range noise std per metre of range.
        split_sigmas: IEPF splits a group while a point lies farther than ``split_sigmas`` · σᵢ
            from the chord through the group's end points.
        merge_chi2: two neighbouring groups merge when one line explains them as well as two:
            (SSR_union − SSR₁ − SSR₂) ≤ ``merge_chi2``, with SSR the sum of squared orthogonal TLS
            residuals divided by σᵢ² (a likelihood-ratio test with 2 degrees of freedom). The
            default 25 is well above the χ²₂ 99 % quantile (9.2) because IEPF cuts fragments exactly
            where the noise looks least collinear; a 5-point protrusion of 6σ scores ~180.
        merge_gap: largest distance between the facing end points of two groups that may merge (m);
            keeps door openings open.
        max_link_distance: optional cap on the length of an SOI link (m); ``None`` for the pure SOI
            graph. Stops isolated far points (two stray returns are each other's nearest
            neighbour) from bridging across open space.
        min_points: fewest points a segment may have.
        min_length: shortest segment kept (m).
        corner_angle: two touching segments (consecutive in beam order with no jump between
            them, see ``_touching``) whose lines meet at more than this angle end at their lines'
            intersection (rad).
        corner_distance: ... provided the intersection is within this distance of the extreme
            points of both (m).
        grazing_angle: below this angle between a beam and the fitted line, end points are projected
            orthogonally instead of along the beam (rad).
        capacity: the fixed number of segment slots of the output (padding + mask).
    """

    noise_abs: float = 0.05
    noise_rel: float = 0.0
    split_sigmas: float = 3.0
    merge_chi2: float = 25.0
    merge_gap: float = 0.5
    max_link_distance: float | None = 0.5
    min_points: int = 5
    min_length: float = 0.15
    corner_angle: float = math.radians(30.0)
    corner_distance: float = 0.3
    grazing_angle: float = math.radians(10.0)
    capacity: int = 32

    def __post_init__(self):
        for name in (
            "noise_abs",
            "noise_rel",
            "split_sigmas",
            "merge_chi2",
            "merge_gap",
            "min_length",
            "corner_angle",
            "corner_distance",
            "grazing_angle",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"LineParams.{name}: must be a finite number >= 0, got {v!r}")
        if not (self.noise_abs > 0 and self.split_sigmas > 0):
            raise InputError(
                f"LineParams.noise_abs, split_sigmas: must be > 0, got {self.noise_abs}, {self.split_sigmas}"
            )
        if self.max_link_distance is not None and not self.max_link_distance > 0:
            raise InputError(f"LineParams.max_link_distance: must be > 0 or None, got {self.max_link_distance}")
        if not (isinstance(self.min_points, int) and self.min_points >= 2):
            raise InputError(f"LineParams.min_points: must be an int >= 2, got {self.min_points!r}")
        if not (isinstance(self.capacity, int) and self.capacity >= 1):
            raise InputError(f"LineParams.capacity: must be an int >= 1, got {self.capacity!r}")

    def sigma(self, r):
        """Range noise std σ(r) = max(noise_abs, noise_rel · r) (m)."""
        return np.maximum(self.noise_abs, self.noise_rel * np.asarray(r))

    @classmethod
    def for_profile(cls, profile: SensorProfile | str, **overrides) -> "LineParams":
        """Defaults for a sensor profile (a :class:`~jfusion.scan.SensorProfile` or its name).

        The noise model comes from the profile; IEPF splits at 3σ.

        * ``sick_pls`` (181 beams at 1°, σ = 1.67 cm): split 5 cm, merge gap 0.5 m, SOI links
          ≤ 0.5 m (the beam spacing at 28 m), ≥ 5 points, ≥ 0.15 m, corners within 0.3 m, 32 slots.
        * ``urg_04lx`` (682 beams at 0.35°, σ = max(1 cm, 1 % r), ≤ 5.6 m): split max(3 cm, 3 % r),
          merge gap 0.25 m, SOI links ≤ 0.25 m, ≥ 8 points, ≥ 0.10 m, corners within 0.3 m,
          64 slots.
        * any other :class:`SensorProfile`: its noise model with the SICK PLS values for the rest,
          and 64 slots above 360 beams.

        Any field can be overridden by keyword.

        Raises:
            InputError: an unknown profile name.
        """
        profile = profile_named(profile)
        noise_rel = profile.noise_rel if math.isfinite(profile.noise_knee) else 0.0
        base = dict(noise_abs=profile.noise_abs, noise_rel=noise_rel, capacity=32 if profile.n_beams <= 360 else 64)
        tuned = {
            "sick_pls": {},
            "urg_04lx": dict(
                merge_gap=0.25,
                max_link_distance=0.25,
                min_points=8,
                min_length=0.10,
            ),
        }
        return cls(**{**base, **tuned.get(profile.name, {}), **overrides})


class Segments(eqx.Module):
    """A fixed-capacity set of 2D line segments (padding + mask), in the frame of their scan.

    Attributes:
        endpoints: (K, 2, 2) end points [[a_x, a_y], [b_x, b_y]] (m); a comes first in beam order
            (counter-clockwise). Padding slots hold zeros.
        normals: (K, 2) unit normals of the fitted lines, pointing to the side of the sensor
            origin the scan was taken from; zeros in padding slots.
        valid: (K,) which slots hold a segment.
        n_points: (K,) laser points the segment was fitted to (0 in padding slots).
        rms: (K,) RMS orthogonal residual of those points to the fitted line (m).
    """

    endpoints: Float[Array, "*batch k 2 2"]
    normals: Float[Array, "*batch k 2"]
    valid: Bool[Array, "*batch k"]
    n_points: Int[Array, "*batch k"]
    rms: Float[Array, "*batch k"]

    @property
    def capacity(self) -> int:
        """K, the number of slots."""
        return self.valid.shape[-1]

    @property
    def n_valid(self) -> Int[Array, "*batch"]:
        """Number of valid segments."""
        return jnp.sum(self.valid, axis=-1)

    def lengths(self) -> Float[Array, "*batch k"]:
        """Segment lengths |b − a| (m); 0 in padding slots."""
        d = self.endpoints[..., 1, :] - self.endpoints[..., 0, :]
        return jnp.where(self.valid, jnp.sqrt(jnp.sum(d * d, axis=-1)), 0.0)

    def transform(self, T: SE2) -> "Segments":
        """The segments mapped by a planar pose: end points p ↦ T @ p, normals rotated.

        With ``T = T_a_b`` and segments in frame b, the result is in frame a.
        """
        ep = T.apply(self.endpoints)
        n = T.rotation().apply(self.normals)
        m = self.valid[..., None]
        return dataclasses.replace(
            self,
            endpoints=jnp.where(m[..., None], ep, 0.0),
            normals=jnp.where(m, n, 0.0),
        )

    @classmethod
    def from_endpoints(cls, endpoints, *, capacity: int | None = None, valid=None) -> "Segments":
        """Segments from explicit end points (K, 2, 2), padded to ``capacity``.

        Normals are the left normals of a → b (counter-clockwise segments seen from the origin
        then face it); ``n_points`` and ``rms`` are 0. Host-side (concrete arrays).

        Raises:
            InputError: more segments than ``capacity``; a zero-length valid segment.
        """
        ep = np.asarray(check_array(endpoints, "endpoints", shape=(None, 2, 2)), dtype=float)
        k = ep.shape[0]
        cap = k if capacity is None else int(capacity)
        if k > cap:
            raise InputError(f"endpoints: {k} segments exceed capacity {cap}")
        v = np.ones(k, bool) if valid is None else np.asarray(valid, bool).reshape(k)
        d = ep[:, 1] - ep[:, 0]
        length = np.linalg.norm(d, axis=-1)
        if np.any(v & (length <= 0)):
            raise InputError(f"endpoints: segment(s) {np.flatnonzero(v & (length <= 0)).tolist()} have zero length")
        n = np.stack([-d[:, 1], d[:, 0]], axis=-1) / np.where(length > 0, length, 1.0)[:, None]
        out = _empty_numpy(cap)
        out["endpoints"][:k] = np.where(v[:, None, None], ep, 0.0)
        out["normals"][:k] = np.where(v[:, None], n, 0.0)
        out["valid"][:k] = v
        return cls(**{key: jnp.asarray(val) for key, val in out.items()})

    @classmethod
    def empty(cls, capacity: int) -> "Segments":
        """A set with ``capacity`` slots and no segment."""
        return cls(**{key: jnp.asarray(val) for key, val in _empty_numpy(int(capacity)).items()})


def _empty_numpy(capacity: int) -> dict[str, np.ndarray]:
    return dict(
        endpoints=np.zeros((capacity, 2, 2)),
        normals=np.zeros((capacity, 2)),
        valid=np.zeros(capacity, bool),
        n_points=np.zeros(capacity, np.int32),
        rms=np.zeros(capacity),
    )


# --------------------------------------------------------------------------------------------------
# Sphere-of-influence clustering


def soi_clusters(points, *, max_link_distance: float | None = None) -> np.ndarray:
    """Cluster labels of the sphere-of-influence graph of a 2D point set (host-side NumPy).

    rᵢ = minₖ≠ᵢ |pᵢ − pₖ|; i ~ j when |pᵢ − pⱼ| ≤ rᵢ + rⱼ (and ≤ ``max_link_distance`` when given).
    Clusters are the connected components, labelled 0, 1, ... in order of their first point.

    Args:
        points: (M, 2) points (m), all valid.
        max_link_distance: optional cap on link length (m).

    Returns:
        (M,) int labels.

    Based on: G. T. Toussaint, "A graph-theoretical primal sketch", 1988.
    """
    p = np.asarray(points, dtype=float)
    m = p.shape[0]
    if m == 0:
        return np.zeros(0, np.int64)
    if m == 1:
        return np.zeros(1, np.int64)
    # squared distances from the Gram matrix, |pᵢ − pⱼ|² = |pᵢ|² + |pⱼ|² − 2 pᵢ·pⱼ, and the link test
    # squared, d² ≤ (rᵢ + rⱼ)²: no (M, M, 2) difference array, no square root per pair (3.5× faster)
    sq = np.einsum("ij,ij->i", p, p)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (p @ p.T)
    np.fill_diagonal(d2, np.inf)
    r = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    reach = r[:, None] + r[None, :]
    link = d2 <= reach * reach
    if max_link_distance is not None:
        link &= d2 <= max_link_distance * max_link_distance
    ii, jj = np.nonzero(link)
    upper = ii < jj
    ii, jj = ii[upper], jj[upper]
    # Connected components by min-label hooking with pointer jumping (a few vectorised rounds).
    roots = np.arange(m)
    while True:
        lo = np.minimum(roots[ii], roots[jj])
        hooked = roots.copy()
        np.minimum.at(hooked, roots[ii], lo)
        np.minimum.at(hooked, roots[jj], lo)
        while True:  # pointer jumping: every node points to its tree's root
            jumped = hooked[hooked]
            if np.array_equal(jumped, hooked):
                break
            hooked = jumped
        hooked = hooked[roots]
        if np.array_equal(hooked, roots):
            break
        roots = hooked
    _, labels = np.unique(roots, return_inverse=True)  # roots are minimal indices: ordered by first point
    return labels.astype(np.int64)


# --------------------------------------------------------------------------------------------------
# IEPF split-and-merge and the TLS fit


@dataclasses.dataclass
class _Fit:
    centroid: np.ndarray
    direction: np.ndarray
    normal: np.ndarray
    rms: float
    residuals: np.ndarray


def _tls(p: np.ndarray) -> _Fit:
    """Orthogonal-regression line through p (n, 2): centroid + principal axis of the scatter.

    The normal is the eigenvector of the smallest eigenvalue λ of the scatter matrix
    Σ = 1/n Σᵢ (pᵢ − c)(pᵢ − c)ᵀ = [[a, b], [b, d]], in closed form: the principal axis is at
    φ = ½ atan2(2b, a − d), λ = (a + d)/2 − √(((a − d)/2)² + b²); the RMS orthogonal residual is √λ.
    """
    n = p.shape[0]
    c = p.sum(axis=0) / n
    q = p - c
    a, b, d = (q[:, 0] @ q[:, 0]) / n, (q[:, 0] @ q[:, 1]) / n, (q[:, 1] @ q[:, 1]) / n
    phi = 0.5 * math.atan2(2.0 * b, a - d)
    direction = np.array([math.cos(phi), math.sin(phi)])
    normal = np.array([-direction[1], direction[0]])
    lam = 0.5 * (a + d) - math.hypot(0.5 * (a - d), b)
    return _Fit(c, direction, normal, math.sqrt(max(lam, 0.0)), q @ normal)


def _chord_distances(p: np.ndarray) -> np.ndarray:
    """Distance of each point of p (n, 2) to the chord through p[0] and p[-1]."""
    a, b = p[0], p[-1]
    d = b - a
    ln = math.hypot(d[0], d[1])
    if ln <= 1e-12:
        return np.linalg.norm(p - a, axis=-1)
    return np.abs((p[:, 0] - a[0]) * d[1] - (p[:, 1] - a[1]) * d[0]) / ln


def _point_line_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    ln = math.hypot(d[0], d[1])
    if ln <= 1e-12:
        return float(np.linalg.norm(q - a))
    return abs((q[0] - a[0]) * d[1] - (q[1] - a[1]) * d[0]) / ln


def _iepf(p: np.ndarray, thr: np.ndarray) -> list[tuple[int, int]]:
    """Split p (n, 2), in beam order, into index ranges [s, e) by iterative end-point fit.

    ``thr`` (n,) is each point's split threshold; a range splits at the point with the largest
    distance-to-threshold ratio while that ratio exceeds 1.
    """
    out: list[tuple[int, int]] = []
    stack = [(0, p.shape[0])]
    while stack:
        s, e = stack.pop()
        if e - s <= 2:
            out.append((s, e))
            continue
        ratio = _chord_distances(p[s:e]) / thr[s:e]
        k = int(np.argmax(ratio))
        if ratio[k] <= 1.0 or k == 0 or k == e - s - 1:
            out.append((s, e))
            continue
        k += s
        # The break point goes to the side whose chord (without it) it is nearer to: it may lie on
        # either wall of a corner.
        dl = _point_line_distance(p[k], p[s], p[k - 1]) if k - s >= 2 else math.inf
        dr = _point_line_distance(p[k], p[k + 1], p[e - 1]) if e - k - 1 >= 2 else math.inf
        cut = k + 1 if dl <= dr else k
        stack.append((cut, e))
        stack.append((s, cut))
    out.sort()
    return out


def _merge(groups: list[np.ndarray], p: np.ndarray, sigma: np.ndarray, prm: LineParams) -> list[np.ndarray]:
    """Greedily merge neighbouring groups (index arrays into p, in beam order), best pair first.

    The cost of a pair is the likelihood-ratio statistic of one line against two,
    SSR(g₁ ∪ g₂) − SSR(g₁) − SSR(g₂) with SSR = Σ (orthogonal TLS residual / σᵢ)²; pairs farther
    apart than ``merge_gap`` or above ``merge_chi2`` never merge.
    """
    groups = list(groups)
    known: dict[bytes, float] = {}

    def ssr(g: np.ndarray) -> float:
        if g.size <= 2:
            return 0.0
        key = g.tobytes()
        if key not in known:
            r = _tls(p[g]).residuals / sigma[g]
            known[key] = float(r @ r)
        return known[key]

    def cost(g1: np.ndarray, g2: np.ndarray) -> float:
        gap = p[g2[0]] - p[g1[-1]]
        if math.hypot(gap[0], gap[1]) > prm.merge_gap:
            return math.inf
        stat = ssr(np.concatenate([g1, g2])) - ssr(g1) - ssr(g2)
        return stat if stat <= prm.merge_chi2 else math.inf

    costs = [cost(groups[i], groups[i + 1]) for i in range(len(groups) - 1)]
    while costs:
        i = int(np.argmin(costs))
        if not math.isfinite(costs[i]):
            break
        groups[i : i + 2] = [np.concatenate([groups[i], groups[i + 1]])]
        del costs[i]
        if i < len(costs):
            costs[i] = cost(groups[i], groups[i + 1])
        if i > 0:
            costs[i - 1] = cost(groups[i - 1], groups[i])
    return groups


def _touching(g1: np.ndarray, g2: np.ndarray, p: np.ndarray) -> bool:
    """Whether g2 continues g1 with no jump between them, so that they meet at a corner.

    At most a few points (fragments too small to keep) may lie between them in beam order, and
    their facing points may be at most (k + 3) local point spacings apart, k the points between
    (the spacing: the median of the 3 steps next to the boundary on each side).
    """
    k = int(g2[0] - g1[-1] - 1)
    if k < 0 or k > 4:
        return False
    d = np.concatenate([np.diff(p[g1[-4:]], axis=0), np.diff(p[g2[:4]], axis=0)])
    steps = np.sort(np.hypot(d[:, 0], d[:, 1]))
    n = steps.size
    spacing = float(0.5 * (steps[(n - 1) // 2] + steps[n // 2])) if n else 0.0  # the median
    gap = p[g2[0]] - p[g1[-1]]
    return bool(math.hypot(gap[0], gap[1]) <= (k + 3) * spacing)


def _reassign(groups: list[np.ndarray], touching: list[bool], p: np.ndarray) -> list[np.ndarray]:
    """Move points across the boundary of touching groups to the line they are nearer to.

    IEPF cuts a corner at one point; with noisy points the few points next to the cut can sit
    within the split threshold of the other wall's line. Up to three passes of refit-and-move.
    """
    groups = [g.copy() for g in groups]

    def dist(i: int, f: _Fit) -> float:
        return abs(float(f.normal @ (p[i] - f.centroid)))

    for _ in range(3):
        changed = False
        for i, touch in enumerate(touching):
            if not touch:
                continue
            g1, g2 = groups[i], groups[i + 1]
            f1, f2 = _tls(p[g1]), _tls(p[g2])
            while g1.size > 2 and dist(g1[-1], f2) < dist(g1[-1], f1):
                g1, g2 = g1[:-1], np.concatenate([g1[-1:], g2])
                changed = True
            while g2.size > 2 and dist(g2[0], f1) < dist(g2[0], f2):
                g1, g2 = np.concatenate([g1, g2[:1]]), g2[1:]
                changed = True
            groups[i], groups[i + 1] = g1, g2
        if not changed:
            break
    return groups


def _intersect(f1: _Fit, f2: _Fit) -> np.ndarray:
    """Intersection of two (non-parallel) fitted lines nᵢ · x = nᵢ · cᵢ."""
    a = np.stack([f1.normal, f2.normal])
    rhs = np.array([f1.normal @ f1.centroid, f2.normal @ f2.centroid])
    return np.linalg.solve(a, rhs)


def _endpoint(q: np.ndarray, fit: _Fit, origin: np.ndarray, sin_grazing: float) -> np.ndarray:
    """Project q onto the fitted line along the ray origin → q (orthogonally when it grazes)."""
    u = q - origin
    nu = float(fit.normal @ u)
    lu = math.hypot(u[0], u[1])
    off = float(fit.normal @ (fit.centroid - origin))
    if lu > 0 and abs(nu) >= sin_grazing * lu:
        return origin + u * (off / nu)
    return q - fit.normal * float(fit.normal @ (q - fit.centroid))


def extract_lines_from_points(
    points, valid=None, *, origin=(0.0, 0.0), params: LineParams | None = None
) -> Segments:
    """Line segments from ordered 2D scan points (host-side NumPy; see the module docstring).

    This is :func:`extract_lines` for points that are not (or no longer) a :class:`LaserScan`,
    e.g. a scan moved by a rigid motion: extraction commutes with rigid motions of the points and
    the sensor origin together.

    Args:
        points: (N, 2) points in beam order (m).
        valid: (N,) mask; ``None`` means all valid. Invalid entries are ignored whatever they hold.
        origin: (2,) sensor position in the points' frame (m), used for the beam projection of end
            points and the orientation of normals.
        params: thresholds; ``LineParams()`` (σ = 5 cm) when ``None``.

    Returns:
        :class:`Segments` with ``params.capacity`` slots, in beam order.

    Raises:
        ShapeError, NonFiniteError: malformed points (non-finite values at valid entries).
    """
    prm = LineParams() if params is None else params
    if not isinstance(prm, LineParams):
        raise InputError(f"params: expected a LineParams, got {type(prm).__name__}")
    pts = np.asarray(check_array(points, "points", shape=(None, 2), finite=False), dtype=float)
    n = pts.shape[0]
    if valid is None:
        mask = np.ones(n, bool)
    else:
        mask = np.asarray(check_array(valid, "valid", shape=(n,), dtype="bool"), bool)
    p = pts[mask]
    check_array(p, "points[valid]")
    o = np.asarray(check_array(origin, "origin", shape=(2,)), dtype=float)

    sigma = prm.sigma(np.linalg.norm(p - o, axis=-1))
    labels = soi_clusters(p, max_link_distance=prm.max_link_distance)
    groups: list[np.ndarray] = []
    for lab in range(int(labels.max()) + 1 if labels.size else 0):
        idx = np.flatnonzero(labels == lab)  # beam order within the cluster
        if idx.size < 2:
            continue
        for s, e in _iepf(p[idx], prm.split_sigmas * sigma[idx]):
            groups.append(idx[s:e])
    groups.sort(key=lambda g: int(g[0]))
    # Merge, drop the fragments too small to be a segment (an outlier that IEPF cut off), move
    # corner points to the line they are nearer to, and repeat until nothing changes: each step
    # can enable a merge the previous one blocked.
    for _ in range(4):
        before = [g.tobytes() for g in groups]
        groups = _merge(groups, p, sigma, prm)
        groups = [g for g in groups if g.size >= prm.min_points]
        touching = [_touching(g1, g2, p) for g1, g2 in zip(groups, groups[1:])]
        groups = _reassign(groups, touching, p)
        keep = [i for i, g in enumerate(groups) if g.size >= prm.min_points]
        touching = [touching[i] and i + 1 in keep for i in keep[:-1]]
        groups = [groups[i] for i in keep]
        if [g.tobytes() for g in groups] == before:
            break

    sin_g = math.sin(prm.grazing_angle)
    fits, ends, raw = [], [], []
    for g in groups:
        q = p[g]
        fit = _tls(q)
        # Orient the direction with beam order and the normal towards the sensor.
        if fit.direction @ (q[-1] - q[0]) < 0:
            fit.direction = -fit.direction
        if fit.normal @ (o - fit.centroid) < 0:
            fit.normal = -fit.normal
        t = (q - fit.centroid) @ fit.direction
        extremes = q[[int(np.argmin(t)), int(np.argmax(t))]]
        fits.append(fit)
        raw.append(extremes)
        ends.append(np.stack([_endpoint(e, fit, o, sin_g) for e in extremes]))
    cos_c = math.cos(prm.corner_angle)
    for i, touch in enumerate(touching):
        if not touch:
            continue
        f1, f2 = fits[i], fits[i + 1]
        if abs(float(f1.direction @ f2.direction)) > cos_c:
            continue
        x = _intersect(f1, f2)
        if max(np.linalg.norm(x - raw[i][1]), np.linalg.norm(x - raw[i + 1][0])) <= prm.corner_distance:
            ends[i][1] = x
            ends[i + 1][0] = x
    found = []
    for g, fit, ep in zip(groups, fits, ends):
        if np.linalg.norm(ep[1] - ep[0]) < prm.min_length:
            continue
        found.append((g.size, ep, fit.normal, fit.rms))
    if len(found) > prm.capacity:
        keep = sorted(
            range(len(found)), key=lambda i: (-found[i][0], -float(np.linalg.norm(found[i][1][1] - found[i][1][0])))
        )
        found = [found[i] for i in sorted(keep[: prm.capacity])]
    out = _empty_numpy(prm.capacity)
    for k, (cnt, ep, nrm, rms) in enumerate(found):
        out["endpoints"][k] = ep
        out["normals"][k] = nrm
        out["valid"][k] = True
        out["n_points"][k] = cnt
        out["rms"][k] = rms
    return Segments(**jax.device_put(out))


def extract_lines(scan: LaserScan, params: LineParams | None = None) -> Segments:
    """Line segments of a laser scan, in the laser frame (host-side NumPy).

    Invalid readings (``scan.valid == False``) are not points. A batch of scans (leading axes on
    the scan's arrays) gives a batch of :class:`Segments` with the same leading axes.

    Args:
        scan: the scan (concrete arrays: this runs outside ``jit``).
        params: thresholds; ``None`` for ``LineParams()`` (σ = 5 cm; use
            ``LineParams.for_profile(profile)`` for other sensors).

    Returns:
        :class:`Segments` with ``params.capacity`` slots.

    Raises:
        InputError: ``scan`` is not a LaserScan, or it is traced (called under ``jit``/``vmap``).

    Example:
        >>> from jfusion.scan import SICK_PLS
        >>> segs = extract_lines(SICK_PLS.scan(ranges), LineParams.for_profile(SICK_PLS))
    """
    if not isinstance(scan, LaserScan):
        raise InputError(f"scan: expected a LaserScan, got {type(scan).__name__}")
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(scan)):
        raise InputError("scan: extract_lines runs on the host (NumPy); call it outside jit/vmap")
    prm = LineParams() if params is None else params
    batch = scan.ranges.shape[:-1]
    if batch:
        flat = jax.tree.map(lambda x: np.asarray(x).reshape((-1,) + x.shape[len(batch) :]), scan)
        items = [
            extract_lines(jax.tree.map(lambda x, i=i: x[i], flat), prm) for i in range(flat.ranges.shape[0])
        ]
        return jax.tree.map(lambda *xs: jnp.stack(xs).reshape(batch + xs[0].shape), *items)
    # host-side points (NumPy, the scan's precision): r (cos θ, sin θ), θ = angle_min + i · increment
    r = np.asarray(scan.ranges)
    valid = np.asarray(scan.valid, bool)
    th = np.asarray(scan.angle_min, r.dtype) + np.arange(r.shape[-1], dtype=r.dtype) * np.asarray(scan.angle_increment, r.dtype)
    r = np.where(valid, r, 0.0).astype(r.dtype)
    pts = np.stack([r * np.cos(th), r * np.sin(th)], axis=-1).astype(float)
    return extract_lines_from_points(pts, valid, params=prm)
