"""Render and compare on the real Berlin sample: the Dr.Jit scorer against the numpy reference of every
score mode, the unknown mask, multi-query batching, per-view roll / field of view / distortion, and the
closed-form ground plane against the full mesh."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers.bundles import berlin_bundle, city_scene

from citygeo.bundle import read_bundle
from render.camera import Camera, CameraPoses, rotations
from render.score import lean_edges, score_numpy, score_silhouette_numpy, silhouette_boundaries

SIZE = (40, 30)


@pytest.fixture(scope="module")
def aoi(tmp_path_factory):
    return berlin_bundle(tmp_path_factory)


@pytest.fixture(scope="module")
def scene(aoi):
    return city_scene(aoi)


@pytest.fixture(scope="module")
def scorer(scene):
    from render.compare import HypothesisScorer

    return HypothesisScorer(scene, Camera(*SIZE, 60.0))


def street_poses(aoi, n: int, seed: int) -> np.ndarray:
    from citygeo.queries import free_space_poses

    return free_space_poses(read_bundle(aoi), n, seed=seed)[["x", "y", "yaw_deg", "pitch_deg", "z"]].to_numpy()


def around(truth: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hyp = truth + rng.normal(0, 1, (n, truth.shape[-1])) * np.r_[2.0, 2.0, 6.0, 2.0, 0.0][:truth.shape[-1]]
    hyp[0] = truth
    return hyp


def occluders(shape: tuple[int, int], seed: int) -> np.ndarray:
    """Two random rectangles of unknown pixels (a tree, a car)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    m = np.zeros(shape, bool)
    for _ in range(2):
        y0, x0 = rng.integers(0, h - 8), rng.integers(0, w - 10)
        m[y0:y0 + rng.integers(4, 8), x0:x0 + rng.integers(5, 10)] = True
    return m


def reference(sc, ids: np.ndarray, q, mode: str):
    """The numpy score of hypothesis ids against a prepared query (its compared images)."""
    faces = sc.scene.face_of_id[ids]
    known = None if q.unknown is None else ~q.unknown
    if mode == "lean":
        return score_numpy(lean_edges(ids, known), faces, q.edges, q.faces, q.exact, q.unknown)
    sb, gb = silhouette_boundaries(faces, ids == sc.scene.sky_id, known)
    return score_silhouette_numpy(sb, gb, faces, *q.boundaries, q.faces, q.exact, q.unknown)


@pytest.mark.parametrize("mode", ["lean", "silhouette"])
def test_scorer_equals_the_numpy_reference(aoi, scorer, mode):
    b = read_bundle(aoi)
    truth = street_poses(aoi, 1, seed=3)
    qe, qf, qs = scorer.render_sky(CameraPoses.from_array(truth, b.origin))
    hyp = around(truth[0], 64, seed=0)
    views = CameraPoses.from_array(hyp, b.origin)
    ids = scorer.trace_ids(views)
    unknown = occluders(qf[0].shape, seed=1)
    for exact in (False, True):
        for unk in (None, unknown):
            q = scorer.prepare(qe[0], qf[0], exact, unknown=unk, sky=qs[0], mode=mode)
            got, ref = scorer.score(q, views), reference(scorer, ids, q, mode)
            assert np.allclose(got.score, ref.score, atol=1e-6) and np.allclose(got.edge_f, ref.edge_f, atol=1e-6)
            assert np.allclose(got.faces_iou, ref.faces_iou, atol=1e-6)
            if mode == "silhouette":
                assert np.allclose(got.sky_f, ref.sky_f, atol=1e-6) and np.allclose(got.ground_f, ref.ground_f)
                assert q.n_q[0] > 0 and q.n_q[1] > 0  # the street view shows both boundaries
            else:
                assert got.sky_f is None
            assert got.score[0] == pytest.approx(1.0) and (got.score[1:] < 1.0).all()
    # the unknown pixels are really left out: what they hold does not change the score
    q1 = scorer.prepare(qe[0], qf[0], unknown=unknown, sky=qs[0], mode=mode)
    scrambled_f = np.where(unknown, 1 - qf[0], qf[0])
    scrambled_e = np.where(unknown, 1, qe[0])
    scrambled_s = np.where(unknown, 0, qs[0]) & (scrambled_f == 0)
    q2 = scorer.prepare(scrambled_e, scrambled_f, unknown=unknown, sky=scrambled_s, mode=mode)
    assert np.array_equal(scorer.score(q1, views).score, scorer.score(q2, views).score)
    assert not np.array_equal(scorer.score(q2, views).score,
                              scorer.score(scorer.prepare(scrambled_e, scrambled_f, sky=scrambled_s, mode=mode),
                                           views).score)


