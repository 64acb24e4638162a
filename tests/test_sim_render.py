"""Tests of sim_mjx.render: the JAX ray-cast renderer against MuJoCo's OpenGL segmentation."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sim_mjx import render

# Scene of every supported primitive. Collisions are off: only kinematics is needed, and MJX's JAX
# backend lacks some primitive pairs (cylinder-box).
SCENE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="wood" rgba=".6 .4 .2 1"/></asset>
  <worldbody>
    <light pos="0 0 3"/>
    <geom name="floor" type="plane" size="0 0 .1" rgba=".3 .3 .35 1"/>
    <geom name="table" type="box" size=".4 .3 .02" pos="0 0 .4" material="wood"/>
    <geom name="mat" type="plane" size=".06 .05 .01" pos="-.25 .1 .421" rgba="0 1 1 1"/>
    <geom name="ghost" type="sphere" size=".1" pos="0 0 .6" rgba="1 1 1 0"/>
    <geom name="collider" type="box" size=".1 .1 .1" pos="0 0 .6" group="3"/>
    <body pos=".1 0 .5"><freejoint/>
      <geom name="box" type="box" size=".04 .03 .05" rgba="1 0 0 1"/></body>
    <body pos="-.1 .1 .5"><freejoint/>
      <geom name="ball" type="sphere" size=".04" rgba="0 1 0 1"/></body>
    <body pos="0 -.1 .5"><freejoint/>
      <geom name="pill" type="capsule" size=".02 .05" rgba="0 0 1 1"/></body>
    <body pos=".2 .15 .5"><freejoint/>
      <geom name="can" type="cylinder" size=".03 .04" rgba="1 1 0 1"/></body>
    <body pos="-.2 -.15 .5"><freejoint/>
      <geom name="egg" type="ellipsoid" size=".05 .03 .02" rgba="1 0 1 1"/></body>
    <camera name="shoulder" pos=".6 -.6 1" xyaxes="1 1 0 -.4 .4 .8" fovy="50"/>
    <camera name="up" pos=".4 0 .2" xyaxes="1 0 0 0 -1 0" fovy="90"/>
  </worldbody>
</mujoco>
"""
N_FREE = 5

# Renders MuJoCo's segmentation in a child process: MUJOCO_GL is read once, when mujoco is first
# imported, so it cannot be chosen here after other tests imported mujoco; a child also keeps a
# crashing GL driver away from pytest.
GL_CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    import mujoco
    xml, qpos, out, cam, sizes = sys.argv[1:6]
    m = mujoco.MjModel.from_xml_path(xml)
    d = mujoco.MjData(m)
    res = {}
    for hw in sizes.split(","):
        h, w = map(int, hw.split("x"))
        r = mujoco.Renderer(m, h, w)
        r.enable_segmentation_rendering()
        segs = []
        for q in np.load(qpos):
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera=cam)
            s = r.render()
            segs.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
        r.close()
        res[hw] = np.stack(segs).astype(np.int32)
    np.savez(out, **res)
""")


def gl_segmentation(tmp_path, xml, qpos, camera, sizes):
    """MuJoCo's segmentation {"HxW": int32 [B, H, W]} via the first GL backend that works."""
    (tmp_path / "scene.xml").write_text(xml)
    np.save(tmp_path / "qpos.npy", qpos)
    # osmesa first: it is what CI installs (Debian's libosmesa6); egl serves machines with a driver.
    backends = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["osmesa", "egl"]
    errors = []
    for backend in backends:
        env = dict(os.environ, MUJOCO_GL=backend)
        out = tmp_path / f"seg_{backend}.npz"
        try:
            proc = subprocess.run(
                [sys.executable, "-c", GL_CHILD, str(tmp_path / "scene.xml"),
                 str(tmp_path / "qpos.npy"), str(out), camera, ",".join(sizes)],
                env=env, capture_output=True, text=True, timeout=60)
        except subprocess.TimeoutExpired:
            errors.append(f"{backend}: timed out")
            continue
        if proc.returncode == 0:
            with np.load(out) as f:
                return dict(f)
        errors.append(f"{backend}: {proc.stderr.strip().splitlines()[-1:]}")
    pytest.skip(f"no OpenGL backend for mujoco.Renderer ({'; '.join(errors)}); "
                "install libosmesa6 or an EGL driver")


