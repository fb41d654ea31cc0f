"""One Mitsuba scene per AOI and the two ways of tracing its views.

The scene is the bundle's mesh (buildings and ground plane) as a single Mitsuba mesh shape, so a hit's
``prim_index`` is the bundle's triangle index and ``tri_facet`` maps it to the facet id. Ids in the lean
images: facets ``0 .. F-1`` (the ground plane is ``mesh.ground_facet``), sky (a miss) ``F``.

* :class:`WavefrontTracer` (JIT variants ``llvm_*`` / ``cuda_*``): one wavefront of ``B x h x w`` rays per
  launch, built inside the kernel from per-view origins and rotations passed as Dr.Jit arrays (opaque
  parameters: the kernel compiles once and is reused for every batch) and Mitsuba's
  ``ray_intersect_preliminary`` (distance, shape and primitive index; no surface interaction). Per pixel
  it writes a ``code = 2 * id + is_face`` and the quantized depth, which :mod:`render.lean` turns into
  the lean images without leaving Dr.Jit.
* :class:`AovTracer`: the ``batch`` sensor (``B`` perspective sub-sensors in one film) with the ``aov``
  integrator (``depth``, ``prim_index``), a deterministic pixel-centre ``stratified`` sampler (1 spp, no
  jitter) and a box filter; sub-sensor poses are updated through ``mi.traverse``. It is the path of the
  scalar variant and the cross-check of the wavefront one (a miss has depth 0 and ``prim_index`` 0, so sky
  is told by depth).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from citygeo.bundle import Mesh
from citygeo.city import SurfaceClass
from citygeo.errors import CityGeoError
from render.camera import Camera

DEPTH_DEFAULT_FAR = 500.0
NEAR_CLIP = 1e-2
FAR_CLIP = 1e6


def face_flags(mesh: Mesh) -> np.ndarray:
    """Per facet: a building surface (not the ground plane, not a building's ground surface)."""
    return (mesh.facet_building >= 0) & (mesh.facet_class != SurfaceClass.GROUND)


class CityScene:
    """The Mitsuba scene of an AOI mesh (the variant must be set, see :func:`render.variant.setup_variant`)."""

    def __init__(self, mesh: Mesh) -> None:
        import mitsuba as mi

        self.mesh = mesh
        self.n_triangles = len(mesh.triangles)
        self.n_facets = mesh.n_facets
        self.sky_id = mesh.n_facets
        if self.n_triangles == 0:
            raise CityGeoError("the AOI mesh has no triangles")
        shape = mi.Mesh("city", len(mesh.vertices), self.n_triangles, has_vertex_normals=False,
                        has_vertex_texcoords=False)
        params = mi.traverse(shape)
        params["vertex_positions"] = _buffer(mi, "Float", mesh.vertices.astype(np.float32).ravel())
        params["faces"] = _buffer(mi, "UInt32", mesh.triangles.astype(np.uint32).ravel())
        params.update()
        self.shape = shape
        self.scene = mi.load_dict({"type": "scene", "city": shape})
        flags = face_flags(mesh)
        self.face_of_id = np.append(flags, False)  # indexed by id, sky last
        self.tri_facet = mesh.tri_facet.astype(np.int64)
        self.tri_code = (mesh.tri_facet.astype(np.uint64) * 2 + flags[mesh.tri_facet]).astype(np.uint32)


def _buffer(mi: Any, kind: str, values: np.ndarray) -> Any:
    """A Mitsuba parameter buffer of the current variant from numpy."""
    if mi.variant().startswith("scalar"):
        import drjit as dr

        return (dr.scalar.ArrayXf if kind == "Float" else dr.scalar.ArrayXu)(values)
    return getattr(mi, kind)(values)


class WavefrontTracer:
    """Batched wavefront tracing on a JIT variant; see the module docstring."""

    def __init__(self, scene: CityScene, camera: Camera, depth_far: float = DEPTH_DEFAULT_FAR) -> None:
        import mitsuba as mi

        self.mi = mi
        self.scene = scene
        self.camera = camera
        self.depth_far = float(depth_far)
        d = camera.local_directions().astype(np.float32)
        self._dirs = [mi.Float(np.ascontiguousarray(d[:, k])) for k in range(3)]
        self._tri_code = mi.UInt32(scene.tri_code)
        self.sky_code = 2 * scene.sky_id

    def _rays(self, origins: np.ndarray, rotations: np.ndarray) -> Any:
        import drjit as dr

        mi = self.mi
        n_views, npix = len(origins), self.camera.pixels
        # one host-to-device copy per launch: per view the origin (3) and the rotation (9, row-major)
        cam = np.concatenate([np.asarray(origins, np.float32).reshape(n_views, 3),
                              np.asarray(rotations, np.float32).reshape(n_views, 9)], axis=1)
        cam = mi.Float(np.ascontiguousarray(cam).ravel())
        idx = dr.arange(mi.UInt32, n_views * npix)
        view = idx // npix
        pix = idx - view * npix
        base = view * 12
        d = [dr.gather(mi.Float, c, pix) for c in self._dirs]
        o = [dr.gather(mi.Float, cam, base + k) for k in range(3)]
        m = [dr.gather(mi.Float, cam, base + 3 + k) for k in range(9)]
        direction = mi.Vector3f(m[0] * d[0] + m[1] * d[1] + m[2] * d[2],
                                m[3] * d[0] + m[4] * d[1] + m[5] * d[2],
                                m[6] * d[0] + m[7] * d[1] + m[8] * d[2])
        origin = mi.Point3f(*o)
        return mi.Ray3f(origin, direction)

    def trace_raw(self, origins: np.ndarray, rotations: np.ndarray) -> tuple[Any, Any]:
        """Only the trace: distance and primitive index per ray, evaluated (the benchmark's baseline)."""
        import drjit as dr

        pi = self.scene.scene.ray_intersect_preliminary(self._rays(origins, rotations), coherent=True)
        t, prim = pi.t, pi.prim_index
        dr.eval(t, prim)
        return t, prim

    def trace(self, origins: np.ndarray, rotations: np.ndarray) -> tuple[Any, Any]:
        """Per pixel ``code = 2 * id + is_face`` (UInt32) and depth quantized to 16 bits (UInt32).

        The launch is asynchronous; the arrays are evaluated when read.
        """
        import drjit as dr

        mi = self.mi
        pi = self.scene.scene.ray_intersect_preliminary(self._rays(origins, rotations), coherent=True)
        hit = pi.is_valid()
        code = dr.select(hit, dr.gather(mi.UInt32, self._tri_code, pi.prim_index, hit), self.sky_code)
        scale = 65535.0 / self.depth_far
        q = dr.select(hit, mi.UInt32(dr.minimum(pi.t, self.depth_far) * scale + 0.5), 65535)
        dr.eval(code, q)
        return code, q


class AovTracer:
    """The ``batch`` sensor and ``aov`` integrator path; see the module docstring."""

    def __init__(self, scene: CityScene, camera: Camera, batch: int = 16) -> None:
        import mitsuba as mi

        self.mi = mi
        self.scene = scene
        self.camera = camera
        self.batch = int(batch)
        sensors = {
            f"s{i:04d}": {
                "type": "perspective", "fov": camera.fov_deg, "fov_axis": "x",
                "near_clip": NEAR_CLIP, "far_clip": FAR_CLIP,
                # distinct initial poses, or Mitsuba merges the sub-sensors' parameters into one
                "to_world": mi.ScalarTransform4f().look_at(origin=[float(i), 0, 0], target=[float(i), 1, 0],
                                                           up=[0, 0, 1]),
            }
            for i in range(self.batch)
        }
        self.render_scene = mi.load_dict({
            "type": "scene",
            "city": scene.shape,
            "integrator": {"type": "aov", "aovs": "dd:depth,pi:prim_index"},
            "sensor": {
                "type": "batch", **sensors,
                "film": {"type": "hdrfilm", "width": camera.width * self.batch, "height": camera.height,
                         "rfilter": {"type": "box"}, "pixel_format": "luminance"},
                "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
            },
        })
        self.sensor = self.render_scene.sensors()[0]
        self.params = mi.traverse(self.sensor)
        self.keys = sorted(k for k in self.params.keys() if k.endswith("to_world"))  # noqa: SIM118 - iterating yields items
        if len(self.keys) != self.batch:
            raise RuntimeError(f"batch sensor exposes {len(self.keys)} poses, expected {self.batch}")

    def trace_numpy(self, origins: np.ndarray, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ids (B, h, w) int64, range (B, h, w) float32 with inf for sky) of up to ``batch`` views."""
        mi = self.mi
        n = len(origins)
        if n > self.batch:
            raise ValueError(f"{n} views for a batch sensor of {self.batch}")
        for i, key in enumerate(self.keys):
            j = min(i, n - 1)
            m = np.eye(4)
            r = rotations[j]
            # Mitsuba's camera frame: +z forward, +y up, +x left
            m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r[:, 1], r[:, 2], r[:, 0], origins[j]
            if i >= n:  # unused sub-sensors: distinct dummy poses
                m[:3, 3] = m[:3, 3] + np.array([0, 0, 1e-3 * (i - n + 1)])
            self.params[key] = mi.ScalarTransform4f(m.tolist())
        self.params.update()
        img = np.array(mi.render(self.render_scene, spp=1), dtype=np.float32)
        h, w = self.camera.height, self.camera.width
        img = img.reshape(h, self.batch, w, -1).transpose(1, 0, 2, 3)[:n]
        depth, prim = img[..., 0], img[..., 1]
        hit = depth > 0
        ids = np.where(hit, self.scene.tri_facet[np.clip(np.rint(prim).astype(np.int64), 0,
                                                          self.scene.n_triangles - 1)], self.scene.sky_id)
        return ids, np.where(hit, depth, np.inf).astype(np.float32)
