"""Loop closure: pose-graph optimisation with injected drift, candidates, geometric verification."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import invert, make_T, rotation_angle_deg
from gasmap.geometry.config import GeometryConfig
from gasmap.geometry.loop import LoopEdge, build_pose_graph, candidates_of, optimise, verify_pair
from gasmap.io import Keyframe


def _circle(n=40, radius=2.0):
    """Cameras on a circle, looking outwards, world z up."""
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        R = Rotation.from_euler("z", a).as_matrix() @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]).T
        poses.append(make_T(R, [radius * np.cos(a), radius * np.sin(a), 0.0]))
    return np.stack(poses)


def _ate(est, gt):
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, 1))))


def test_pose_graph_removes_injected_drift():
    from gasmap.eval.trajectory import trajectory_metrics
    gt = _circle()
    n = len(gt)
    rng = np.random.default_rng(0)

    def error(i):   # odometry noise (0.2 deg, 5 mm per step) and one bad edge (3 deg, 6 cm) in the middle
        rv, t = rng.normal(scale=np.radians(0.2), size=3), rng.normal(scale=0.005, size=3)
        if i == 20:
            rv, t = np.radians([0, 3.0, 0]), np.array([0.05, 0, 0.03])
        return make_T(Rotation.from_rotvec(rv).as_matrix(), t)

    # odometry measurements cam_target_from_cam_source with the injected drift
    edges = [{"source": i, "target": i + 1, "target_from_source": error(i) @ (invert(gt[i + 1]) @ gt[i]),
              "information": np.eye(6) * 1e3} for i in range(n - 1)]
    est = [gt[0]]                                       # dead reckoning accumulates the drift
    for e in edges:
        est.append(est[-1] @ invert(e["target_from_source"]))
    est = np.stack(est)
    before = trajectory_metrics(est, gt)["ate_rmse_m"]
    assert before > 0.02
    loops = [LoopEdge(j, k, invert(gt[k]) @ gt[j], np.eye(6) * 1e4, 100, 0.9, 0.9)
             for j, k in [(0, n - 1), (1, n - 1), (0, n - 2), (10, 30)]]
    # a wrong loop edge must be pruned by the line process, not bend the map
    loops.append(LoopEdge(5, 25, make_T(np.eye(3), [1.5, 0, 0]), np.eye(6) * 1e4, 100, 0.9, 0.9))
    refined, kept = optimise(build_pose_graph(est, edges, loops), GeometryConfig())
    after = trajectory_metrics(refined, gt)["ate_rmse_m"]
    assert after < 0.65 * before, (before, after)   # 3.5 cm -> 2.1 cm: the bad edge is corrected, the noise is not
    assert kept == 4                                   # the wrong loop is pruned, the right ones kept
    assert np.allclose(refined[0], est[0], atol=1e-9)  # reference node fixed
    # exact odometry from a drifted start: the optimum is the truth
    exact = [dict(e, target_from_source=invert(gt[e["target"]]) @ gt[e["source"]]) for e in edges]
    refined2, _ = optimise(build_pose_graph(est, exact, loops[:4]), GeometryConfig())
    assert np.abs(refined2[:, :3, 3] - gt[:, :3, 3]).max() < 1e-4


def test_candidates_by_appearance_and_proximity():
    conf = GeometryConfig(loop=dataclasses.replace(GeometryConfig().loop, min_gap=5, radius_m=0.5,
                                                   min_similarity=0.9, max_candidates=2))
    n = 12
    centres = np.zeros((n, 3))
    centres[:, 0] = np.arange(n) * 1.0           # a straight line, 1 m apart: nothing is close...
    centres[11] = centres[0] + [0.1, 0, 0]       # ...except keyframe 11, back at the start
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(n, 16))
    desc[9] = desc[2] + 0.01 * rng.normal(size=16)   # 9 looks like 2
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    segs = np.zeros(n, int)
    pairs = {(j, k_) for k in range(n) for j, k_, _ in candidates_of(k, centres, desc, segs, conf)}
    assert (2, 9) in pairs                        # appearance
    assert (0, 11) in pairs                       # proximity
    assert all(k - j >= 5 for j, k in pairs)


def _look_at(centre, target):
    """world_from_cam of an OpenCV camera at ``centre`` looking at ``target`` (y down)."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z) if abs(z[1]) < 0.99 else np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = centre
    return T


