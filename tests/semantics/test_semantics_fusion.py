"""Voxel keys, voxel IoU / overlap by hand, and the merge/split decisions of the instance map."""

import numpy as np
import pytest

from gasmap.semantics.fusion import (Fused, InstanceMap, Observation, contact_count, dilate_keys, intersection_count,
                                     sorted_union,
                                     overlap_ratio, pack_keys, sorted_unique, unpack_keys, voxel_iou, voxel_keys,
                                     unique_first, voxelise)

V = 0.05


def block(i0, i1, j0, j1, k0, k1, per_voxel=3, seed=0):
    """Points filling voxels [i0, i1) × [j0, j1) × [k0, k1) of a 5 cm grid (a few per voxel)."""
    rng = np.random.default_rng(seed)
    ijk = np.array([[i, j, k] for i in range(i0, i1) for j in range(j0, j1) for k in range(k0, k1)], float)
    ijk = np.repeat(ijk, per_voxel, axis=0)
    return ((ijk + rng.uniform(0.05, 0.95, ijk.shape)) * V).astype(np.float32)


def test_pack_roundtrip_and_negative_coordinates():
    ijk = np.array([[0, 0, 0], [-1, 2, -3], [1000, -1000, 5], [-(1 << 20), (1 << 20) - 1, 0]])
    assert np.array_equal(unpack_keys(pack_keys(ijk)), ijk)
    # -1 cm lies in voxel -1, +1 cm in voxel 0
    keys = voxel_keys(np.array([[-0.01, 0.01, 0.0], [0.01, 0.01, 0.0]]), V)
    assert sorted(unpack_keys(keys)[:, 0].tolist()) == [-1, 0]
    with pytest.raises(ValueError):
        pack_keys(np.array([[1 << 20, 0, 0]]))


def test_voxel_iou_by_hand():
    # A: 2×2×1 voxels; B: the same block shifted by one voxel in x -> 2 shared, union 6
    a = voxel_keys(block(0, 2, 0, 2, 0, 1), V)
    b = voxel_keys(block(1, 3, 0, 2, 0, 1, seed=1), V)
    assert len(a) == 4 and len(b) == 4
    assert intersection_count(a, b) == 2
    assert voxel_iou(a, b) == pytest.approx(2 / 6)
    assert overlap_ratio(a, b) == pytest.approx(2 / 4)
    assert voxel_iou(a, a) == 1.0
    assert voxel_iou(a, np.zeros(0, np.int64)) == 0.0 and overlap_ratio(a, np.zeros(0, np.int64)) == 0.0


def test_partial_view_iou_vs_overlap():
    # a whole table top (10×10 voxels) and a partial view of one corner (3×3): IoU 0.09, overlap 1
    whole = voxel_keys(block(0, 10, 0, 10, 0, 1), V)
    part = voxel_keys(block(0, 3, 0, 3, 0, 1, seed=2), V)
    assert voxel_iou(whole, part) == pytest.approx(9 / 100)
    assert overlap_ratio(whole, part) == pytest.approx(1.0)


def test_merge_and_split_decisions():
    imap = InstanceMap(V, "iou", 0.3)
    i0, _ = imap.add(Observation(block(0, 2, 0, 2, 0, 1), "chair", 62, 0.9, 0))
    # IoU 1/3 > 0.3 -> merged
    i1, s = imap.add(Observation(block(1, 3, 0, 2, 0, 1, seed=1), "chair", 62, 0.8, 1))
    assert i1 == i0 and s == pytest.approx(1 / 3)
    assert len(imap.instances) == 1 and imap.instances[0].observations == 2
    assert len(imap.instances[0].keys) == 6
    # same voxels, other class -> a new instance
    i2, _ = imap.add(Observation(block(0, 2, 0, 2, 0, 1, seed=3), "sofa", 63, 0.9, 1))
    assert i2 != i0
    # far away chair -> new instance
    i3, _ = imap.add(Observation(block(40, 42, 0, 2, 0, 1), "chair", 62, 0.9, 2))
    assert i3 not in (i0, i2)
    # IoU 2/10 (4 vs 8 voxels, 2 shared) < 0.3 -> split under "iou", merged under "overlap" (2/4 > 0.3)
    a, b = block(0, 2, 0, 2, 0, 1), block(1, 5, 0, 2, 0, 1, seed=4)
    m_iou, m_ov = InstanceMap(V, "iou", 0.3), InstanceMap(V, "overlap", 0.3)
    for m in (m_iou, m_ov):
        m.add(Observation(a, "chair", 62, 0.9, 0))
        m.add(Observation(b, "chair", 62, 0.9, 1))
    assert len(m_iou.instances) == 2 and len(m_ov.instances) == 1