def test_default_score_is_unchanged_by_an_empty_mask(aoi, scorer):
    b = read_bundle(aoi)
    truth = street_poses(aoi, 1, seed=5)
    qe, qf = scorer.render(CameraPoses.from_array(truth, b.origin))
    views = CameraPoses.from_array(around(truth[0], 16, seed=2), b.origin)
    plain = scorer.score(scorer.prepare(qe[0], qf[0]), views)
    empty = scorer.score(scorer.prepare(qe[0], qf[0], unknown=np.zeros_like(qf[0])), views)
    old = score_numpy(*scorer.render(views), qe[0], qf[0])  # the score as docs/definitions.md defines it
    assert np.array_equal(plain.score, empty.score) and np.allclose(plain.score, old.score, atol=1e-6)


def test_queries_batched_in_shared_launches_score_as_alone(aoi, scene):
    import drjit as dr

    from render.compare import HypothesisScorer

    b = read_bundle(aoi)
    sc = HypothesisScorer(scene, Camera(*SIZE, 60.0))
    sc.max_views = 24  # several launches, each holding hypotheses of several queries
    truths = street_poses(aoi, 3, seed=7)
    items = []
    for i, t in enumerate(truths):
        qe, qf, qs = sc.render_sky(CameraPoses.from_array(t[None], b.origin))
        q = sc.prepare(qe[0], qf[0], unknown=occluders(qf[0].shape, i) if i == 1 else None)
        items.append((q, CameraPoses.from_array(around(t, [20, 9, 31][i], seed=i), b.origin)))
    qs_sil = sc.prepare(None, qf[0], sky=qs[0], mode="silhouette")
    items.append((qs_sil, items[2][1]))
    for _ in range(2):  # compile (and settle the kernel cache)
        sc.score_many(items)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    launches = sc.launches
    batched = sc.score_many(items)
    hist = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert sc.launches - launches == 3 + 2  # 60 lean views in 3 launches of <= 24, 31 silhouette in 2
    compiled = [h for h in hist if h.get("type") == dr.KernelType.JIT and not h.get("cache_hit")]
    assert not compiled, f"{len(compiled)} kernels compiled again for another batch"
    alone = [HypothesisScorer(scene, Camera(*SIZE, 60.0)).score(q, v) for q, v in items]
    for got, ref, (_, v) in zip(batched, alone, items, strict=True):
        assert len(got.score) == len(v) and np.array_equal(got.score, ref.score)
        assert got.score[0] == pytest.approx(1.0)
    assert batched[3].sky_f is not None and batched[0].sky_f is None


def test_a_new_query_compiles_no_kernel(aoi, scorer):
    import drjit as dr

    b = read_bundle(aoi)
    truths = street_poses(aoi, 3, seed=11)
    views = CameraPoses.from_array(around(truths[0], 8, seed=1), b.origin)
    qe, qf = scorer.render(CameraPoses.from_array(truths, b.origin))
    for _ in range(2):
        scorer.score(scorer.prepare(qe[0], qf[0]), views)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    for i in (1, 2):  # other queries: other edge counts
        scorer.score(scorer.prepare(qe[i], qf[i]), views)
    hist = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(set(int(qe[i].sum()) for i in range(3))) > 1
    assert not [h for h in hist if h.get("type") == dr.KernelType.JIT and not h.get("cache_hit")]


def test_flat_ground_plane_in_closed_form_equals_the_full_mesh(aoi, scene):
    from render.scene import CityScene, WavefrontTracer

    assert scene.ground_plane is not None and scene.ground_plane[0] == 0.0
    full = CityScene(scene.mesh)
    full.ground_plane = None  # trace the two ground triangles like any others
    b = read_bundle(aoi)
    hyp = around(street_poses(aoi, 1, seed=2)[0], 48, seed=4)
    hyp[:8, 3] = -40.0  # some views look down at the ground
    views = CameraPoses.from_array(hyp, b.origin)
    cam = Camera(80, 60, 60.0)
    code_a, depth_a = (a.numpy() for a in WavefrontTracer(scene, cam).trace(views))
    code_b, depth_b = (a.numpy() for a in WavefrontTracer(full, cam).trace(views))
    ground = 2 * scene.mesh.ground_facet
    assert (code_b == ground).mean() > 0.2
    assert (code_a != code_b).sum() <= 1e-5 * code_a.size
    assert np.abs(depth_a.astype(np.int64) - depth_b).max() <= 1