def test_view_overlap_frustum():
    from gasmap.geometry.loop import view_overlap, view_points
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    depth = np.full((240, 320), 2.0, np.float32)            # a wall 2 m in front of camera 0
    pts = view_points(depth, K, step_px=16).astype(np.float64)
    assert len(pts) == 20 * 15
    cams = np.stack([np.eye(4), invert(_look_at(np.zeros(3), [0, 0, -1.0])),     # same view / turned round
                     invert(_look_at(np.array([0.0, 0, 0.5]), [1.5, 0, 2.0]))])     # turned 45 deg right
    o = view_overlap(pts, cams, np.tile(K, (3, 1, 1)), np.tile([320, 240], (3, 1)))
    assert o[0] == 1.0 and o[1] == 0.0
    assert 0.1 < o[2] < 0.5                       # the right part of the wall


def test_candidates_need_view_overlap_within_a_segment():
    conf = GeometryConfig(loop=dataclasses.replace(GeometryConfig().loop, min_gap=5, radius_m=2.0,
                                                   min_similarity=0.9, max_candidates=5, min_view_overlap=0.25))
    n = 12
    centres = np.zeros((n, 3))                    # all close
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(n, 16))
    desc[3] = desc[11] + 0.01 * rng.normal(size=16)   # 3 looks like 11
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    overlap = np.zeros(n)
    overlap[[1, 4]] = [0.6, 0.3]                  # only 1 and 4 see what 11 sees
    segs = np.zeros(n, int)
    got = {j for j, _, _ in candidates_of(11, centres, desc, segs, conf, overlap=lambda js: overlap[js])}
    assert got == {1, 4}                          # 3 looks alike but is out of view
    segs[:6] = 1                                  # 0-5 in an earlier segment: their poses say nothing
    got = {j for j, _, _ in candidates_of(11, centres, desc, segs, conf, overlap=lambda js: overlap[js])}
    assert got == {3}                             # appearance across segments; proximity needs a segment
    conf0 = GeometryConfig(loop=dataclasses.replace(conf.loop, min_view_overlap=0.0))
    segs[:] = 0
    assert len(candidates_of(11, centres, desc, segs, conf0, overlap=lambda js: overlap[js])) == 5


@pytest.fixture(scope="module")
def sun3d_kfs(sun3d_fragment):
    from gasmap.datasets import open_sequence
    seq = open_sequence(sun3d_fragment)
    out = []
    for i in (0, 12, 40):
        f = seq[i]
        out.append(Keyframe(kf=i, frame_index=i, frame_id=f.frame_id, timestamp=f.timestamp, color=f.color,
                            depth_m=f.depth_m, conf=np.ones_like(f.depth_m), K=seq.intrinsics.K,
                            cam_from_world=invert(f.world_from_cam)))
    return out


def test_verify_pair_on_real_frames(sun3d_kfs):
    a, b, c = sun3d_kfs
    conf = GeometryConfig()
    edge, reason = verify_pair(a, b, conf)
    assert edge is not None, reason
    gt = b.cam_from_world @ invert(a.cam_from_world)      # cam_b_from_cam_a
    err = invert(gt) @ edge.target_from_source
    assert np.linalg.norm(err[:3, 3]) < 0.03 and rotation_angle_deg(err[:3, :3]) < 1.5
    assert edge.inliers >= conf.loop.min_inliers
    # a frame against its own mirror image: no consistent rigid motion exists
    mirrored = dataclasses.replace(c, color=c.color[:, ::-1].copy(), depth_m=c.depth_m[:, ::-1].copy())
    edge2, reason2 = verify_pair(a, mirrored, conf)
    assert edge2 is None and reason2


