"""One Mitsuba scene per AOI and the two ways of tracing its views.

The scene is the bundle's mesh (buildings and ground plane) as a single Mitsuba mesh shape, so a hit's
``prim_index`` is the bundle's triangle index and ``tri_facet`` maps it to the facet id. Ids in the lean
images: facets ``0 .. F-1`` (the ground plane is ``mesh.ground_facet``), sky (a miss) ``F``.

* :class:`WavefrontTracer` (JIT variants ``llvm_*`` / ``cuda_*``): one wavefront of ``B x h x w`` rays per
  launch, built inside the kernel from per-view origins and rotations passed as Dr.Jit arrays (opaque
  parameters: the kernel compiles once and is reused for every batch) and Mitsuba's
  ``ray_intersect_preliminary`` (distance, shape and primitive index; no surface interaction). Per pixel
  it writes a ``code = 2 * id + is_face`` and the quantized depth, which :mod:`render.lean` turns into
  the lean images without leaving Dr.Jit. A flat ground plane is met in closed form (see
  :class:`CityScene`); views may carry a roll (in their rotation), a field of view and a radial
  distortion of their own (:class:`render.camera.CameraPoses`).
* :class:`AovTracer`: the ``batch`` sensor (``B`` perspective sub-sensors in one film) with the ``aov``
  integrator (``depth``, ``prim_index``), a deterministic pixel-centre ``stratified`` sampler (1 spp, no
  jitter) and a box filter; sub-sensor poses (and fields of view) are updated through ``mi.traverse``.
  It is the path of the scalar variant and the cross-check of the wavefront one (a miss has depth 0 and
  ``prim_index`` 0, so sky is told by depth).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from citygeo.bundle import Mesh
from citygeo.city import SurfaceClass
from citygeo.errors import CityGeoError
from render.camera import UNDISTORT_STEPS, Camera, CameraPoses, focal_px
from render.variant import LLVM_FIX

DEPTH_DEFAULT_FAR = 500.0
NEAR_CLIP = 1e-2
FAR_CLIP = 1e6


def face_flags(mesh: Mesh) -> np.ndarray:
    """Per facet: a building surface (not the ground plane, not a building's ground surface)."""
    return (mesh.facet_building >= 0) & (mesh.facet_class != SurfaceClass.GROUND)


class CityScene:
    """The Mitsuba scene of an AOI mesh (the variant must be set, see :func:`render.variant.setup_variant`).

    ``scene`` holds the whole mesh. Where the ground is one flat axis-aligned rectangle (``terrain = flat``:
    two triangles at one height, ``ground_plane`` = (z, x0, y0, x1, y1)), the wavefront tracer intersects it
    in closed form instead and traces ``wave_scene``, the mesh without it: Embree's spatial splits spread
    the two 10 km triangles over the whole tree (measured on the demo AOI: the trace took 1.3-1.5x as long
    with them), and every ray that meets the ground is cut short at it (``maxt``). The ids are the same:
    the two paths agreed on every pixel of 2.4 million rays of random street views.
    """

    def __init__(self, mesh: Mesh) -> None:
        self.mesh = mesh
        self.n_triangles = len(mesh.triangles)
        self.n_facets = mesh.n_facets
        self.sky_id = mesh.n_facets
        if self.n_triangles == 0:
            raise CityGeoError("the AOI mesh has no triangles")
        flags = face_flags(mesh)
        self.face_of_id = np.append(flags, False)  # indexed by id, sky last
        self.tri_facet = mesh.tri_facet.astype(np.int64)
        self.tri_code = (mesh.tri_facet.astype(np.uint64) * 2 + flags[mesh.tri_facet]).astype(np.uint32)
        self.ground_plane, self._wave_rows = ground_plane(mesh)
        self._shapes: dict[str, tuple[Any, Any]] = {}

    def _build(self, key: str, rows: np.ndarray | None) -> tuple[Any, Any]:
        if key not in self._shapes:
            import mitsuba as mi

            tris = self.mesh.triangles if rows is None else self.mesh.triangles[rows]
            shape = mi.Mesh("city", len(self.mesh.vertices), len(tris), has_vertex_normals=False,
                            has_vertex_texcoords=False)
            params = mi.traverse(shape)
            params["vertex_positions"] = _buffer(mi, "Float", self.mesh.vertices.astype(np.float32).ravel())
            params["faces"] = _buffer(mi, "UInt32", tris.astype(np.uint32).ravel())
            params.update()
            self._shapes[key] = (shape, mi.load_dict({"type": "scene", "city": shape}))
        return self._shapes[key]

    @property
    def shape(self) -> Any:
        """The whole mesh as one Mitsuba mesh shape."""
        return self._build("full", None)[0]

    @property
    def scene(self) -> Any:
        """The Mitsuba scene of the whole mesh."""
        return self._build("full", None)[1]

    @property
    def wave_scene(self) -> Any:
        """The scene the wavefront tracer intersects: without the ground plane where that is closed-form."""
        if self.ground_plane is None:
            return self.scene
        return self._build("wave", self._wave_rows)[1]

    @property
    def wave_tri_code(self) -> np.ndarray:
        """``code = 2 * id + is_face`` of the triangles of :attr:`wave_scene`, by its primitive index."""
        return self.tri_code if self.ground_plane is None else self.tri_code[self._wave_rows]


def ground_plane(mesh: Mesh) -> tuple[tuple[float, float, float, float, float] | None, np.ndarray | None]:
    """``((z, x0, y0, x1, y1), rows of the other triangles)`` where the ground facet is exactly two triangles
    covering an axis-aligned rectangle at one height and other triangles exist; else ``(None, None)``."""
    gid = getattr(mesh, "ground_facet", None)
    if gid is None or gid < 0:
        return None, None
    is_ground = mesh.tri_facet == gid
    if int(is_ground.sum()) != 2 or is_ground.all():
        return None, None
    v = np.asarray(mesh.vertices, np.float32)[mesh.triangles[is_ground]].reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    corners = {(float(x), float(y)) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])}
    if lo[2] != hi[2] or {(float(a), float(b)) for a, b in v[:, :2]} != corners or len(corners) != 4:
        return None, None
    tri = v.reshape(2, 3, 3).astype(np.float64)
    a, b = tri[:, 1, :2] - tri[:, 0, :2], tri[:, 2, :2] - tri[:, 0, :2]
    area = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()
    if not np.isclose(area, float(hi[0] - lo[0]) * float(hi[1] - lo[1]), rtol=1e-9):
        return None, None
    return (float(lo[2]), float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), np.flatnonzero(~is_ground)