def test_class_vote_is_score_weighted():
    imap = InstanceMap(V, "overlap", 0.5)
    pts = block(0, 3, 0, 3, 0, 3)
    imap.add(Observation(pts, "chair", 62, 0.55, 0))
    imap.add(Observation(pts, "chair", 62, 0.55, 1))
    inst = imap.instances[0]
    assert inst.class_name == "chair"
    # a different class never merges online (class must match) ...
    imap.add(Observation(pts, "sofa", 63, 0.99, 2))
    assert len(imap.instances) == 2
    # ... but the vote inside one instance is weighted by score
    imap._absorb(inst, inst.keys, pts, {"sofa": 1.5}, {"sofa": 63}, [0.99], [3])
    assert inst.class_name == "sofa" and inst.coco_id == 63


def test_final_pass_merges_oversplit_and_contact():
    # two faces of one box seen from different sides share only the seam
    face_x = block(0, 1, 0, 10, 0, 10)        # the x = 0 face
    face_y = block(1, 10, 0, 1, 0, 10, seed=1)  # the y = 0 face, touching it along the edge
    assert intersection_count(voxel_keys(face_x, V), voxel_keys(face_y, V)) == 0
    assert contact_count(voxel_keys(face_x, V), voxel_keys(face_y, V)) == 10
    imap = InstanceMap(V, "overlap", 0.5, contact_voxels=8)
    imap.add(Observation(face_x, "sofa", 63, 0.9, 0))
    imap.add(Observation(face_y, "sofa", 63, 0.9, 1))
    other = block(30, 35, 0, 5, 0, 5)           # a separate sofa 1 m away
    imap.add(Observation(other, "sofa", 63, 0.9, 2))
    assert len(imap.instances) == 3
    assert imap.merge_oversplit() == 1
    assert len(imap.instances) == 2
    assert sorted(i.observations for i in imap.instances) == [1, 2]
    assert imap.prune(2) == 1 and len(imap.instances) == 1


def test_dilate_keys_counts():
    k = voxel_keys(block(0, 1, 0, 1, 0, 1), V)
    assert len(dilate_keys(k)) == 27


def test_observation_without_points_is_rejected():
    with pytest.raises(ValueError):
        InstanceMap().add(Observation(np.zeros((0, 3)), "chair", 62, 0.9))
    with pytest.raises(ValueError):
        InstanceMap(criterion="dice")


def test_best_match_leaves_the_map_unchanged():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 0.5, (2000, 3)).astype(np.float32)
    imap = InstanceMap(0.05, "overlap", 0.5)
    iid, _ = imap.add(Observation(pts, "chair", 62, 0.9))
    keys_before = imap.instances[0].keys.copy()
    inst, s = imap.best_match(Observation(pts[:1000] + 0.01, "chair", 62, 0.9))
    assert inst is imap.instances[0] and inst.id == iid and s > 0.5
    np.testing.assert_array_equal(imap.instances[0].keys, keys_before)
    assert imap.best_match(Observation(pts, "sofa", 63, 0.9)) == (None, 0.0)      # other class
    assert imap.best_match(Observation(pts + 5.0, "chair", 62, 0.9))[0] is None   # elsewhere


def test_overlapping_looks_at_the_given_instances_of_any_class():
    rng = np.random.default_rng(2)
    table = rng.uniform([0, 0, 0.7], [1.2, 0.8, 0.75], (3000, 3)).astype(np.float32)
    imap = InstanceMap(0.05, "overlap", 0.5)
    tid, _ = imap.add(Observation(table, "dining table", 67, 0.9))
    cid, _ = imap.add(Observation(table + [3.0, 0, 0], "chair", 62, 0.9))
    piece = Observation(table[table[:, 0] < 0.4], "chair", 62, 0.9)   # a chair box filled with table
    assert imap.overlapping(piece, {tid, cid}).id == tid
    assert imap.overlapping(piece, {cid}) is None
    assert imap.overlapping(piece, set()) is None


def test_voxelise_matches_numpy_unique_and_bounds():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2.0, 3.0, (5000, 3)).astype(np.float32)
    keys, lo, hi = voxelise(pts, 0.05)
    ijk = np.floor(pts.astype(np.float64) / 0.05).astype(np.int64)
    np.testing.assert_array_equal(keys, np.unique(pack_keys(ijk)))
    np.testing.assert_array_equal(lo, ijk.min(0))
    np.testing.assert_array_equal(hi, ijk.max(0))
    np.testing.assert_array_equal(sorted_unique(np.array([5, 1, 5, 3, 1], np.int64)), [1, 3, 5])
    assert len(voxelise(np.zeros((0, 3)), 0.05)[0]) == 0
    obs = Observation(pts, "chair", 62, 0.9)
    assert obs.voxels(0.05)[0] is obs.voxels(0.05)[0]          # computed once per voxel size
    assert len(obs.voxels(0.1)[0]) < len(keys)