def test_anchored_optimisation_close_to_full_graph():
    from gasmap.geometry.loop import optimise_anchored
    gt = _circle(30)
    n = len(gt)
    drift = make_T(Rotation.from_euler("y", 0.5, degrees=True).as_matrix(), [0.01, 0, 0])
    # front-end edges (drifted) and the dead-reckoned poses they give, as the engine produces them
    edges = [{"source": i, "target": i + 1, "target_from_source": drift @ (invert(gt[i + 1]) @ gt[i]),
              "information": np.eye(6) * 1e3} for i in range(n - 1)]
    est = [gt[0]]
    for e in edges:
        est.append(est[-1] @ invert(e["target_from_source"]))
    est = np.stack(est)
    loops = [LoopEdge(0, n - 1, invert(gt[n - 1]) @ gt[0], np.eye(6) * 1e4, 100, 0.9, 0.9),
             LoopEdge(5, 20, invert(gt[20]) @ gt[5], np.eye(6) * 1e4, 100, 0.9, 0.9)]
    full, kept_full = optimise_anchored(est, edges, loops, None, GeometryConfig())
    conf = GeometryConfig(loop=dataclasses.replace(GeometryConfig().loop, max_graph_nodes=10))
    anch, kept = optimise_anchored(est, edges, loops, None, conf)    # every 3rd keyframe is an anchor
    assert kept == kept_full == 2
    from gasmap.eval.trajectory import trajectory_metrics

    def err(P):
        return trajectory_metrics(P, gt)["ate_rmse_m"]
    assert err(full) < err(est) and err(anch) < err(est)
    assert err(anch) < 2.0 * err(full)   # here: 5.4 cm dead reckoning, 1.6 cm full, 2.8 cm anchored
    assert np.allclose(anch[0], est[0])


@pytest.fixture(scope="module")
def synth_store(tmp_path_factory):
    """A keyframe store of a small synthetic scene (GT poses and depth), as the engine writes it."""
    from gasmap.datasets import open_sequence
    from gasmap.geometry.engine import write_scratch_keyframe
    from gasmap.geometry.loop import global_descriptor
    from gasmap.synth import generate as gen
    from gasmap.synth.config import SynthConfig
    root = tmp_path_factory.mktemp("loopstore")
    gen.generate(root / "scene", SynthConfig(seed=4, rooms=1, num_objects=6, frames=60, width=320, height=240,
                                             texture_size=256))
    seq = open_sequence(root / "scene")
    recs = []
    for kf, info in enumerate(seq.infos[::3]):
        f = seq.load(info)
        k = Keyframe(kf=kf, frame_index=info.index, frame_id=f.frame_id, timestamp=f.timestamp, color=f.color,
                     depth_m=f.depth_m, conf=np.ones_like(f.depth_m), K=seq.intrinsics.K,
                     cam_from_world=invert(info.world_from_cam))
        recs.append((write_scratch_keyframe(root / "kfs", k), info.world_from_cam, global_descriptor(f.color)))
    return recs