def random_qpos(model, batch, seed):
    """[B, nq] poses: each free body moved a few cm and turned at random."""
    rng = np.random.default_rng(seed)
    q = np.tile(model.qpos0, (batch, 1))
    for j in range(N_FREE):
        q[:, 7 * j:7 * j + 3] += rng.uniform(-0.06, 0.06, (batch, 3))
        quat = rng.normal(size=(batch, 4))
        q[:, 7 * j + 3:7 * j + 7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return q


def mjx_data(model, qpos):
    """Batched mjx.Data after kinematics (geom and camera poses) for qpos [B, nq]."""
    mx = mjx.put_model(model)

    def one(q):
        d = mjx.make_data(mx).replace(qpos=q)
        return mjx.camlight(mx, mjx.kinematics(mx, d))

    return jax.jit(jax.vmap(one))(jnp.asarray(qpos, jnp.float32))


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    qpos = random_qpos(model, 3, seed=0)
    return model, qpos, mjx_data(model, qpos)


render_jit = jax.jit(render.render_data, static_argnums=0)
render_poses = jax.jit(render.render, static_argnums=0)
render_rays = jax.jit(render.render_rays, static_argnums=0)


def test_geom_ids_match_mujoco_segmentation(scene, tmp_path):
    model, qpos, data = scene
    sizes = ["64x64", "96x128"]  # square, and wider than tall (horizontal fov from aspect)
    ref = gl_segmentation(tmp_path, SCENE, qpos, "shoulder", sizes)
    for hw in sizes:
        h, w = map(int, hw.split("x"))
        _, seg = render_jit(render.make_spec(model, "shoulder", h, w), data)
        seg = np.asarray(seg)
        for b in range(len(qpos)):
            agree = np.mean(seg[b] == ref[hw][b])
            assert agree >= 0.95, f"{hw} state {b}: {agree:.3f} of pixels agree"
        # Every free body is in view in these states, so each must have been drawn.
        for name in ("box", "ball", "pill", "can", "egg", "table", "mat"):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
            assert (seg == gid).any(), name


def test_shapes_dtypes_determinism_and_chunking(scene):
    model, _, data = scene
    spec = render.make_spec(model, "shoulder", 32, 48)
    rgb, seg = render_jit(spec, data)
    assert rgb.shape == (3, 32, 48, 3) and rgb.dtype == jnp.uint8
    assert seg.shape == (3, 32, 48) and seg.dtype == jnp.int32
    rgb2, seg2 = render_jit(spec, data)
    np.testing.assert_array_equal(rgb, rgb2)
    np.testing.assert_array_equal(seg, seg2)
    assert (np.asarray(seg[0]) != np.asarray(seg[1])).any()  # different states, different images
    # Rendering envs in chunks (2 + a remainder of 1) reproduces the whole-batch render. (Not
    # bit-equal by contract: another batch size may compile to other float rounding.)
    chunked = render.make_spec(model, "shoulder", 32, 48, batch_chunk=2)
    rgb3, seg3 = map(np.asarray, render_jit(chunked, data))
    assert np.mean(seg3 == np.asarray(seg)) > 0.999
    assert np.mean(np.abs(rgb3.astype(int) - np.asarray(rgb, int)) <= 1) > 0.999


def test_background_and_one_sided_plane(scene):
    model, _, data = scene
    # The "up" camera sits above the floor under the table's edge: it sees the underside and,
    # around it, nothing (the floor plane is behind it and is one-sided anyway).
    spec = render.make_spec(model, "up", 32, 32, background=(0.2, 0.4, 0.6))
    rgb, seg = map(np.asarray, render_jit(spec, data))
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert set(np.unique(seg)) == {-1, table}
    assert (rgb[seg == -1] == np.array([51, 102, 153], np.uint8)).all()
    # Looking straight up from below a lone floor: all background.
    below = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="1 1 .1"/>'
        '<camera name="c" pos="0 0 -1" xyaxes="1 0 0 0 1 0"/></worldbody></mujoco>')
    d = mujoco.MjData(below)
    mujoco.mj_forward(below, d)
    _, seg = render_poses(render.make_spec(below, "c", 16, 16), d.geom_xpos[None],
                           d.geom_xmat[None], d.cam_xpos[None, 0], d.cam_xmat[None, 0])
    assert (np.asarray(seg) == -1).all()


def test_sphere_covers_analytic_disk():
    r, dist, fovy, size = 0.2, 2.0, 45.0, 128
    model = mujoco.MjModel.from_xml_string(f"""
        <mujoco><worldbody>
          <geom type="sphere" size="{r}" rgba="1 .5 0 1"/>
          <camera name="c" pos="0 0 {dist}" fovy="{fovy}"/>
        </worldbody></mujoco>""")
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    spec = render.make_spec(model, "c", size, size)
    args = (d.geom_xpos[None], d.geom_xmat[None], d.cam_xpos[None, 0], d.cam_xmat[None, 0])
    rgb, seg = map(np.asarray, render_poses(spec, *args))
    # The silhouette of a sphere on the optical axis is a disk of angular radius asin(r / dist).
    radius_px = np.tan(np.arcsin(r / dist)) / np.tan(np.deg2rad(fovy) / 2) * size / 2
    area = (seg == 0).sum()
    assert abs(area / (np.pi * radius_px ** 2) - 1) < 0.03, (area, np.pi * radius_px ** 2)
    # Centred: the disk's centroid is the image centre.
    ys, xs = np.nonzero(seg[0] == 0)
    assert abs(ys.mean() - (size - 1) / 2) < 0.5 and abs(xs.mean() - (size - 1) / 2) < 0.5
    # Depth next to the axis is the distance to the front of the sphere.
    _, depth, _ = render_rays(spec, *args)
    centre = (size // 2) * size + size // 2
    assert abs(float(depth[0, centre]) - (dist - r)) < 1e-3
    # Shading scales the geom color: red is twice green, no blue, lit side brighter.
    px = rgb[0][seg[0] == 0].astype(int)
    assert (px[:, 2] == 0).all() and (np.abs(px[:, 0] - 2 * px[:, 1]) <= 2).all()
    assert px[:, 0].max() > 1.5 * px[:, 0].min()


def test_visibility_rules_and_unsupported_geoms():
    model = mujoco.MjModel.from_xml_string(SCENE)
    gid = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    drawn = lambda spec: {int(i) for _, idx in spec.groups for i in idx}
    spec = render.make_spec(model, "shoulder")
    assert gid("ghost") not in drawn(spec) and gid("collider") not in drawn(spec)
    assert gid("collider") in drawn(render.make_spec(model, "shoulder", geom_groups=(0, 3)))
    np.testing.assert_allclose(spec.geom_rgb[gid("table")], [0.6, 0.4, 0.2])  # material color
    mesh = mujoco.MjModel.from_xml_string("""
        <mujoco><asset><mesh name="m" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
        <worldbody><geom type="mesh" mesh="m"/><camera name="c"/></worldbody></mujoco>""")
    with pytest.raises(ValueError, match="unsupported"):
        render.make_spec(mesh, "c")
    with pytest.raises(ValueError, match="no camera"):
        render.make_spec(model, "nope")