def test_per_view_intrinsics_trace_the_camera_rays(aoi, scene):
    """A view given a field of view or k1 of its own traces the rays a camera with those values traces
    (directions in the kernel against :meth:`Camera.local_directions` in numpy)."""
    from render.scene import WavefrontTracer

    b = read_bundle(aoi)
    hyp = around(street_poses(aoi, 1, seed=6)[0], 12, seed=5)
    plain = CameraPoses.from_array(hyp, b.origin)
    for fov, k1 in ((60.0, 0.0), (72.5, 0.0), (55.0, -0.08), (66.0, 0.1)):
        cam = Camera(*SIZE, fov, k1)
        ref = WavefrontTracer(scene, cam).trace_code(plain).numpy()
        mine = dataclasses.replace(plain, fov_deg=np.full(len(plain), fov), k1=np.full(len(plain), k1))
        got = WavefrontTracer(scene, Camera(*SIZE, 60.0)).trace_code(mine).numpy()
        assert (got == ref).mean() > 0.9999, (fov, k1)
    # mixed fields of view in one launch
    fovs = np.linspace(50, 75, len(plain))
    mixed = WavefrontTracer(scene, Camera(*SIZE, 60.0)).trace_code(dataclasses.replace(plain, fov_deg=fovs))
    mixed = mixed.numpy().reshape(len(plain), -1)
    for i in (0, 5, 11):
        one = WavefrontTracer(scene, Camera(*SIZE, float(fovs[i]))).trace_code(plain.take([i])).numpy()
        assert (mixed[i] == one).mean() > 0.999


def test_lens_model_round_trips_and_refuses_a_fold():
    cam = Camera(64, 48, 70.0, k1=-0.1)
    d = cam.local_directions()
    x, y = -d[:, 1] / d[:, 0], -d[:, 2] / d[:, 0]  # pinhole coordinates of each pixel's ray
    r2 = x * x + y * y
    uu, vv = cam.pixel_offsets()
    assert np.allclose(x * (1 + cam.k1 * r2) * cam.focal_px, uu, atol=1e-9)  # distorted back onto the pixel
    assert np.allclose(y * (1 + cam.k1 * r2) * cam.focal_px, vv, atol=1e-9)
    assert np.array_equal(Camera(64, 48, 70.0).local_directions(), Camera(64, 48, 70.0, 0.0).local_directions())
    with pytest.raises(ValueError, match="folds the image corners"):
        Camera(64, 48, 110.0, k1=-0.3)
    views = CameraPoses(np.zeros((2, 3)), rotations([0, 0], [0, 0]), fov_deg=[60, 100], k1=[-0.3, -0.3])
    with pytest.raises(ValueError, match="folds"):
        views.check_lens(Camera(64, 48))


def test_roll_convention_and_pose_arrays():
    r = rotations([0.0], [0.0], [90.0])[0]
    assert np.allclose(r[:, 0], [1, 0, 0]) and np.allclose(r[:, 2], [0, -1, 0])  # up tilts to the right (-y)
    assert np.array_equal(rotations([10.0, 20.0], [3.0, 4.0], [0.0, 0.0]), rotations([10.0, 20.0], [3.0, 4.0]))
    p = np.array([[100.0, 200.0, 30.0, 5.0, 1.7, 4.0, 65.0]])
    v = CameraPoses.from_array(p, origin=(90.0, 180.0), ground=0.5)
    assert np.allclose(v.origins, [[10.0, 20.0, 2.2]]) and v.fov_deg.tolist() == [65.0] and v.k1 is None
    assert np.allclose(v.rotations, rotations([30.0], [5.0], [4.0]))
    with pytest.raises(ValueError, match="5 to 8"):
        CameraPoses.from_array(np.zeros((2, 4)))


def test_rolled_view_is_the_image_turned(aoi, scorer):
    """Roll 180 degrees at pitch 0 turns the image upside down (rows and columns reversed)."""
    b = read_bundle(aoi)
    t = street_poses(aoi, 1, seed=9)[0].copy()
    t[3] = 0.0
    upright = scorer.trace_ids(CameraPoses.from_array(t[None], b.origin))[0]
    turned = scorer.trace_ids(CameraPoses.from_array(np.r_[t, 180.0][None], b.origin))[0]
    assert (turned[::-1, ::-1] == upright).mean() > 0.995


@pytest.mark.parametrize("mode", ["lean", "silhouette"])
def test_roll_and_fov_score_best_at_the_rendered_values(aoi, scorer, mode):
    b = read_bundle(aoi)
    truth = np.r_[street_poses(aoi, 1, seed=13)[0], 4.0, 67.0]  # roll 4 deg, fov 67 deg
    qe, qf, qs = scorer.render_sky(CameraPoses.from_array(truth[None], b.origin))
    q = scorer.prepare(qe[0], qf[0], sky=qs[0], mode=mode)
    roll = truth[5] + np.array([-4.0, -2.0, 0.0, 2.0, 4.0])
    fov = truth[6] + np.array([-6.0, -3.0, 0.0, 3.0, 6.0])
    rr, ff = np.meshgrid(roll, fov, indexing="ij")
    hyp = np.tile(truth, (rr.size, 1))
    hyp[:, 5], hyp[:, 6] = rr.ravel(), ff.ravel()
    s = scorer.score(q, CameraPoses.from_array(hyp, b.origin)).score.reshape(rr.shape)
    assert np.unravel_index(np.argmax(s), s.shape) == (2, 2) and s[2, 2] == pytest.approx(1.0)
    assert (np.delete(s.ravel(), 12) < 1.0).all()