def test_background_loop_worker_matches_in_process_search(synth_store):
    """The worker process (fed keyframe by keyframe, as during the front end) finds exactly the loops and
    edge information matrices of the in-process search; a sequence shorter than its start never spawns it."""
    from gasmap.geometry.loop import LoopSearch, LoopWorker
    conf = GeometryConfig(loop=dataclasses.replace(GeometryConfig().loop, min_gap=4, max_candidates=2,
                                                   skip_after_loop=2))
    feed = []
    for k, (path, T, desc) in enumerate(synth_store):
        edges = [{"source": s, "target": k, "target_from_source": invert(T) @ synth_store[s][1]}
                 for s in range(max(k - 2, 0), k)]
        feed.append((path, T, 0, desc, edges))
    ref = LoopSearch(conf)
    worker = LoopWorker(conf)
    for msg in feed:
        ref.add(*msg)
        worker.add(*msg)
    assert worker._proc is not None
    loops_ref, info_ref, infos_ref = ref.result()
    loops, info, infos = worker.result()
    assert len(loops_ref) >= 1 and info_ref["loop_candidates"] > len(loops_ref)
    assert [(e.source, e.target) for e in loops] == [(e.source, e.target) for e in loops_ref]
    # the worker runs Open3D on one thread: its OpenMP reductions sum in another order, so the dense
    # refinement agrees to float precision of the solver (well under a millimetre), not bit for bit
    for a, b in zip(loops, loops_ref):
        assert np.abs(a.target_from_source - b.target_from_source).max() < 1e-3
        assert a.inliers == b.inliers
    assert info.pop("worker_cpu_s") > 0                 # it ran in the worker process
    assert info == info_ref
    assert set(infos) == {(e["source"], e["target"]) for m in feed for e in m[4]}   # eager: every edge
    for key, M in infos_ref.items():
        assert np.allclose(infos[key], M, rtol=1e-3, atol=1e-3 * np.abs(M).max())
    # verified loops are true loops: the relative pose agrees with the GT one
    for e in loops:
        gt = invert(synth_store[e.target][1]) @ synth_store[e.source][1]
        err = invert(gt) @ e.target_from_source
        assert np.linalg.norm(err[:3, 3]) < 0.03 and rotation_angle_deg(err[:3, :3]) < 1.5
    short = LoopWorker(conf)
    short.add(*feed[0])
    assert short._proc is None
    assert short.result()[0] == []


def test_rigid_ransac_recovers_motion_among_outliers():
    from gasmap.geometry.loop import rigid_ransac
    rng = np.random.default_rng(3)
    src = rng.uniform(-2, 2, size=(300, 3)) + [0, 0, 3]
    T = make_T(Rotation.from_euler("xyz", [5, -20, 8], degrees=True).as_matrix(), [0.3, -0.1, 0.25])
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.005, size=src.shape)
    out = rng.random(300) < 0.6                       # 60 % wrong matches
    dst[out] = rng.uniform(-2, 2, size=(out.sum(), 3)) + [0, 0, 3]
    est, inl = rigid_ransac(src, dst, 0.03, seed=0)
    err = invert(T) @ est
    assert np.linalg.norm(err[:3, 3]) < 0.005 and rotation_angle_deg(err[:3, :3]) < 0.2
    assert (inl == ~out).mean() > 0.97
    again, inl2 = rigid_ransac(src, dst, 0.03, seed=0)
    assert np.array_equal(again, est) and np.array_equal(inl, inl2)   # deterministic
    none, inl3 = rigid_ransac(src[:2], dst[:2], 0.03)
    assert np.array_equal(none, np.eye(4)) and not inl3.any()


def test_loop_worker_that_cannot_start_falls_back_to_the_in_process_search(synth_store, monkeypatch, caplog):
    import sys

    from gasmap.geometry.loop import LoopSearch, LoopWorker
    conf = GeometryConfig(loop=dataclasses.replace(GeometryConfig().loop, min_gap=4, max_candidates=1))
    monkeypatch.setattr(sys, "executable", "/nonexistent/python")
    worker, ref = LoopWorker(conf), LoopSearch(conf)
    for k, (path, T, desc) in enumerate(synth_store[:12]):
        worker.add(path, T, 0, desc)
        ref.add(path, T, 0, desc)
    assert worker._proc is None and "could not start" in caplog.text
    loops, info, _ = worker.result()
    assert [(e.source, e.target) for e in loops] == [(e.source, e.target) for e in ref.result()[0]]
    assert info["loop_candidates"] == ref.info["loop_candidates"] > 0
