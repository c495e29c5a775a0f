"""Instance fusion by voxel overlap (GAS): each observation (one mask lifted to 3D) is voxelised at
``voxel_size_m`` and merged into the existing instance of the same class with the highest overlap
above the threshold, else it starts a new instance.

Voxel sets are sorted unique int64 keys (``i, j, k`` packed 21 bits each), so an intersection (and the
union an instance absorbs) is one merge of two sorted arrays (a stable sort of their concatenation) or,
for a much smaller set, binary searches, and nothing loops over voxels in Python.  Candidates are pre-filtered
with the instances' voxel bounding boxes (one vectorised test over all instances).

Two criteria (``semantics.merge_criterion``):

- ``iou``: |A∩B| / |A∪B| > ``merge_iou`` (GAS's rule, 0.3).  A partial view of a large object (a third
  of a table) has a small IoU with the whole table even when it lies entirely inside it.
- ``overlap``: |A∩B| / min(|A|, |B|) > ``merge_overlap``: a partial view inside an instance scores 1.

``overlap`` (0.5) is the default: on rendered rooms with the oracle detector and no final pass, ``iou``
left 20–26 online instances for 4 objects (precision@0.25 0.15–0.17) against 9–13 for ``overlap``
(0.31–0.44); on a synthetic scene at 640×480, 17 vs 12 online instances for 10 objects.  Surface
voxels of views from different sides barely overlap, so the final pass (:meth:`InstanceMap.merge_oversplit`)
also merges same-class instances that touch along ``contact_voxels`` voxels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_indices(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """N×3 int64 voxel indices ``floor(p / voxel_size_m)``."""
    return np.floor(np.asarray(points, dtype=np.float64) / voxel_size_m).astype(np.int64)


def _check_range(lo: np.ndarray, hi: np.ndarray) -> None:
    if lo.min() < -_OFFSET or hi.max() >= _OFFSET:
        raise ValueError(f"voxel index outside ±{_OFFSET}: points too far from the origin for this voxel size")


def pack_keys(ijk: np.ndarray, lo: np.ndarray | None = None, hi: np.ndarray | None = None) -> np.ndarray:
    """Pack N×3 voxel indices into int64 keys (each index in [-2^20, 2^20)); ``lo``/``hi``: the
    indices' per-axis bounds when the caller has them already."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if ijk.size:
        _check_range(ijk.min(0) if lo is None else lo, ijk.max(0) if hi is None else hi)
    u = ijk + _OFFSET
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`: N int64 keys -> N×3 voxel indices."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _OFFSET


def sorted_unique(keys: np.ndarray) -> np.ndarray:
    """``np.unique`` of an int64 array by sort + neighbour difference (several times faster than
    ``np.unique`` on the few thousand keys of one observation)."""
    keys = np.sort(keys)
    if len(keys) < 2:
        return keys
    keep = np.empty(len(keys), dtype=bool)
    keep[0] = True
    np.not_equal(keys[1:], keys[:-1], out=keep[1:])
    return keys[keep]


def voxelise(points: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(keys, lo, hi)``: sorted unique int64 keys of the voxels occupied by N×3 ``points`` and the
    voxel-index bounding box (each 3 int64)."""
    if len(points) == 0:
        z = np.zeros(3, dtype=np.int64)
        return np.zeros(0, dtype=np.int64), z, z
    # voxel_indices and pack_keys in 3×N layout (axis-0 reductions and column slices of an N×3 array
    # are several times slower) and in place where possible: the same keys, fewer temporaries
    f = np.array(np.asarray(points).T, dtype=np.float64, order="C")
    np.divide(f, voxel_size_m, out=f)
    np.floor(f, out=f)
    cols = f.astype(np.int64)
    lo, hi = cols.min(1), cols.max(1)
    _check_range(lo, hi)
    cols += _OFFSET
    keys = cols[0] << (2 * _BITS)
    np.left_shift(cols[1], _BITS, out=cols[1])
    keys |= cols[1]
    keys |= cols[2]
    return sorted_unique(keys), lo, hi


def _local_keys(cols: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, int, tuple]:
    """Keys of 3×N voxel indices ``cols`` packed relative to their bounds ``lo``/``hi`` with just the
    bits each axis needs (same order as :func:`pack_keys`), the number of bits used, and the per-axis
    bits."""
    bits = tuple(max(1, int(h - l).bit_length()) for l, h in zip(lo, hi))
    rel = (cols[0] - lo[0]) << (bits[1] + bits[2])
    rel |= (cols[1] - lo[1]) << bits[2]
    rel |= cols[2] - lo[2]
    return rel, sum(bits), bits


def _global_from_local(rel: np.ndarray, lo: np.ndarray, bits: tuple) -> np.ndarray:
    """:func:`pack_keys` keys of the voxels whose :func:`_local_keys` are ``rel``."""
    i = (rel >> (bits[1] + bits[2])) + (lo[0] + _OFFSET)
    j = ((rel >> bits[2]) & ((1 << bits[1]) - 1)) + (lo[1] + _OFFSET)
    k = (rel & ((1 << bits[2]) - 1)) + (lo[2] + _OFFSET)
    return (i << (2 * _BITS)) | (j << _BITS) | k


def _run_starts(sorted_values: np.ndarray) -> np.ndarray:
    """Boolean mask of the first element of each run of equal values."""
    keep = np.empty(len(sorted_values), dtype=bool)
    keep[:1] = True
    np.not_equal(sorted_values[1:], sorted_values[:-1], out=keep[1:])
    return keep


def unique_first(ijk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(pack_keys(ijk), return_index=True)`` of N×3 voxel indices: sorted unique keys and the
    index of each key's first occurrence.  Sorts (local key, index) pairs packed into one int64 (a
    plain sort is ~15x faster than the stable argsort ``np.unique`` uses for ``return_index``)."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if len(ijk) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cols = np.ascontiguousarray(ijk.T)
    lo, hi = cols.min(1), cols.max(1)
    _check_range(lo, hi)
    rel, nbits, bits = _local_keys(cols, lo, hi)
    ibits = max(1, (len(ijk) - 1).bit_length())
    if nbits + ibits > 62:
        return np.unique(pack_keys(ijk, lo, hi), return_index=True)
    comp = np.sort((rel << ibits) | np.arange(len(ijk), dtype=np.int64))
    comp = comp[_run_starts(comp >> ibits)]
    return _global_from_local(comp >> ibits, lo, bits), comp & ((1 << ibits) - 1)


def voxel_keys(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Sorted unique int64 keys of the voxels occupied by N×3 ``points``."""
    return voxelise(points, voxel_size_m)[0]


def intersection_count(a: np.ndarray, b: np.ndarray) -> int:
    """|A∩B| of two sorted unique key arrays: by binary searches of the smaller in the larger when it is
    much smaller, else by one merge (:func:`sorted_union`)."""
    if len(a) == 0 or len(b) == 0:
        return 0
    if len(a) > len(b):
        a, b = b, a
    if _SEARCH_RATIO * len(a) < len(b):
        idx = np.searchsorted(b, a)
        idx[idx == len(b)] = len(b) - 1
        return int(np.count_nonzero(b[idx] == a))
    return _merged(a, b)[1]


#: :func:`intersection_count` searches the smaller set in the larger when it is this many times smaller
#: (|A| log |B| comparisons against a merge's |A| + |B|)
_SEARCH_RATIO = 8


def _merged(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, int]:
    """Both sorted unique arrays ``a`` and ``b`` in one sorted array and |A∩B| (the values that occur
    twice in it).  A stable sort of two sorted runs is one merge pass (timsort): several times cheaper
    than ``len(a)`` binary searches in ``b`` when the two are of similar size, as an observation and
    the instance it lands on."""
    c = np.concatenate((a, b))
    c.sort(kind="stable")
    return c, int(np.count_nonzero(c[1:] == c[:-1]))


def sorted_union(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, int]:
    """The sorted union of two sorted unique key arrays and |A∩B|."""
    c, inter = _merged(a, b)
    return (c[_run_starts(c)] if inter else c), inter


_NEIGHBOURS = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=np.int64)


def dilate_keys(keys: np.ndarray) -> np.ndarray:
    """Sorted unique keys of the voxels within one voxel (26-neighbourhood) of ``keys``."""
    if len(keys) == 0:
        return keys
    ijk = unpack_keys(keys)
    return np.unique(pack_keys((ijk[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)))


def contact_count(a: np.ndarray, b: np.ndarray) -> int:
    """Voxels of B that touch (share a face, edge or corner with, or coincide with) a voxel of A."""
    return intersection_count(dilate_keys(a), b)


def _iou_from(inter: int, na: int, nb: int) -> float:
    union = na + nb - inter
    return inter / union if union else 0.0


def _overlap_from(inter: int, na: int, nb: int) -> float:
    m = min(na, nb)
    return inter / m if m else 0.0


def voxel_iou(a: np.ndarray, b: np.ndarray) -> float:
    """|A∩B| / |A∪B| of two sorted unique key arrays (0 when both are empty)."""
    return _iou_from(intersection_count(a, b), len(a), len(b))


def overlap_ratio(a: np.ndarray, b: np.ndarray) -> float:
    """|A∩B| / min(|A|, |B|) of two sorted unique key arrays (0 when one is empty)."""
    return _overlap_from(intersection_count(a, b), len(a), len(b))


@dataclass
class Observation:
    """One detection lifted to 3D: world points (N×3), its class, COCO id, score and keyframe."""

    points: np.ndarray
    class_name: str
    coco_id: int
    score: float
    kf: int = -1
    _voxels: tuple | None = field(default=None, repr=False, compare=False)

    def voxels(self, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`voxelise` of the points, computed once per voxel size (an observation is tested
        against the map before it is added)."""
        if self._voxels is None or self._voxels[0] != voxel_size_m:
            self._voxels = (voxel_size_m, *voxelise(self.points, voxel_size_m))
        return self._voxels[1:]


@dataclass(frozen=True)
class Fused:
    """What :meth:`InstanceMap.add_frame` did with one observation: fused into (or started) instance
    ``instance_id`` with merge ``score`` (0 for a new instance), or skipped (``instance_id`` None) as
    landing on instance ``duplicate_of``, which this frame had already observed."""

    instance_id: int | None
    score: float
    duplicate_of: int | None = None


@dataclass(eq=False)
class Instance:
    """A fused 3D object.  ``keys``: sorted unique voxel keys; ``points``: world points (deduplicated on
    a grid of voxel_size/4); ``class_scores``: class -> summed detection score (weighted vote)."""


    id: int
    keys: np.ndarray
    chunks: list  # list of N_i×3 float32 point arrays, deduplicated lazily by :attr:`points`
    class_scores: dict[str, float]
    class_ids: dict[str, int]
    scores: list[float] = field(default_factory=list)
    keyframes: list[int] = field(default_factory=list)
    lo: np.ndarray = field(default_factory=lambda: np.zeros(3, np.int64))
    hi: np.ndarray = field(default_factory=lambda: np.zeros(3, np.int64))
    #: grid (m) on which :attr:`points` keeps one point per cell
    point_cell_m: float = 0.0125

    @property
    def points(self) -> np.ndarray:
        """World points (N×3 float32), one per ``point_cell_m`` cell.  Deduplicated on first access
        after a merge, not per observation, so fusing stays cheap."""
        if len(self.chunks) != 1:
            pts = np.concatenate(self.chunks) if self.chunks else np.zeros((0, 3), np.float32)
            self.chunks = [_dedupe_points(pts, self.point_cell_m)[0]]
        return self.chunks[0]

    @property
    def class_name(self) -> str:
        return max(self.class_scores.items(), key=lambda kv: (kv[1], kv[0]))[0]

    @property
    def coco_id(self) -> int:
        return self.class_ids[self.class_name]

    @property
    def score(self) -> float:
        """Mean detection score of the observations voting for the winning class."""
        return float(np.mean(self.scores)) if self.scores else 0.0

    @property
    def observations(self) -> int:
        """Number of distinct keyframes that saw this instance."""
        return len(set(self.keyframes))


def _dedupe_points(points: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per ``cell_m`` grid cell (the first), and the sorted cell keys, vectorised."""
    if len(points) == 0:
        return points, np.zeros(0, np.int64)
    keys, first = unique_first(voxel_indices(points, cell_m))
    return points[first], keys


class InstanceMap:
    """The growing set of instances.

    ``criterion``: ``"iou"`` or ``"overlap"``; ``threshold``: merge when the score is above it.
    """

    def __init__(self, voxel_size_m: float = 0.05, criterion: str = "iou", threshold: float = 0.3,
                 contact_voxels: int = 0):
        if criterion not in ("iou", "overlap"):
            raise ValueError(f"criterion must be 'iou' or 'overlap', got {criterion!r}")
        self.voxel_size_m = float(voxel_size_m)
        self.criterion = criterion
        self.threshold = float(threshold)
        self.contact_voxels = int(contact_voxels)
        self.instances: list[Instance] = []
        self._next_id = 0

    def score(self, a: np.ndarray, b: np.ndarray) -> float:
        return voxel_iou(a, b) if self.criterion == "iou" else overlap_ratio(a, b)

    def _candidates(self, lo: np.ndarray, hi: np.ndarray, class_name: str) -> list[Instance]:
        if not self.instances:
            return []
        los = np.stack([i.lo for i in self.instances])
        his = np.stack([i.hi for i in self.instances])
        touch = np.all((los <= hi) & (his >= lo), axis=1)
        return [self.instances[k] for k in np.flatnonzero(touch) if self.instances[k].class_name == class_name]

    def best_match(self, obs: Observation) -> tuple[Instance | None, float]:
        """The same-class instance ``obs`` would be fused into (None: it would start a new one) and the
        score, without changing the map."""
        keys, lo, hi = obs.voxels(self.voxel_size_m)
        if len(keys) == 0:
            raise ValueError("observation without points")
        return self._best(keys, lo, hi, obs.class_name)

    def overlapping(self, obs: Observation, ids: set[int]) -> Instance | None:
        """The instance among ``ids`` (any class) whose score with ``obs`` is highest above the
        threshold, or None; the map is not changed."""
        keys = obs.voxels(self.voxel_size_m)[0]
        best, best_s = None, self.threshold
        for inst in self.instances:
            if inst.id in ids:
                s = self.score(keys, inst.keys)
                if s > best_s:
                    best, best_s = inst, s
        return best

    def _best(self, keys: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              class_name: str) -> tuple[Instance | None, float]:
        best, best_s = None, 0.0
        for inst in self._candidates(lo, hi, class_name):
            s = self.score(keys, inst.keys)
            if s > best_s:
                best, best_s = inst, s
        return (best, best_s) if best is not None and best_s > self.threshold else (None, best_s)

    def add(self, obs: Observation) -> tuple[int, float]:
        """Fuse one observation; returns ``(instance id, best score)`` (score 0 for a new instance)."""
        keys, lo, hi = obs.voxels(self.voxel_size_m)
        if len(keys) == 0:
            raise ValueError("observation without points")
        best, best_s = self._best(keys, lo, hi, obs.class_name)
        if best is not None:
            self._absorb(best, keys, obs.points, {obs.class_name: obs.score}, {obs.class_name: obs.coco_id},
                         [obs.score], [obs.kf], lo, hi)
            return best.id, best_s
        return self._new_instance(obs, keys, lo, hi).id, 0.0

    def add_frame(self, observations: list[Observation], exclusive: bool = False) -> list[Fused]:
        """Fuse one keyframe's observations, in the given order: the same map and results as
        :meth:`add` on each in turn, with ``exclusive`` skipping an observation that
        :meth:`overlapping` places on an instance this frame already fused into (an object is
        detected once per frame).

        The instances' voxel boxes and classes are stacked once per frame (and kept current as the
        frame changes them), so each observation finds its candidates in one vectorised test; the
        search that scores the chosen instance also gives the keys it absorbs.  (Voxelising all of a
        frame's observations in one sort was measured slower: one observation's few thousand points
        stay in cache, a frame's 50 000 do not.)
        """
        obs_list = list(observations)
        if any(len(o.points) == 0 for o in obs_list):
            raise ValueError("observation without points")
        n0, n = len(self.instances), len(obs_list)
        # per instance: voxel box as [lo, -hi] (an observation's [hi, -lo] >= it on all six: the boxes
        # touch), class index and whether this frame fused into it (plain lists: a handful of
        # candidates is looked up per observation, and each NumPy call costs more than the lookup)
        box = np.zeros((n0 + n, 6), np.int64)
        names: dict[str, int] = {}
        cls_of: list[int] = []
        seen: list[bool] = [False] * n0
        if n0:
            box[:n0, :3] = [i.lo for i in self.instances]
            box[:n0, 3:] = [i.hi for i in self.instances]
            np.negative(box[:n0, 3:], out=box[:n0, 3:])
            cls_of = [names.setdefault(i.class_name, len(names)) for i in self.instances]
        out: list[Fused] = []
        for obs in obs_list:
            keys, lo, hi = obs.voxels(self.voxel_size_m)
            m = len(self.instances)
            touching = np.flatnonzero((box[:m] <= np.concatenate((hi, -lo))).all(1)).tolist()
            if exclusive:
                # an instance whose voxel box misses the observation shares no voxel with it and cannot
                # score above the (non-negative) threshold: only the touching ones are scored
                target, best_s = None, self.threshold
                for c in touching:
                    if seen[c]:
                        sc = self.score(keys, self.instances[c].keys)
                        if sc > best_s:
                            target, best_s = self.instances[c], sc
                if target is not None:
                    out.append(Fused(None, 0.0, target.id))
                    continue
            cid = names.setdefault(obs.class_name, len(names))
            best, best_s, best_merge = None, 0.0, None
            for c in touching:                   # map order, as _candidates
                if cls_of[c] != cid:
                    continue
                ikeys = self.instances[c].keys
                # the intersection by one merge, which also gives the union the instance would absorb
                merged = _merged(ikeys, keys)
                sc = self._score_from(merged[1], len(keys), len(ikeys))
                if sc > best_s:
                    best, best_s, best_merge = c, sc, merged
            if best is not None and best_s > self.threshold:
                inst = self.instances[best]
                merged, inter = best_merge
                # every voxel already in the instance (a view it has seen): the union is the instance
                union = inst.keys if inter == len(keys) else merged[_run_starts(merged)]
                self._absorb(inst, keys, obs.points, {obs.class_name: obs.score}, {obs.class_name: obs.coco_id},
                             [obs.score], [obs.kf], lo, hi, union=union)
                out.append(Fused(inst.id, best_s))
            else:
                best = m
                out.append(Fused(self._new_instance(obs, keys, lo, hi).id, 0.0))
                cls_of.append(cid)
                seen.append(False)
            inst = self.instances[best]
            box[best, :3] = inst.lo
            np.negative(inst.hi, out=box[best, 3:])
            seen[best] = True
        return out

    def _score_from(self, inter: int, na: int, nb: int) -> float:
        return _iou_from(inter, na, nb) if self.criterion == "iou" else _overlap_from(inter, na, nb)

    def _new_instance(self, obs: Observation, keys: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> Instance:
        inst = Instance(self._next_id, keys, [np.asarray(obs.points, np.float32)], {obs.class_name: obs.score},
                        {obs.class_name: obs.coco_id}, [obs.score], [obs.kf], lo, hi, self.voxel_size_m / 4)
        self._next_id += 1
        self.instances.append(inst)
        return inst

    def _absorb(self, inst: Instance, keys, points, class_scores, class_ids, scores, kfs,
                lo: np.ndarray | None = None, hi: np.ndarray | None = None,
                union: np.ndarray | None = None) -> None:
        # incremental unions by one merge of the two sorted key sets (no re-sort); ``union``: the result,
        # when known already
        inst.keys = sorted_union(inst.keys, keys)[0] if union is None else union
        inst.chunks.append(np.asarray(points, np.float32))
        if len(inst.chunks) > 32:  # bound memory: compact every so often (amortised)
            _ = inst.points
        for c, s in class_scores.items():
            inst.class_scores[c] = inst.class_scores.get(c, 0.0) + s
        for c, cid in class_ids.items():
            inst.class_ids.setdefault(c, cid)
        inst.scores.extend(scores)
        inst.keyframes.extend(kfs)
        if len(keys):
            if lo is None:                       # bounds of the absorbed keys (an instance: its own)
                ijk = unpack_keys(keys)
                lo, hi = ijk.min(0), ijk.max(0)
            inst.lo, inst.hi = np.minimum(inst.lo, lo), np.maximum(inst.hi, hi)

    def _should_merge(self, a: Instance, b: Instance) -> bool:
        if self.score(a.keys, b.keys) > self.threshold:
            return True
        # pieces of one object seen from different sides share no voxels but touch along a seam
        return self.contact_voxels > 0 and contact_count(a.keys, b.keys) >= self.contact_voxels

    def merge_oversplit(self) -> int:
        """Final pass: merge pairs of same-class instances whose overlap exceeds the threshold or that
        touch along at least ``contact_voxels`` voxels, repeatedly (largest first), until none is left.
        Returns the number of merges."""
        merges = 0
        changed = True
        while changed:
            changed = False
            order = sorted(self.instances, key=lambda i: -len(i.keys))
            for a in order:
                if a not in self.instances:
                    continue
                for b in self._candidates(a.lo - 1, a.hi + 1, a.class_name):
                    if b is a:
                        continue
                    if self._should_merge(a, b):
                        self._absorb(a, b.keys, b.points, b.class_scores, b.class_ids, b.scores, b.keyframes,
                                     b.lo, b.hi)
                        self.instances.remove(b)
                        merges += 1
                        changed = True
        return merges

    def prune(self, min_observations: int) -> int:
        """Drop instances seen in fewer than ``min_observations`` keyframes; returns how many."""
        before = len(self.instances)
        self.instances = [i for i in self.instances if i.observations >= min_observations]
        return before - len(self.instances)