def test_scalar_variant_scores_the_same(aoi, scorer, tmp_path):
    """The scalar variant's path (batch sensor, numpy reference) gives the JIT scores: both modes, a mask,
    roll and per-view fields of view (own process: the variant is global)."""
    import json
    import subprocess
    import sys
    import textwrap

    from helpers.bundles import ROOT

    b = read_bundle(aoi)
    truth = street_poses(aoi, 1, seed=17)
    hyp = np.c_[around(truth[0], 6, seed=3), np.linspace(-5, 5, 6), np.linspace(55, 70, 6)]
    hyp[0, 5:] = (0.0, 60.0)
    qe, qf, qs = scorer.render_sky(CameraPoses.from_array(truth, b.origin))
    unknown = occluders(qf[0].shape, seed=2)
    np.savez(tmp_path / "in.npz", hyp=hyp, qe=qe[0], qf=qf[0], qs=qs[0], unknown=unknown)
    views = CameraPoses.from_array(hyp, b.origin)
    want = [scorer.score(scorer.prepare(qe[0], qf[0], unknown=unknown, sky=qs[0], mode=m), views).score.tolist()
            for m in ("lean", "silhouette")]
    code = textwrap.dedent(f"""
        import sys, json
        sys.path.insert(0, {str(ROOT)!r})
        import numpy as np
        from render.variant import setup_variant
        setup_variant("scalar_rgb")
        from citygeo.bundle import read_bundle
        from render.camera import Camera, CameraPoses
        from render.compare import HypothesisScorer
        from render.scene import CityScene
        b = read_bundle({str(aoi)!r})
        z = np.load({str(tmp_path / "in.npz")!r})
        sc = HypothesisScorer(CityScene(b.mesh()), Camera({SIZE[0]}, {SIZE[1]}, 60.0))
        views = CameraPoses.from_array(z["hyp"], b.origin)
        print(json.dumps([sc.score(sc.prepare(z["qe"], z["qf"], unknown=z["unknown"], sky=z["qs"], mode=m),
                                   views).score.tolist() for m in ("lean", "silhouette")]))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    for g, w in zip(got, want, strict=True):
        assert np.abs(np.array(g) - np.array(w)).max() < 0.01 and g[0] == pytest.approx(w[0], abs=1e-6)


def test_repeated_hypotheses_are_traced_once_and_score_the_same(aoi, scene):
    """Queries that share hypotheses (a common grid stage) trace each distinct view once per launch; the scores
    equal those of separate calls, bit for bit."""
    from render.compare import HypothesisScorer

    b = read_bundle(aoi)
    truths = street_poses(aoi, 3, seed=5)
    scorer = HypothesisScorer(scene, Camera(*SIZE, 60.0))
    qe, qf = scorer.render(CameraPoses.from_array(truths, b.origin))
    queries = [scorer.prepare(qe[i], qf[i]) for i in range(3)]
    hyp = around(truths[0], 10, seed=3)
    views = CameraPoses.from_array(np.concatenate([hyp, hyp[:4]]), b.origin)  # repeats inside one item too
    got = scorer.score_many([(q, views) for q in queries])
    assert scorer.reused == 3 * len(views) - len(hyp)
    for q, g in zip(queries, got, strict=True):
        alone = HypothesisScorer(scene, Camera(*SIZE, 60.0)).score(q, CameraPoses.from_array(hyp, b.origin))
        assert np.array_equal(g.score[:len(hyp)], alone.score) and np.array_equal(g.score[len(hyp):], alone.score[:4])
        ids = scorer.trace_ids(CameraPoses.from_array(hyp, b.origin))
        ref = score_numpy(lean_edges(ids), scene.face_of_id[ids], q.edges, q.faces)
        assert np.allclose(alone.score, ref.score, atol=1e-6)


def testlane_words_match_the_per_view_lists():
    from render.compare import PreparedQuery, lane_words

    rng = np.random.default_rng(0)
    qs = [PreparedQuery("lean", False, np.zeros(4, np.uint32), rng.integers(0, 1000, k).astype(np.uint32), (k, 0),
                        np.zeros((2, 2), bool), np.zeros((2, 2), bool)) for k in (3, 0, 7)]
    slot = rng.integers(0, 3, 50)
    per_view = np.array([len(q.lanes) for q in qs], np.int64)[slot]
    assert np.array_equal(lane_words(qs, slot, per_view), np.concatenate([qs[s].lanes for s in slot]))