def test_unique_first_matches_numpy_unique():
    rng = np.random.default_rng(4)
    ijk = rng.integers(-30, 30, (5000, 3))
    keys, first = np.unique(pack_keys(ijk), return_index=True)
    k2, f2 = unique_first(ijk)
    np.testing.assert_array_equal(k2, keys)
    np.testing.assert_array_equal(f2, first)
    # too wide for the packed (key, index) sort: numpy's path, same result
    wide = np.array([[-(1 << 20), -(1 << 20), -(1 << 20)], [(1 << 20) - 1] * 3, [0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(unique_first(wide)[1], np.unique(pack_keys(wide), return_index=True)[1])
    assert len(unique_first(np.zeros((0, 3), np.int64))[0]) == 0


def _frames(seed, n_frames=12, spread=1.0):
    """Frames of noisy partial views of overlapping objects of three classes (some observations of one
    frame land on the same instance), as (points, class, coco id, score) lists."""
    rng = np.random.default_rng(seed)
    objs = [(rng.uniform(-spread, spread, 3), rng.uniform(0.2, 0.6), c) for c in
            ("chair", "chair", "chair", "sofa", "sofa", "dining table", "chair", "sofa")]
    frames = []
    for _ in range(n_frames):
        obs = []
        for centre, size, cls in objs:
            if rng.random() < 0.25:
                continue
            p = rng.uniform(-size, size, (int(rng.integers(100, 1500)), 3))
            p = p[p[:, int(rng.integers(0, 3))] > rng.uniform(-size, 0)]           # a partial view
            obs.append(((p + centre + rng.normal(0, 0.01, p.shape)).astype(np.float32), cls,
                        {"chair": 62, "sofa": 63, "dining table": 67}[cls], float(rng.uniform(0.5, 1.0))))
        frames.append(sorted(obs, key=lambda t: -len(t[0])))
    return frames


def _state(imap):
    return [(i.id, i.keys.tolist(), i.points.tolist(), i.class_scores, i.class_ids, i.scores, i.keyframes,
             i.lo.tolist(), i.hi.tolist()) for i in imap.instances]


@pytest.mark.parametrize("criterion,threshold", [("overlap", 0.5), ("iou", 0.3), ("overlap", 0.1)])
@pytest.mark.parametrize("exclusive", [False, True])
def test_add_frame_equals_observations_one_by_one(criterion, threshold, exclusive):
    for seed in range(4):
        ref, bat = InstanceMap(V, criterion, threshold), InstanceMap(V, criterion, threshold)
        n_skipped = 0
        for kf, frame in enumerate(_frames(seed)):
            # the reference: add() in turn, skipping (exclusive) what overlapping() puts on an instance
            # this frame already fused into -- the semantics stage's rule
            expected, seen = [], set()
            for pts, cls, cid, sc in frame:
                obs = Observation(pts, cls, cid, sc, kf)
                target = ref.overlapping(obs, seen) if exclusive and seen else None
                if target is not None:
                    expected.append(Fused(None, 0.0, target.id))
                    continue
                iid, s = ref.add(obs)
                seen.add(iid)
                expected.append(Fused(iid, s))
            got = bat.add_frame([Observation(p, c, i, s, kf) for p, c, i, s in frame], exclusive=exclusive)
            assert got == expected
            n_skipped += sum(r.instance_id is None for r in got)
        assert _state(bat) == _state(ref)
        assert bat.merge_oversplit() == ref.merge_oversplit() and _state(bat) == _state(ref)
        if exclusive and criterion == "overlap" and threshold == 0.1:
            assert n_skipped > 0                 # the duplicate rule was exercised
    assert len(ref.instances) > 3


def test_add_frame_across_the_key_range_and_edge_cases():
    # observations at both ends of the key range on every axis, and one landing on the first again
    far = (1 << 20) * V * 0.999
    a = block(0, 2, 0, 2, 0, 2) - far
    b = block(0, 2, 0, 2, 0, 2, seed=1) + far
    imap, ref = InstanceMap(V, "overlap", 0.5), InstanceMap(V, "overlap", 0.5)
    got = imap.add_frame([Observation(a, "chair", 62, 0.9), Observation(b, "chair", 62, 0.9),
                          Observation(a + 0.01, "chair", 62, 0.9)], exclusive=True)
    assert got == [Fused(0, 0.0), Fused(1, 0.0), Fused(None, 0.0, 0)]
    ref.add(Observation(a, "chair", 62, 0.9))
    ref.add(Observation(b, "chair", 62, 0.9))
    assert _state(imap) == _state(ref)
    assert imap.add_frame([]) == []
    with pytest.raises(ValueError):
        imap.add_frame([Observation(np.zeros((0, 3)), "chair", 62, 0.9)])


def test_intersection_and_union_by_merge_and_by_search():
    rng = np.random.default_rng(3)
    for na, nb in [(1, 1), (5, 3000), (800, 1000), (2000, 50), (0, 10), (300, 300)]:
        a = np.unique(rng.integers(-5000, 5000, na)).astype(np.int64)
        b = np.unique(rng.integers(-5000, 5000, nb)).astype(np.int64)
        expected = len(np.intersect1d(a, b))
        assert intersection_count(a, b) == intersection_count(b, a) == expected   # both paths
        union, inter = sorted_union(a, b)
        np.testing.assert_array_equal(union, np.union1d(a, b))
        assert inter == expected
    union, inter = sorted_union(np.array([1, 4]), np.array([2, 4, 9]))
    assert union.tolist() == [1, 2, 4, 9] and inter == 1
