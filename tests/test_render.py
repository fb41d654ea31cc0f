"""Rendering with known answers: camera, scene, lean images, validity, and a second ray caster."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from helpers.bundles import berlin_bundle, street_mesh, wall_mesh

from citygeo.bundle import read_bundle
from citygeo.errors import CityGeoError
from render import lean, variant
from render.camera import Camera, rotations


@pytest.fixture(scope="module")
def jit():
    info = variant.setup_variant()
    if not info.jit:
        pytest.skip(f"no JIT variant here ({info.notes})")
    return info


def renderer(mesh, camera, far=500.0):
    from render.run import Renderer

    return Renderer(mesh, camera, far)


def trace_ids(r, origins, rot):
    """Per-pixel ids and ranges through the wavefront tracer."""
    code, q = r._wave.trace(np.asarray(origins, float), rot)
    shape = (len(origins), r.camera.height, r.camera.width)
    ids = (code.numpy() >> 1).reshape(shape).astype(np.int64)
    rng = q.numpy().reshape(shape) / 65535.0 * r.depth_far
    return ids, np.where(ids == r.scene.sky_id, np.inf, rng)


# -- variant ------------------------------------------------------------------------------------------------

def test_llvm_version_from_names():
    assert variant.llvm_version("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1") == 19
    assert variant.llvm_version("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1") == 15
    assert variant.llvm_version("/usr/lib/llvm-14/lib/libLLVM-14.0.6.so.1") == 14
    assert variant.llvm_version("/usr/lib/llvm-17/lib/libLLVM.so") == 17
    assert variant.llvm_version("/opt/homebrew/opt/llvm/lib/libLLVM.18.dylib") == 18


def test_old_libllvm_is_never_chosen(monkeypatch, tmp_path):
    old = tmp_path / "libLLVM-15.so.1"
    old.write_bytes(b"")
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(old))
    monkeypatch.setattr(variant, "find_libllvm", lambda: [(15, str(old))])
    lib, note = variant.choose_libllvm()
    assert lib is None and "only libLLVM < 16" in note and "is not a libLLVM >= 16" in note
    monkeypatch.setattr(variant, "_ACTIVE", None)
    # when an earlier test has imported Dr.Jit already, the variant is judged by the library it loaded
    monkeypatch.setattr(variant, "loaded_libllvm", lambda: str(old))
    with pytest.raises(CityGeoError, match="apt-get install libllvm19"):
        variant.setup_variant("llvm_ad_rgb")


def test_unloadable_variants_are_clear_errors(jit, monkeypatch):
    monkeypatch.setattr(variant, "_ACTIVE", None)
    with pytest.raises(CityGeoError, match="not in this Mitsuba build"):
        variant.setup_variant("no_such_variant")
    if not variant.cuda_driver_present():
        with pytest.raises(CityGeoError, match="needs an NVIDIA GPU"):
            variant.setup_variant("cuda_ad_rgb")


def test_scalar_fallback_warns_and_says_how_to_fix():
    """Without a usable libLLVM the scalar variant is used, with a warning naming the fix (own process)."""
    code = textwrap.dedent("""
        import warnings
        from render import variant
        variant.choose_libllvm = lambda: (None, "only libLLVM < 16 found (libLLVM-15.so.1)")
        variant.cuda_driver_present = lambda: False
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            info = variant.setup_variant()
        print(info.name, "|", w[0].message)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    name, msg = out.stdout.strip().split(" | ", 1)
    assert name == "scalar_rgb" and "libLLVM < 16" in msg and "apt-get install libllvm19" in msg


