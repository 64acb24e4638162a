"""Batched ray-cast renderer in JAX for MuJoCo scenes made of primitive geoms.

MJX's JAX backend has no renderer, so this module casts one ray per pixel per env against every
visible geom at once and shades the nearest hit. It works for any model whose visible geoms are
planes, spheres, capsules, ellipsoids, cylinders or boxes. Everything that depends only on the
model (geom types, sizes, colors, camera rays) is extracted once into a `RenderSpec` of numpy
constants; the per-step inputs are the batched pose arrays of `mjx.Data`.

    spec = make_spec(mj_model, "primary", height=64, width=64)
    rgb, seg = jax.jit(render_data, static_argnums=0)(spec, data)   # data: batched mjx.Data
    # rgb uint8 [B, H, W, 3], seg int32 [B, H, W] (geom id, -1 for background)

Conventions follow MuJoCo's OpenGL renderer, so that the geom-id map matches `mujoco.Renderer`'s
segmentation: the camera looks along its local -z with +y up and vertical field of view
`cam_fovy`; image row 0 is the top; depth is clipped to [znear, zfar] of `model.vis.map` (times
`model.stat.extent`), measured along the camera axis; planes are one-sided (seen only from their +z
side) and infinite along an axis whose half-size is 0; a geom that keeps the default rgba shows its
material's color; geoms with alpha 0 or in a hidden group are not drawn. Not modelled: textures,
transparency, shadows, specular light. Colors are flat rgb times Lambert + ambient from one light.

Cost is one intersection per (pixel, geom) pair: [B, G, P] work for P = H*W pixels, all of it
elementwise plus one min-reduction over geoms, which XLA fuses well on CPU and GPU. Geoms are
grouped by type once, so each intersection kernel only runs over geoms of its own type. Only the
nearest geom of each pixel is shaded. For big images times big batches, `batch_chunk` bounds the
memory by rendering chunks of envs one after another.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_T = mujoco.mjtGeom
PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX = (
    int(_T.mjGEOM_PLANE), int(_T.mjGEOM_SPHERE), int(_T.mjGEOM_CAPSULE),
    int(_T.mjGEOM_ELLIPSOID), int(_T.mjGEOM_CYLINDER), int(_T.mjGEOM_BOX))
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
# MuJoCo's compiler default geom rgba: a geom that keeps it shows its material's color instead.
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_EPS = 1e-9


@dataclasses.dataclass(frozen=True, eq=False)
class RenderSpec:
    """Everything static about rendering one camera of one model (numpy constants).

    `eq=False` keeps identity hashing, so a spec can be a `jax.jit` static argument.

    Attributes:
      height, width: image size in pixels.
      camera: camera index into `data.cam_xpos` / `data.cam_xmat`.
      ray_dirs: [P, 3] unit ray directions in the camera frame, row-major over (H, W), P = H*W.
      t_near, t_far: [P] ray-length limits that realise the camera's depth clip planes.
      groups: ((geom_type, geom_ids [Gk] int32), ...) visible geoms, grouped by type.
      geom_type: [G] int32 MuJoCo geom types (all geoms of the model).
      geom_size: [G, 3] float32 MuJoCo geom sizes.
      geom_rgb: [G, 3] float32 colors in [0, 1] (material color where the geom keeps the default).
      light_dir: [3] unit vector pointing from the scene towards the light (world frame).
      ambient, diffuse: shading weights: color * (ambient + diffuse * max(0, n . light_dir)).
      background: [3] float32 color of pixels that hit nothing.
      batch_chunk: render this many envs at a time (None: the whole batch at once).
    """

    height: int
    width: int
    camera: int
    ray_dirs: np.ndarray
    t_near: np.ndarray
    t_far: np.ndarray
    groups: tuple
    geom_type: np.ndarray
    geom_size: np.ndarray
    geom_rgb: np.ndarray
    light_dir: np.ndarray
    ambient: float
    diffuse: float
    background: np.ndarray
    batch_chunk: int | None


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Unit directions [H*W, 3] in the camera frame through pixel centres (row 0 = top).

    The vertical field of view is `fovy_deg`; the horizontal one follows from the aspect ratio, as
    in MuJoCo's OpenGL projection.
    """
    half = np.tan(np.deg2rad(fovy_deg) / 2.0)
    xs = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * half * (width / height)
    ys = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * half
    x, y = np.meshgrid(xs, ys)  # [H, W] each, row-major like the image
    d = np.stack([x, y, -np.ones_like(x)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def _attr(model, name):
    return np.asarray(getattr(model, name))


def make_spec(
    model,
    camera: int | str,
    height: int = 64,
    width: int = 64,
    *,
    geom_groups: Sequence[int] = (0, 1, 2),
    light_dir: Sequence[float] = (0.3, -0.4, 1.0),
    ambient: float = 0.35,
    diffuse: float = 0.65,
    background: Sequence[float] = (0.0, 0.0, 0.0),
    batch_chunk: int | None = None,
) -> RenderSpec:
    """Extracts the static render inputs from a model, once.

    Args:
      model: `mujoco.MjModel` or `mjx.Model` (which lacks `vis`: default depth clip planes then).
      camera: camera name or index; its `cam_fovy` sets the field of view.
      height, width: image size.
      geom_groups: geom groups to draw; (0, 1, 2) is `mujoco.Renderer`'s default.
      light_dir: direction towards the light, world frame (normalised here).
      ambient, diffuse: shading weights.
      background: rgb in [0, 1] where no geom is hit.
      batch_chunk: if set, render envs in sequential chunks of this many (any batch size works).
        It bounds memory for big images times big batches. Measured at 64x64: on CPU, chunks of
        16 envs render a batch of 64 about 25% faster (cache); on GPU chunking costs speed.

    Raises:
      ValueError: for a visible geom of an unsupported type (mesh, height field, ...), an unknown
        camera, or a camera with explicit intrinsics / orthographic projection.
    """
    if isinstance(camera, str):
        if isinstance(model, mujoco.MjModel):
            cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        else:
            from sim_mjx.mjx_import import mjx  # deferred: only needed for named cameras of an mjx.Model
            cam = mjx.name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam is None or cam < 0:
            raise ValueError(f"no camera named {camera!r}")
    else:
        cam = int(camera)
    if not 0 <= cam < int(model.ncam):
        raise ValueError(f"camera index {cam} out of range (ncam={model.ncam})")
    if np.any(_attr(model, "cam_sensorsize")[cam] > 0):
        raise ValueError("cameras with explicit sensorsize/intrinsics are not supported; use fovy")
    if hasattr(model, "cam_projection") and int(_attr(model, "cam_projection")[cam]) != 0:
        raise ValueError("only perspective cameras are supported")

    gtype = _attr(model, "geom_type").astype(np.int32)
    gsize = _attr(model, "geom_size").astype(np.float32)
    rgba = _attr(model, "geom_rgba").astype(np.float32).copy()
    matid = _attr(model, "geom_matid")
    if len(matid):
        use_mat = (matid >= 0) & np.all(rgba == _DEFAULT_RGBA, axis=-1)
        rgba[use_mat] = _attr(model, "mat_rgba")[matid[use_mat]]
    visible = np.isin(_attr(model, "geom_group"), list(geom_groups)) & (rgba[:, 3] > 0)
    bad = visible & ~np.isin(gtype, SUPPORTED_TYPES)
    if bad.any():
        raise ValueError(f"visible geoms {np.flatnonzero(bad).tolist()} have unsupported types "
                         f"{sorted(set(gtype[bad].tolist()))}; hide them (group or alpha 0) "
                         "or use primitives")
    groups = tuple((t, np.flatnonzero(visible & (gtype == t)).astype(np.int32))
                   for t in SUPPORTED_TYPES if np.any(visible & (gtype == t)))

    dirs = camera_rays(float(_attr(model, "cam_fovy")[cam]), height, width)
    # GL clips on depth along the view axis, not on ray length: convert per pixel.
    extent = float(np.asarray(model.stat.extent))
    if hasattr(model, "vis"):
        znear, zfar = model.vis.map.znear * extent, model.vis.map.zfar * extent
    else:  # mjx.Model carries no `vis`: assume MuJoCo's default clip planes
        znear, zfar = 0.01 * extent, 50.0 * extent
    cos = -dirs[:, 2]
    if batch_chunk is not None and batch_chunk < 1:
        raise ValueError(f"batch_chunk must be positive, got {batch_chunk}")
    light = np.asarray(light_dir, np.float32)
    return RenderSpec(
        height=height, width=width, camera=cam, ray_dirs=dirs,
        t_near=(znear / cos).astype(np.float32), t_far=(zfar / cos).astype(np.float32),
        groups=groups, geom_type=gtype, geom_size=gsize, geom_rgb=rgba[:, :3].copy(),
        light_dir=light / np.linalg.norm(light), ambient=float(ambient), diffuse=float(diffuse),
        background=np.asarray(background, np.float32), batch_chunk=batch_chunk)


# --- ray / primitive intersections, in the geom's local frame ------------------------------------
# Vectors are tuples of components (x, y, z) rather than [..., 3] arrays: with pixels on the last,
# contiguous axis every operation below is a plain elementwise op that XLA fuses and vectorises.
# Each function takes the ray origin o (components [Gk, 1]: all rays of an env share the camera
# position), unit directions d (components [Gk, P]) and the geom sizes s (columns [Gk, 1]), and
# returns candidate (t, valid) pairs of shape [Gk, P]; the caller keeps the nearest valid one inside
# the clip range.

def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _quadratic(a, b, c):
    """Roots t1 <= t2 of a t^2 + 2 b t + c = 0 (a > 0) and whether they are real."""
    disc = b * b - a * c
    ok = (disc >= 0) & (a > _EPS)
    s = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv = 1.0 / jnp.where(ok, a, 1.0)
    return (-b - s) * inv, (-b + s) * inv, ok


def _sphere_roots(o, d, r):
    """Both crossings of a sphere of radius r at the local origin (|d| = 1, so a = 1)."""
    b = _dot(o, d)
    # r^2 minus the squared distance of the centre from the ray's line: the same discriminant as
    # b^2 - (|o|^2 - r^2) without its cancellation in float32 when the sphere is small and far.
    h = tuple(oi - b * di for oi, di in zip(o, d))
    disc = r * r - _dot(h, h)
    s = jnp.sqrt(jnp.maximum(disc, 0.0))
    ok = disc >= 0
    return [(-b - s, ok), (-b + s, ok)]


def _hit_plane(o, d, s):
    # One-sided like MuJoCo's: only rays travelling towards -z from above hit it.
    down = d[2] < 0
    t = -o[2] / jnp.where(down, d[2], -1.0)
    x, y = o[0] + t * d[0], o[1] + t * d[1]
    # A half-size of 0 makes the plane infinite along that axis (MuJoCo's rendering rule).
    inside = ((s[0] <= 0) | (jnp.abs(x) <= s[0])) & ((s[1] <= 0) | (jnp.abs(y) <= s[1]))
    return [(t, down & (o[2] > 0) & inside)]


def _hit_sphere(o, d, s):
    return _sphere_roots(o, d, s[0])


def _hit_ellipsoid(o, d, s):
    # Scaling by 1/radii maps the ellipsoid to the unit sphere; t is unchanged by the scaling.
    o = tuple(oi / si for oi, si in zip(o, s))
    d = tuple(di / si for di, si in zip(d, s))
    t1, t2, ok = _quadratic(_dot(d, d), _dot(o, d), _dot(o, o) - 1.0)
    return [(t1, ok), (t2, ok)]


def _side(o, d, r, h):
    """Both crossings of the infinite cylinder of radius r around z, each valid where |z| <= h."""
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    t1, t2, ok = _quadratic(a, b, c)
    return [(t, ok & (jnp.abs(o[2] + t * d[2]) <= h)) for t in (t1, t2)]


def _hit_cylinder(o, d, s):
    r, h = s[0], s[1]
    out = _side(o, d, r, h)
    inv_dz = 1.0 / jnp.where(jnp.abs(d[2]) > _EPS, d[2], _EPS)
    for zc in (h, -h):  # the two flat caps
        t = (zc - o[2]) * inv_dz
        x, y = o[0] + t * d[0], o[1] + t * d[1]
        out.append((t, x * x + y * y <= r * r))
    return out


def _hit_capsule(o, d, s):
    r, h = s[0], s[1]
    out = _side(o, d, r, h)
    for zc in (h, -h):  # the two hemispherical ends, as full spheres (the side hides the rest)
        out += _sphere_roots((o[0], o[1], o[2] - zc), d, r)
    return out


def _hit_box(o, d, s):
    # Slab method: entry is the last plane crossed going in, exit the first going out.
    t_in, t_out = -jnp.inf, jnp.inf
    for oi, di, si in zip(o, d, s):
        inv = 1.0 / jnp.where(jnp.abs(di) > _EPS, di, _EPS)
        ta, tb = (-si - oi) * inv, (si - oi) * inv
        t_in = jnp.maximum(t_in, jnp.minimum(ta, tb))
        t_out = jnp.minimum(t_out, jnp.maximum(ta, tb))
    ok = t_in <= t_out
    return [(t_in, ok), (t_out, ok)]


_HIT = {PLANE: _hit_plane, SPHERE: _hit_sphere, ELLIPSOID: _hit_ellipsoid,
        CYLINDER: _hit_cylinder, CAPSULE: _hit_capsule, BOX: _hit_box}


def _normal(gtype, p, s):
    """Outward normal (un-normalised components [Gk, P]) at local points p of geoms of one type."""
    zero = jnp.zeros_like(p[0])
    if gtype == PLANE:
        return zero, zero, jnp.ones_like(p[0])
    if gtype == SPHERE:
        return p
    if gtype == ELLIPSOID:  # gradient of sum (p_i / s_i)^2
        return tuple(pi / (si * si) for pi, si in zip(p, s))
    if gtype == CAPSULE:  # away from the nearest point of the axis segment
        return p[0], p[1], p[2] - jnp.clip(p[2], -s[1], s[1])
    if gtype == CYLINDER:  # a cap where the point is relatively further along z than radially
        on_cap = jnp.abs(p[2]) * s[0] >= jnp.sqrt(p[0] ** 2 + p[1] ** 2) * s[1]
        return (jnp.where(on_cap, zero, p[0]), jnp.where(on_cap, zero, p[1]),
                jnp.where(on_cap, p[2], zero))
    if gtype == BOX:  # the face whose slab the point is relatively closest to leaving
        q = [jnp.abs(pi) / si for pi, si in zip(p, s)]
        ax = (q[0] >= q[1]) & (q[0] >= q[2])
        ay = ~ax & (q[1] >= q[2])
        return (jnp.where(ax, p[0], zero), jnp.where(ay, p[1], zero),
                jnp.where(~ax & ~ay, p[2], zero))
    raise ValueError(f"unsupported geom type {gtype}")


def _trace_env(spec: RenderSpec, xpos, xmat, cam_pos, cam_mat, rays, t_near, t_far):
    """Nearest hit per ray of one env.

    Args:
      xpos [G, 3], xmat [G, 3, 3]: geom poses; cam_pos [3], cam_mat [3, 3]: camera pose;
      rays [3, P]: unit ray directions in the camera frame;
      t_near, t_far [P]: ray-length clip range.
    Returns:
      t [P] float32 (inf where nothing is hit), geom [P] int32 (-1 where nothing is hit).
    """
    ts, ids = [], []
    for gtype, idx in spec.groups:
        rot = xmat[idx]                                           # [Gk, 3, 3], columns = local axes
        # Into each geom's frame: o = R^T (cam_pos - pos), d = (R^T R_cam) d_cam. Going straight
        # from camera to geom frame skips materialising world-frame rays.
        o = jnp.einsum("gi,gij->gj", cam_pos - xpos[idx], rot)
        m = jnp.einsum("gij,ik->gjk", rot, cam_mat)               # [Gk, 3, 3]
        o = tuple(o[:, j:j + 1] for j in range(3))
        d = tuple(sum(m[:, j, k:k + 1] * rays[k] for k in range(3)) for j in range(3))
        s = tuple(jnp.asarray(spec.geom_size[idx, k:k + 1]) for k in range(3))
        t = jnp.full(d[0].shape, jnp.inf)                         # [Gk, P]
        for tc, ok in _HIT[gtype](o, d, s):
            t = jnp.minimum(t, jnp.where(ok & (tc >= t_near) & (tc <= t_far), tc, jnp.inf))
        ts.append(t)
        ids.append(idx)
    n_pix = rays.shape[1]
    if not ts:
        return jnp.full((n_pix,), jnp.inf), jnp.full((n_pix,), -1, jnp.int32)
    t_all = jnp.concatenate(ts)                                   # [Gvis, P]
    k = jnp.argmin(t_all, axis=0)
    t = jnp.min(t_all, axis=0)
    geom = jnp.where(jnp.isfinite(t), jnp.asarray(np.concatenate(ids))[k], -1)
    return t, geom.astype(jnp.int32)


def _shade_env(spec: RenderSpec, xpos, xmat, cam_pos, dirs, t, geom):
    """Lambert + ambient color of the hits (t, geom [P]) of one env along world rays dirs [3, P].

    Only the winning geom of each pixel is shaded, from its pose, size and type looked up per pixel,
    so the normal and light cost O(P), not O(P * G). Returns color [3, P] in [0, 1].
    """
    g = jnp.maximum(geom, 0)
    hit = geom >= 0
    tt = jnp.where(hit, t, 0.0)
    # Everything about each geom in one table [19, G], and the winner's column picked per pixel by
    # a masked select over the few geoms rather than a gather: elementwise work fuses with the
    # shading (and TPUs gather slowly). Measured on 20 geoms at 64x64: on CPU 1.6x faster than a
    # gather, on an H200 within 11% of it.
    table = jnp.concatenate([xpos.T, jnp.reshape(xmat, (-1, 9)).T, jnp.asarray(spec.geom_size.T),
                             jnp.asarray(spec.geom_rgb.T),
                             jnp.asarray(spec.geom_type, jnp.float32)[None]])
    sel = jnp.zeros(table.shape[:1] + g.shape)
    for k in sorted({int(i) for _, idx in spec.groups for i in idx}):
        sel = jnp.where(g == k, table[:, k:k + 1], sel)
    pos, rot, s, rgb_g = sel[0:3], sel[3:12], sel[12:15], sel[15:18]
    gtype = sel[18].astype(jnp.int32)
    r = lambda i, j: rot[3 * i + j]
    rel = tuple(cam_pos[i] + tt * dirs[i] - pos[i] for i in range(3))
    p = tuple(sum(rel[i] * r(i, j) for i in range(3)) for j in range(3))   # R^T (x - pos)
    n = (jnp.zeros_like(tt),) * 2 + (jnp.ones_like(tt),)          # plane; background (masked)
    for gt, _ in spec.groups:                                     # only types in the scene
        if gt != PLANE:
            n = tuple(jnp.where(gtype == gt, a, b) for a, b in zip(_normal(gt, p, s), n))
    # Light and view direction into the local frame too: 6 dot products instead of rotating n.
    light = tuple(float(x) for x in spec.light_dir)
    lt = tuple(sum(light[i] * r(i, j) for i in range(3)) for j in range(3))
    dl = tuple(sum(dirs[i] * r(i, j) for i in range(3)) for j in range(3))
    # A ray starting inside a geom sees its inner side lit as if it faced the camera, not black.
    n_dot_l = jnp.where(_dot(n, dl) > 0, -1.0, 1.0) * _dot(n, lt)
    lam = jnp.maximum(n_dot_l * jax.lax.rsqrt(jnp.maximum(_dot(n, n), 1e-20)), 0.0)
    rgb = rgb_g * (spec.ambient + spec.diffuse * lam)
    return jnp.where(hit, rgb, jnp.asarray(spec.background)[:, None])


def _render_env(spec: RenderSpec, xpos, xmat, cam_pos, cam_mat):
    """Renders one env: xpos [G, 3], xmat [G, 3, 3] or [G, 9], cam_pos [3], cam_mat [3, 3] or [9].

    Returns rgb [3, P] in [0, 1], depth [P] and geom ids [P].
    """
    xmat = jnp.reshape(xmat, (-1, 3, 3))
    cam_mat = jnp.reshape(cam_mat, (3, 3))
    rays = jnp.asarray(spec.ray_dirs.T)                           # [3, P], camera frame
    t, geom = _trace_env(spec, xpos, xmat, cam_pos, cam_mat, rays,
                         jnp.asarray(spec.t_near), jnp.asarray(spec.t_far))
    dirs = tuple(cam_mat[i] @ rays for i in range(3))             # world rays, components [P]
    return _shade_env(spec, xpos, xmat, cam_pos, dirs, t, geom), t, geom


def _render_planar(spec: RenderSpec, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """`render_rays` with color planes first: rgb [B, 3, P], depth [B, P], geom [B, P]."""
    one = lambda args: _render_env(spec, *args)
    args = (geom_xpos, geom_xmat, cam_xpos, cam_xmat)
    if spec.batch_chunk is None or spec.batch_chunk >= geom_xpos.shape[0]:
        return jax.vmap(one)(args)
    # Chunks of envs one after another, each vmapped: memory O(chunk * P * G), not O(B * P * G).
    return jax.lax.map(one, args, batch_size=spec.batch_chunk)


def render_rays(spec: RenderSpec, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """Traces and shades all pixels of all envs.

    Args:
      spec: from `make_spec`.
      geom_xpos: [B, G, 3] geom positions (world).
      geom_xmat: [B, G, 3, 3] or [B, G, 9] geom rotation matrices (world, row-major like MuJoCo).
      cam_xpos: [B, 3] camera position; cam_xmat: [B, 3, 3] or [B, 9] camera rotation.
    Returns:
      rgb float32 [B, P, 3] in [0, 1], depth float32 [B, P] (ray length; inf for background),
      geom int32 [B, P] (-1 for background), with P = H*W in row-major image order.
    """
    rgb, t, geom = _render_planar(spec, geom_xpos, geom_xmat, cam_xpos, cam_xmat)
    return jnp.swapaxes(rgb, 1, 2), t, geom


def render(spec: RenderSpec, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    """Renders a batch of envs from the spec's camera.

    Args: as `render_rays` (geom_xpos [B, G, 3], geom_xmat [B, G, 3, 3], cam_xpos [B, 3],
      cam_xmat [B, 3, 3]).
    Returns:
      images uint8 [B, H, W, 3] and geom-id map int32 [B, H, W] (-1 for background).
    """
    rgb, _, geom = _render_planar(spec, geom_xpos, geom_xmat, cam_xpos, cam_xmat)
    shape = (geom_xpos.shape[0], spec.height, spec.width)
    # Quantise while planar, then interleave the (4x smaller) uint8 channels.
    img = jnp.clip(jnp.floor(rgb * 255.0 + 0.5), 0, 255).astype(jnp.uint8)
    return jnp.moveaxis(img, 1, -1).reshape(shape + (3,)), geom.reshape(shape)


def render_data(spec: RenderSpec, data):
    """`render` on a batched `mjx.Data` (or anything with its geom_x*/cam_x* fields, leading [B]).

    Returns images uint8 [B, H, W, 3] and geom ids int32 [B, H, W].
    """
    return render(spec, data.geom_xpos, data.geom_xmat,
                  data.cam_xpos[:, spec.camera], data.cam_xmat[:, spec.camera])