def _buffer(mi: Any, kind: str, values: np.ndarray) -> Any:
    """A Mitsuba parameter buffer of the current variant from numpy."""
    if mi.variant().startswith("scalar"):
        import drjit as dr

        return (dr.scalar.ArrayXf if kind == "Float" else dr.scalar.ArrayXu)(values)
    return getattr(mi, kind)(values)


def as_views(views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None) -> CameraPoses:
    """``views`` itself, or the views of origins (n, 3) and rotations (n, 3, 3) (the older call form)."""
    if isinstance(views, CameraPoses):
        return views
    if rotations is None:
        raise TypeError("give CameraPoses, or origins and rotations")
    return CameraPoses(views, rotations)


class WavefrontTracer:
    """Batched wavefront tracing on a JIT variant; see the module docstring.

    Views come as :class:`render.camera.CameraPoses` (or, as before, origins and rotations). Views without
    intrinsics of their own use the camera's ray directions, computed once; views with a field of view or
    ``k1`` of their own get theirs inside the kernel (float64, as :meth:`render.camera.Camera.
    local_directions` computes them, so a view given the camera's own values traces the same rays).
    """

    def __init__(self, scene: CityScene, camera: Camera, depth_far: float = DEPTH_DEFAULT_FAR) -> None:
        import mitsuba as mi

        self.mi = mi
        self.scene = scene
        self.camera = camera
        self.depth_far = float(depth_far)
        d = camera.local_directions().astype(np.float32)
        self._dirs = [mi.Float(np.ascontiguousarray(d[:, k])) for k in range(3)]
        uu, vv = camera.pixel_offsets()
        self._offsets = [mi.Float64(uu), mi.Float64(vv)]
        self._tri_code = mi.UInt32(scene.wave_tri_code)
        self.sky_code = 2 * scene.sky_id
        self.ground_code = None if scene.ground_plane is None else 2 * int(scene.mesh.ground_facet)

    def _rays(self, views: CameraPoses) -> tuple[Any, Any]:
        """The rays of a launch and, where the ground plane is closed-form, the mask of rays that meet it
        (their ``maxt`` is set to that hit)."""
        import drjit as dr

        mi = self.mi
        n_views, npix = len(views), self.camera.pixels
        # one host-to-device copy per launch: per view the origin (3) and the rotation (9, row-major)
        cam = np.concatenate([np.asarray(views.origins, np.float32).reshape(n_views, 3),
                              np.asarray(views.rotations, np.float32).reshape(n_views, 9)], axis=1)
        cam = mi.Float(np.ascontiguousarray(cam).ravel())
        idx = dr.arange(mi.UInt32, n_views * npix)
        view = idx // npix
        pix = idx - view * npix
        base = view * 12
        if views.per_view_intrinsics:
            d = self._view_directions(views, view, pix)
        else:
            d = [dr.gather(mi.Float, c, pix) for c in self._dirs]
        o = [dr.gather(mi.Float, cam, base + k) for k in range(3)]
        m = [dr.gather(mi.Float, cam, base + 3 + k) for k in range(9)]
        direction = mi.Vector3f(m[0] * d[0] + m[1] * d[1] + m[2] * d[2],
                                m[3] * d[0] + m[4] * d[1] + m[5] * d[2],
                                m[6] * d[0] + m[7] * d[1] + m[8] * d[2])
        ray = mi.Ray3f(mi.Point3f(*o), direction)
        plane = self.scene.ground_plane
        if plane is None:
            return ray, None
        z, x0, y0, x1, y1 = plane
        t = (z - ray.o.z) / ray.d.z
        px, py = dr.fma(t, ray.d.x, ray.o.x), dr.fma(t, ray.d.y, ray.o.y)
        ground = (ray.d.z < 0) & (t > 0) & (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
        ray.maxt = dr.select(ground, t, ray.maxt)
        return ray, ground

    def _view_directions(self, views: CameraPoses, view: Any, pix: Any) -> list[Any]:
        """Camera-frame unit directions (forward, left, up) per lane from each view's fov and k1."""
        import drjit as dr

        mi = self.mi
        fov, k1 = views.intrinsics(self.camera)
        f = mi.Float64(np.asarray(focal_px(self.camera.width, fov), np.float64))
        fv = dr.gather(mi.Float64, f, view)
        x = dr.gather(mi.Float64, self._offsets[0], pix) / fv
        y = dr.gather(mi.Float64, self._offsets[1], pix) / fv
        if np.any(k1 != 0):
            a = dr.gather(mi.Float64, mi.Float64(np.asarray(k1, np.float64)), view) * (x * x + y * y)
            g = mi.Float64(1.0)
            for _ in range(UNDISTORT_STEPS):
                g = g - (g + a * g * g * g - 1.0) / (1.0 + 3.0 * a * g * g)
            x, y = x * g, y * g
        norm = dr.sqrt(1.0 + x * x + y * y)
        return [mi.Float(1.0 / norm), mi.Float(-x / norm), mi.Float(-y / norm)]

    def _intersect(self, views: CameraPoses) -> tuple[Any, Any, Any]:
        """(preliminary intersection, hit, ground mask or None) of the views' rays."""
        ray, ground = self._rays(views)
        pi = self.scene.wave_scene.ray_intersect_preliminary(ray, coherent=True)
        return pi, pi.is_valid(), ground

    def _code(self, pi: Any, hit: Any, ground: Any) -> Any:
        import drjit as dr

        mi = self.mi
        miss = mi.UInt32(self.sky_code) if ground is None else dr.select(ground, self.ground_code, self.sky_code)
        return dr.select(hit, dr.gather(mi.UInt32, self._tri_code, pi.prim_index, hit), miss)

    def trace_raw(self, views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None) -> tuple[Any, Any]:
        """Only the trace: distance and primitive index per ray, evaluated (the benchmark's baseline; with a
        closed-form ground plane its hits are misses here, their distance is the ray's ``maxt``)."""
        import drjit as dr

        pi, _, _ = self._intersect(as_views(views, rotations))
        t, prim = pi.t, pi.prim_index
        dr.eval(t, prim)
        return t, prim

    def trace_code(self, views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None) -> Any:
        """Only ``code = 2 * id + is_face`` per pixel (UInt32, evaluated): what render-and-compare scores."""
        import drjit as dr

        code = self._code(*self._intersect(as_views(views, rotations)))
        dr.eval(code)
        return code

    def trace(self, views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None) -> tuple[Any, Any]:
        """Per pixel ``code = 2 * id + is_face`` (UInt32) and depth quantized to 16 bits (UInt32).

        The launch is asynchronous; the arrays are evaluated when read.
        """
        import drjit as dr

        mi = self.mi
        views = as_views(views, rotations)
        ray, ground = self._rays(views)
        pi = self.scene.wave_scene.ray_intersect_preliminary(ray, coherent=True)
        hit = pi.is_valid()
        code = self._code(pi, hit, ground)
        scale = 65535.0 / self.depth_far
        t = pi.t if ground is None else dr.select(hit, pi.t, ray.maxt)
        solid = hit if ground is None else hit | ground
        q = dr.select(solid, mi.UInt32(dr.minimum(t, self.depth_far) * scale + 0.5), 65535)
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
        self._fov = [float(camera.fov_deg)] * self.batch  # each sub-sensor's field of view

    def trace_numpy(self, views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(ids (B, h, w) int64, range (B, h, w) float32 with inf for sky) of up to ``batch`` views (a field
        of view per view is set on its sub-sensor; radial distortion needs a JIT variant)."""
        mi = self.mi
        views = as_views(views, rotations)
        n = len(views)
        if n > self.batch:
            raise ValueError(f"{n} views for a batch sensor of {self.batch}")
        fov, k1 = views.intrinsics(self.camera)
        if np.any(k1 != 0):
            raise CityGeoError("radial distortion (k1) renders only on a JIT variant (llvm or cuda); "
                               f"install one: {LLVM_FIX}")
        for i, key in enumerate(self.keys):
            j = min(i, n - 1)
            m = np.eye(4)
            r = views.rotations[j]
            # Mitsuba's camera frame: +z forward, +y up, +x left
            m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r[:, 1], r[:, 2], r[:, 0], views.origins[j]
            if i >= n:  # unused sub-sensors: distinct dummy poses
                m[:3, 3] = m[:3, 3] + np.array([0, 0, 1e-3 * (i - n + 1)])
            self.params[key] = mi.ScalarTransform4f(m.tolist())
            if self._fov[i] != float(fov[j]):  # a field of view of its own
                self.params[key[:-len("to_world")] + "x_fov"] = float(fov[j])
                self._fov[i] = float(fov[j])
        self.params.update()
        img = np.array(mi.render(self.render_scene, spp=1), dtype=np.float32)
        h, w = self.camera.height, self.camera.width
        img = img.reshape(h, self.batch, w, -1).transpose(1, 0, 2, 3)[:n]
        depth, prim = img[..., 0], img[..., 1]
        hit = depth > 0
        ids = np.where(hit, self.scene.tri_facet[np.clip(np.rint(prim).astype(np.int64), 0,
                                                          self.scene.n_triangles - 1)], self.scene.sky_id)
        return ids, np.where(hit, depth, np.inf).astype(np.float32)