def test_libllvm_is_set_before_drjit_loads():
    """Importing ``render`` sets DRJIT_LIBLLVM_PATH; a Dr.Jit imported earlier is judged by what it loaded."""
    code = textwrap.dedent("""
        import os
        os.environ.pop("DRJIT_LIBLLVM_PATH", None)
        import render
        from render import variant
        print(variant.llvm_version(os.environ["DRJIT_LIBLLVM_PATH"]) >= variant.LLVM_MIN)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    if "KeyError" in out.stderr:
        pytest.skip("no libLLVM >= 16 on this machine")
    assert out.stdout.strip() == "True", out.stderr
    code = textwrap.dedent("""
        import drjit
        from render import variant
        info = variant.setup_variant()
        print(info.name, variant.llvm_version(variant.loaded_libllvm() or "") or 0)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    name, version = out.stdout.split()
    assert (name == "llvm_ad_rgb") == (int(version) >= variant.LLVM_MIN)


# -- camera -------------------------------------------------------------------------------------------------

def test_camera_conventions():
    r = rotations([0, 90, 0], [0, 0, 90 - 1e-9])
    assert np.allclose(r[0][:, 0], [1, 0, 0]) and np.allclose(r[0][:, 2], [0, 0, 1])
    assert np.allclose(r[1][:, 0], [0, 1, 0]) and np.allclose(r[1][:, 1], [-1, 0, 0])  # yaw CCW from east
    assert np.allclose(r[2][:, 0], [0, 0, 1], atol=1e-6)  # pitch up positive
    assert np.allclose(np.einsum("bij,bik->bjk", r, r), np.eye(3))
    cam = Camera(8, 6, 90.0)
    d = cam.world_directions([0.0], [0.0])[0]
    assert np.allclose(np.linalg.norm(d, axis=-1), 1)
    assert (d[0, :, 2] > 0).all() and (d[-1, :, 2] < 0).all()  # row 0 at the top
    assert (d[:, 0, 1] > 0).all() and (d[:, -1, 1] < 0).all()  # column 0 on the left (+y when facing +x)
    # pixel centres: the outermost columns are half a pixel inside the 90 deg field of view
    assert np.isclose(np.degrees(np.arctan2(d[3, 0, 1], d[3, 0, 0])), np.degrees(np.arctan(3.5 / 4)), atol=0.3)
    assert np.isclose(cam.vfov_deg, np.degrees(2 * np.arctan(0.75)))


# -- known answers ------------------------------------------------------------------------------------------

def test_wall_at_known_distance_has_that_depth_and_no_diagonal(jit):
    cam = Camera(64, 48, 60.0)
    r = renderer(wall_mesh(distance=20.0, width=200.0, height=60.0), cam)
    lb = r.render(np.array([[0.0, 0.0, 1.7]]), rotations([0.0], [0.0]))
    ids, rng = trace_ids(r, [[0.0, 0.0, 1.7]], rotations([0.0], [0.0]))
    d = cam.local_directions().reshape(48, 64, 3)
    want = 20.0 / d[..., 0]  # range to the plane x = 20 along each ray
    wall = ids[0] == 0
    assert wall.mean() > 0.4
    got = lb.depth[0].astype(float) / 65535 * 500
    assert np.abs(got[wall] - want[wall]).max() < 0.01  # < one quantization step at 500 m plus float error
    assert np.isclose(got[24, 32], 20.0 / d[24, 32, 0], atol=0.01)
    # one facet of two triangles: its diagonal is no edge; the only boundary is the wall's foot
    foot = np.flatnonzero(np.diff(wall[:, 32].astype(int)))
    edge_rows = np.flatnonzero(lb.edges[0].any(axis=1))
    assert set(edge_rows) == set(foot)
    assert lb.faces[0][wall].all() and not lb.faces[0][~wall].any()


def test_triangles_of_different_facets_do_show_their_diagonal(jit):
    cam = Camera(64, 48, 60.0)
    r = renderer(wall_mesh(distance=20.0, width=40.0, height=30.0, split_facets=True), cam)
    lb = r.render(np.array([[0.0, 0.0, 1.7]]), rotations([0.0], [0.0]))
    inner = lb.edges[0][8:40, 16:48]  # inside the wall: only the diagonal between the two facets
    assert inner.sum() >= 20 and inner.any(axis=0).sum() >= 20


def test_view_into_a_wall_is_invalid_street_view_is_valid(jit):
    cam = Camera(80, 60, 60.0)
    r = renderer(street_mesh(), cam)
    o = np.array([[0.0, 0.0, 1.7], [50.0, 0.0, 1.7], [20.0, 0.0, 1.7], [3.0, 0.0, 1.7]])
    rot = rotations([0.0, 180.0, 90.0, 0.0], [6.0, 3.0, 0.0, 0.0])
    lb = r.render(o, rot)
    ok, why = lean.validity(lb.edge_count, lb.sky_top_fraction)
    assert ok[0] and ok[1], (lb.edge_count, lb.sky_top_fraction)  # down the street, both ways
    assert (lb.edge_count[:2] >= 8).all() and (lb.sky_top_fraction[:2] >= 0.5).all()
    assert not ok[2] and why[2] == "few_edges+little_sky"  # facing a facade 8 m away
    assert lb.sky_top_fraction[2] == 0 and lb.edge_count[2] < 8
    assert not ok[3] and why[3] == "little_sky" and lb.edge_count[3] >= 8  # level, tall facades close by


def test_edge_count_rule():
    ids = np.zeros((1, 10, 12), np.int64)
    ids[0, :5] = 9  # sky above
    ids[0, 5:, 6:] = 1  # two facets below the horizon
    ids[0, 9, 0] = 2  # a single-pixel speck: 2 adjacencies, below MIN_PIXELS
    counts = lean.pair_counts(ids)[0]
    assert counts[(0, 9)] == 6 and counts[(1, 9)] == 6 and counts[(0, 1)] == 5 and counts[(0, 2)] == 2
    lb = lean.lean_numpy(ids, np.ones(ids.shape), np.zeros(10, bool), 9, 500.0)
    assert lb.edge_count[0] == 3
    assert lb.edges[0, 4].all() and lb.edges[0, 5:9, 5].all() and lb.edges[0, 9, 0]
    assert lb.sky_top_fraction[0] == 1.0
    ok, why = lean.validity(np.array([8, 7, 9]), np.array([0.5, 0.9, 0.49]))
    assert ok.tolist() == [True, False, False] and why.tolist() == ["", "few_edges", "little_sky"]


def test_horizon_edge_rule():
    """The ground/sky boundary (the horizon) is flagged, and ``horizon_edge=False`` takes it out of the count."""
    ids = np.zeros((2, 10, 12), np.int64)  # ground = 0, sky = 9
    ids[:, :5] = 9
    ids[1, 5:] = 1  # view 1: a facade hides the ground: no horizon
    lb = lean.lean_numpy(ids, np.ones(ids.shape), np.zeros(10, bool), 9, 500.0, ground_id=0)
    assert lb.horizon.tolist() == [True, False]
    assert lean.lean_numpy(ids, np.ones(ids.shape), np.zeros(10, bool), 9, 500.0).horizon.tolist() == [False, False]
    ok, _ = lean.validity(np.array([8, 8, 9]), np.ones(3), horizon=np.array([True, False, True]))
    assert ok.all()
    ok, why = lean.validity(np.array([8, 8, 9]), np.ones(3), horizon=np.array([True, False, True]), horizon_edge=False)
    assert ok.tolist() == [False, True, True] and why[0] == "few_edges"


# -- the real sample: kernels against numpy, and two other ray casters --------------------------------------

@pytest.fixture(scope="module")
def berlin(tmp_path_factory, jit):
    from render.run import Renderer, table_camera_inputs

    b = read_bundle(berlin_bundle(tmp_path_factory))
    poses = b.poses()
    poses = poses[poses["valid"]].sample(24, random_state=3)
    o, rot = table_camera_inputs(poses, b.origin)
    cam = Camera(80, 60, 60.0)
    return Renderer(b.mesh(), cam, 500.0), o, rot


def test_jit_lean_images_equal_the_numpy_reference(berlin):
    r, o, rot = berlin
    lb = r.render(o, rot)
    ids, rng = trace_ids(r, o, rot)
    ref = lean.lean_numpy(ids, rng, r.scene.face_of_id, r.scene.sky_id, 500.0)
    assert np.array_equal(lb.edges, ref.edges) and np.array_equal(lb.faces, ref.faces)
    assert np.array_equal(lb.edge_count, ref.edge_count) and (lb.edge_count > 0).any()
    assert np.allclose(lb.sky_top_fraction, ref.sky_top_fraction)
    assert np.abs(lb.depth.astype(np.int64) - ref.depth).max() <= 1
    small = lean.JitLean(r.camera, r.scene.sky_id, table_bits=2)  # a tiny hash table: many exact fallbacks
    code, q = r._wave.trace(o, rot)
    assert np.array_equal(small(code, q, len(o)).edge_count, ref.edge_count)
    wide = lean.JitLean(r.camera, r.scene.sky_id)
    wide.wide = True  # 64-bit pair keys, as for AOIs of more than 65535 facets
    assert np.array_equal(wide(code, q, len(o)).edge_count, ref.edge_count)


def test_jit_horizon_flag_equals_the_numpy_reference(berlin):
    r, o, rot = berlin
    assert r.ground_id == r.scene.mesh.ground_facet
    lb = r.render(o, rot)
    ids, rng = trace_ids(r, o, rot)
    ref = lean.lean_numpy(ids, rng, r.scene.face_of_id, r.scene.sky_id, 500.0, ground_id=r.ground_id)
    assert np.array_equal(lb.horizon, ref.horizon) and 0 < lb.horizon.sum() < len(o)
    code, q = r._wave.trace(o, rot)
    for kernels in (lean.JitLean(r.camera, r.scene.sky_id, table_bits=2, ground_id=r.ground_id),):  # fallbacks
        assert np.array_equal(kernels(code, q, len(o)).horizon, ref.horizon)
    wide = lean.JitLean(r.camera, r.scene.sky_id, ground_id=r.ground_id)
    wide.wide = True
    assert np.array_equal(wide(code, q, len(o)).horizon, ref.horizon)


def test_jit_lean_images_of_widths_not_a_multiple_of_4(berlin):
    from render.run import Renderer

    r0, o, rot = berlin
    r = Renderer(r0.scene.mesh, Camera(66, 50, 70.0), 300.0)
    assert r._lean.group == 1
    lb = r.render(o[:10], rot[:10])
    ids, rng = trace_ids(r, o[:10], rot[:10])
    ref = lean.lean_numpy(ids, rng, r.scene.face_of_id, r.scene.sky_id, 300.0)
    assert np.array_equal(lb.edges, ref.edges) and np.array_equal(lb.faces, ref.faces)
    assert np.array_equal(lb.edge_count, ref.edge_count)
    assert np.abs(lb.depth.astype(np.int64) - ref.depth).max() <= 1


def test_facet_ids_and_depth_agree_with_embree(berlin):
    trimesh = pytest.importorskip("trimesh")
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    r, o, rot = berlin
    ids, rng = trace_ids(r, o[:8], rot[:8])
    mesh = r.scene.mesh
    d = r.camera.world_directions(*_yaw_pitch(rot[:8])).reshape(-1, 3)
    origins = np.repeat(o[:8], r.camera.pixels, axis=0)
    rs = np.random.default_rng(0).choice(len(d), 4000, replace=False)
    tm = trimesh.Trimesh(mesh.vertices.astype(np.float64), mesh.triangles, process=False)
    loc, ray, tri = RayMeshIntersector(tm).intersects_location(origins[rs], d[rs], multiple_hits=False)
    e_ids = np.full(len(rs), r.scene.sky_id)
    e_rng = np.full(len(rs), np.inf)
    e_ids[ray] = mesh.tri_facet[tri]
    e_rng[ray] = np.linalg.norm(loc - origins[rs][ray], axis=1)
    m_ids, m_rng = ids.reshape(-1)[rs], rng.reshape(-1)[rs]
    agree = m_ids == e_ids
    assert agree.mean() > 0.995, f"only {agree.mean():.4f} of the sampled pixels agree"
    both = agree & np.isfinite(e_rng) & (e_rng < 499)
    assert np.abs(m_rng[both] - e_rng[both]).max() < 0.02 + 1e-4 * e_rng[both].max()


def test_batch_sensor_aov_path_agrees_with_the_wavefront(berlin):
    from render.scene import AovTracer

    r, o, rot = berlin
    aov = AovTracer(r.scene, r.camera, batch=8)
    a_ids, a_rng = aov.trace_numpy(o[:6], rot[:6])  # fewer views than sub-sensors
    ids, rng = trace_ids(r, o[:6], rot[:6])
    assert (a_ids == ids).mean() > 0.999
    hit = np.isfinite(a_rng) & (a_rng < 499)
    assert np.abs(a_rng[hit] - rng[hit]).max() < 0.05


def test_kernels_compile_once(berlin):
    import drjit as dr

    r, o, rot = berlin
    r.render(o[:8], rot[:8])
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()  # clear
    for k in range(3):
        r.render(o[8 * k:8 * k + 8][::-1], rot[8 * k:8 * k + 8][::-1])
    hist = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit_kernels = [h for h in hist if h.get("type") == dr.KernelType.JIT]
    assert len(jit_kernels) >= 3 * 4
    compiled = [h for h in jit_kernels if not h.get("cache_hit")]
    assert not compiled, f"{len(compiled)} kernels were compiled again for new poses"


def _yaw_pitch(rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = rot[:, :, 0]
    return np.degrees(np.arctan2(f[:, 1], f[:, 0])), np.degrees(np.arcsin(np.clip(f[:, 2], -1, 1)))
