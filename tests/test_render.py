"""Renderer checks against independent references: MuJoCo's C ray caster
(``mj_multiRay``: geom id, distance and normal per pixel), analytic Lambert
shading in numpy, and the renderer's own unbatched path.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from rlvlmf_jax.render import RenderConfig, Renderer

CARTPOLE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <material name="floor" rgba="0.8 0.82 0.85 1"/>
    <material name="cart" rgba="0.1 0.1 0.1 1"/>
    <material name="pole" rgba="0.55 0.33 0.15 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" material="floor"/>
    <geom name="rail" type="capsule" fromto="-2.4 0.12 1 2.4 0.12 1" size="0.025"/>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <geom name="cart" type="box" size="0.25 0.12 0.12" material="cart"/>
      <camera name="track" mode="track" pos="0 -4.2 0.45" xyaxes="1 0 0 0 0.05 1" fovy="40"/>
      <body name="pole" pos="0 -0.16 0">
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.04" material="pole"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

# Every primitive at an odd pose, a finite plane, a free body (cylinder + box) to
# move, a sphere in group 2 for the hidden-group tests. {asset} and {mat} switch
# materials on or off; {extra} adds a mesh to the material-free variant.
PRIMITIVES = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  {asset}
  <worldbody>
    <geom name="floor" type="plane" size="2.5 2 0.1" rgba="0.7 0.7 0.7 1" {mat}/>
    <geom name="sphere" type="sphere" size="0.3" pos="-1.1 0 0.5" rgba="0.8 0.2 0.2 1"/>
    <geom name="capsule" type="capsule" size="0.15 0.3" pos="-0.4 0.6 0.6" euler="30 60 0"
          rgba="0.2 0.8 0.2 1" {mat}/>
    <geom name="ellipsoid" type="ellipsoid" size="0.4 0.2 0.25" pos="0.45 -0.4 0.5"
          euler="0 45 20" rgba="0.2 0.2 0.8 1"/>
    <geom name="cylinder" type="cylinder" size="0.2 0.35" pos="1.3 0.3 0.6" euler="70 10 30"
          rgba="0.8 0.8 0.2 1"/>
    <geom name="box" type="box" size="0.3 0.15 0.2" pos="0.3 0.9 0.3" euler="15 25 35"
          rgba="0.8 0.2 0.8 1"/>
    <geom name="ghost" type="box" size="0.2 0.2 0.2" pos="0 -1 0.3" rgba="1 1 1 0"/>
    <geom name="hidden" type="sphere" size="0.35" pos="-0.2 -0.9 0.5" group="2"
          rgba="0.2 0.8 0.8 1"/>
    {extra}
    <body name="free" pos="0.2 0.2 1.3">
      <freejoint/>
      <geom name="free_cyl" type="cylinder" size="0.12 0.3" euler="90 0 0" rgba="0.9 0.5 0.1 1"/>
      <geom name="free_box" type="box" size="0.1 0.1 0.1" pos="0 0 0.2" rgba="0.1 0.5 0.9 1"/>
    </body>
    <camera name="cam" pos="0.3 -3.6 2.6" xyaxes="1 0 0 0 0.6 0.8" fovy="50"/>
  </worldbody>
</mujoco>
"""
MATERIALS = dict(asset='<asset><material name="m" rgba="0.6 0.4 0.3 1"/></asset>', mat='material="m"', extra="")
MESH = '<geom name="tet" type="mesh" mesh="tet" pos="-1.6 -0.8 0.3" rgba="0.5 0.9 0.5 1"/>'
NO_MATERIALS = dict(
    asset='<asset><mesh name="tet" vertex="0 0 0  0.5 0 0  0 0.5 0  0 0 0.5"/></asset>',
    mat="", extra=MESH,
)
FREE_QPOS = np.array([0.25, 0.1, 1.2, 0.9, 0.3, -0.2, 0.25])
PRIMITIVE_TYPES = {int(t) for t in (0, 2, 3, 4, 5, 6)}  # plane .. box, mjtGeom values


def _model(xml: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(xml)


def _prims(materials: bool = True) -> mujoco.MjModel:
    return _model(PRIMITIVES.format(**(MATERIALS if materials else NO_MATERIALS)))


def _data(m: mujoco.MjModel, qpos) -> tuple[mjx.Data, mujoco.MjData]:
    """The same state as C data (after ``mj_forward``) and as mjx data copied from it.

    Copying C's poses (``mjx.put_data``) keeps the tests fast; one test checks that
    poses from ``mjx.kinematics`` + ``mjx.camlight`` give the same pictures.
    """
    md = mujoco.MjData(m)
    md.qpos[:] = qpos
    mujoco.mj_forward(m, md)
    return mjx.put_data(m, md), md


def _mjx_data(m: mujoco.MjModel, qpos: jax.Array) -> mjx.Data:
    """What a task does: kinematics and camlight on device (vmappable)."""
    mx = mjx.put_model(m)
    d = mjx.make_data(mx).replace(qpos=qpos)
    return mjx.camlight(mx, mjx.kinematics(mx, d))


def _c_cast(m, md, r: Renderer, d: mjx.Data, geomgroup=None):
    """MuJoCo C's geom id, distance and normal for the renderer's own camera rays
    (with the renderer's geom group mask unless ``geomgroup`` is given)."""
    origin, dirs = (np.asarray(x, np.float64) for x in r.rays(d))
    n = dirs.shape[0] * dirs.shape[1]
    gid, dist, nrm = np.zeros(n, np.int32), np.zeros(n), np.zeros(3 * n)
    group = np.asarray(r.geomgroup if geomgroup is None else geomgroup, np.uint8)
    mujoco.mj_multiRay(m, md, origin, dirs.reshape(-1), group, 1, -1, gid, dist, nrm, n, mujoco.mjMAXVAL)
    shape = dirs.shape[:2]
    return gid.reshape(shape), dist.reshape(shape), nrm.reshape(shape + (3,))


@pytest.mark.parametrize(
    "scene", ["cartpole", "primitives", "primitives_no_material"]
)
def test_matches_mujoco_c_ray_caster(scene):
    """Geom id per pixel, depth and normals agree with ``mj_multiRay``."""
    if scene == "cartpole":
        m, qpos, cam, size = _model(CARTPOLE), [0.3, 0.5], "track", (48, 40)
    else:
        m, qpos, cam, size = _prims(scene == "primitives"), FREE_QPOS, "cam", (64, 48)
    d, md = _data(m, qpos)
    r = Renderer(m, width=size[0], height=size[1], camera=cam, shadows=False)
    img, normals = jax.jit(lambda x: (r.render(x), r.normals(x)))(d)  # one compile
    assert img.rgb.shape == (size[1], size[0], 3) and img.rgb.dtype == jnp.uint8
    seg, depth = np.asarray(img.segmentation), np.asarray(img.depth)
    c_gid, c_dist, c_nrm = _c_cast(m, md, r, d)
    agree = seg == c_gid
    print(f"{scene}: geom id agreement {agree.mean():.4f}")
    assert agree.mean() >= 0.99
    hit = agree & (seg >= 0)
    np.testing.assert_allclose(depth[hit], c_dist[hit], rtol=1e-4, atol=1e-4)
    assert np.all(np.isinf(depth[seg < 0]))
    hit &= m.geom_type[np.maximum(seg, 0)] != mujoco.mjtGeom.mjGEOM_MESH  # no mesh normals
    cos = (np.asarray(normals)[hit] * c_nrm[hit]).sum(-1)  # both face the camera
    print(f"{scene}: normals within 2.6 deg on {np.mean(cos > 0.999):.4f} of hit pixels")
    assert np.mean(cos > 0.999) >= 0.99, np.sort(cos)[:10]
    if scene != "cartpole":  # the scene really shows every primitive (and the mesh)
        seen = set(m.geom_type[np.unique(seg[seg >= 0])].tolist())
        assert PRIMITIVE_TYPES <= seen
        if scene == "primitives_no_material":
            assert m.nmat == 0 and int(mujoco.mjtGeom.mjGEOM_MESH) in seen
        ghost = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ghost")
        assert not np.any(seg == ghost)  # alpha 0: invisible


def test_hidden_group_not_drawn_and_casts_no_shadow():
    """A hidden geom is absent from every output; what was behind it shows instead."""
    m = _prims()
    d, md = _data(m, FREE_QPOS)
    hid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "hidden")
    hidden = Renderer(m, width=48, height=40, camera="cam", hidden_groups=(2,), shadows=True)
    img = hidden.render(d)
    seg = np.asarray(img.segmentation)
    c_gid, _, _ = _c_cast(m, md, hidden, d)  # C, group 2 masked out too
    c_all, _, _ = _c_cast(m, md, hidden, d, geomgroup=(1,) * 6)  # what shows with group 2
    was = c_all == hid
    assert was.sum() > 20 and not np.any(seg == hid)
    assert np.all(seg[was] == c_gid[was]) and np.all(seg[was] >= 0)
    # The same picture, shadows included, as a model where that geom does not exist.
    m_gone = _prims()
    m_gone.geom_rgba[hid, 3] = 0.0
    gone = Renderer(m_gone, width=48, height=40, camera="cam", shadows=True)
    np.testing.assert_array_equal(np.asarray(gone.render(d).rgb), np.asarray(img.rgb))


SPHERE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <body pos="0 0 0"><freejoint/><geom type="sphere" size="0.5" rgba="0.9 0.6 0.3 1"/></body>
    <camera name="cam" pos="0 -3 0" xyaxes="1 0 0 0 0 1" fovy="30"/>
  </worldbody>
</mujoco>
"""


def test_lambert_shading_and_background_match_numpy():
    """Sphere pixels equal base * (ambient + diffuse * max(n.l, 0)) from the hit point;
    background pixels have the background colour and infinite depth."""
    m = _model(SPHERE)
    d, _ = _data(m, [0, 0, 0, 1, 0, 0, 0])
    light = np.array([0.6, -0.5, 0.6])
    bg = (0.1, 0.25, 0.9)
    r = Renderer(m, width=40, height=40, camera="cam", shadows=False, specular=0.0,
                 light_dir=tuple(light), ambient=0.2, diffuse=0.8, background=bg)
    img = r.render(d)
    seg, depth, rgb = (np.asarray(x) for x in (img.segmentation, img.depth, img.rgb))
    on = seg == 0
    origin, dirs = (np.asarray(x) for x in r.rays(d))
    n = origin + depth[on][:, None] * dirs[on]  # centre at 0, radius 0.5
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n_dot_l = np.maximum(n @ (light / np.linalg.norm(light)), 0.0)
    want = np.array([0.9, 0.6, 0.3]) * (0.2 + 0.8 * n_dot_l[:, None])
    got = rgb[on].astype(np.float64) / 255.0
    assert on.sum() > 200
    np.testing.assert_allclose(got, want, atol=1.01 / 255)
    assert np.corrcoef(got[:, 0], n_dot_l)[0, 1] > 0.9
    off = seg < 0
    assert off.sum() > 100
    assert np.all(rgb[off] == np.round(np.asarray(bg) * 255).astype(np.uint8))
    assert np.all(np.isinf(depth[off]))


SHADOW = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" rgba="0.8 0.8 0.8 1"/>
    <body pos="0 0 1"><freejoint/><geom name="box" type="box" size="0.4 0.4 0.1" rgba="0.3 0.3 0.9 1"/></body>
    <camera name="cam" pos="0 -3 3" xyaxes="1 0 0 0 0.6 0.8" fovy="60"/>
  </worldbody>
</mujoco>
"""


def test_shadows_darken_the_floor_under_a_box():
    """With the light straight above, floor points under the box get ambient only."""
    m = _model(SHADOW)
    d, _ = _data(m, [0, 0, 1, 1, 0, 0, 0])
    kw = dict(width=48, height=48, camera="cam", light_dir=(0.0, 0.0, 1.0), specular=0.0)
    lit_img = Renderer(m, shadows=False, **kw).render(d)
    r = Renderer(m, shadows=True, **kw)
    img = r.render(d)
    floor = np.asarray(img.segmentation) == 0
    origin, dirs = (np.asarray(x) for x in r.rays(d))
    hit = origin + np.asarray(img.depth)[..., None] * dirs
    under = floor & np.all(np.abs(hit[..., :2]) < 0.38, axis=-1)
    away = floor & np.any(np.abs(hit[..., :2]) > 0.42, axis=-1)
    rgb, rgb_lit = np.asarray(img.rgb).astype(int), np.asarray(lit_img.rgb).astype(int)
    assert under.sum() > 20
    ambient_only = round(0.8 * RenderConfig().ambient * 255)
    assert np.all(np.abs(rgb[under] - ambient_only) <= 1)
    assert np.all(rgb_lit[under] > rgb[under] + 50)
    np.testing.assert_array_equal(rgb[away], rgb_lit[away])
    assert rgb[floor].mean() < rgb_lit[floor].mean()


def test_batch_equals_single_calls_without_retrace():
    """render_batch == vmap(render) == single renders; a second batch reuses the compile.

    The batch's poses come from ``mjx.kinematics`` + ``mjx.camlight`` (the tasks'
    path), the single frames' from MuJoCo C: the pictures must be the same.
    """
    m = _model(SHADOW)
    r = Renderer(m, width=32, height=24, camera="cam")
    qs = np.stack([[0.3 * i, 0.1, 1.0 + 0.2 * i, 1.0, 0.1 * i, 0.2, 0.0] for i in range(3)])
    qs[:, 3:] /= np.linalg.norm(qs[:, 3:], axis=1, keepdims=True)
    batch = jax.jit(jax.vmap(lambda q: _mjx_data(m, q)))(jnp.asarray(qs, jnp.float32))

    @functools.partial(jax.jit, static_argnums=0)  # the renderer as a static argument
    @chex.assert_max_traces(n=1)
    def run(rr, b):
        return jax.vmap(rr.render)(b)

    out = run(r, batch)
    assert out.rgb.shape == (3, 24, 32, 3)
    for a, b in zip(r.render_batch(batch), out):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for i, q in enumerate(qs):
        one = r.render(_data(m, q)[0])
        agree = np.asarray(one.segmentation) == np.asarray(out.segmentation[i])
        assert agree.mean() > 0.99  # float32 kinematics vs float64 C poses
        diff = np.abs(np.asarray(one.rgb, int) - np.asarray(out.rgb[i], int))
        assert np.median(diff) == 0
    assert not np.array_equal(np.asarray(out.rgb[0]), np.asarray(out.rgb[2]))
    run(r, jax.tree.map(lambda x: x[::-1], batch))  # new values, same shapes: no retrace


def test_unrolled_driver_matches_grouped_and_mujoco():
    """The GPU default driver (geoms unrolled into one kernel) draws what the CPU
    default (geoms grouped by type) draws, and agrees with ``mj_multiRay``.

    Equal colours with the same light mean equal normals, base colours and shadows."""
    m = _model(CARTPOLE)
    d, md = _data(m, [-0.4, 0.7])
    kw = dict(width=40, height=32, camera="track", shadows=True)
    grouped = Renderer(m, unroll=False, **kw).render(d)
    r = Renderer(m, unroll=True, **kw)
    img = r.render(d)
    c_gid, c_dist, _ = _c_cast(m, md, r, d)
    seg = np.asarray(img.segmentation)
    assert np.mean(seg == c_gid) >= 0.99
    np.testing.assert_array_equal(seg, np.asarray(grouped.segmentation))
    hit = (seg == c_gid) & (seg >= 0)
    np.testing.assert_allclose(np.asarray(img.depth)[hit], c_dist[hit], rtol=1e-4, atol=1e-4)
    diff = np.abs(np.asarray(img.rgb, int) - np.asarray(grouped.rgb, int))
    assert np.mean(diff <= 1) > 0.99


def test_bad_arguments_are_refused():
    m = _model(SPHERE)
    with pytest.raises(ValueError):
        Renderer(m, camera="nope")
    with pytest.raises(ValueError):
        Renderer(m, camera="cam", hidden_groups=(7,))
    com = _model(COPLANAR.replace('<camera name="top"', '<camera name="top" mode="trackcom"'))
    with pytest.raises(NotImplementedError, match="camera mode trackcom is not supported"):
        Renderer(com, camera="top")


COPLANAR = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="tile" type="box" size="0.5 0.5 0.1" pos="0 0 -0.1" rgba="0.9 0.1 0.1 1"/>
    <geom name="floor" type="plane" size="0 0 1" rgba="0.7 0.7 0.7 1"/>
    <camera name="top" pos="0 0 3" xyaxes="1 0 0 0 1 0" fovy="40"/>
  </worldbody>
</mujoco>
"""


def test_a_tie_goes_to_the_lower_geom_id_in_both_drivers():
    """The tile's top face lies in the floor's plane, so both are hit at the same
    float32 distance: both drivers draw the tile (geom 0), the lower id, as
    ``mj_ray`` breaks ties, not whichever primitive type they group first. (MuJoCo's
    float64 distances differ from ours in the last bits on a few pixels: ties there
    are not exact ones.)"""
    m = _model(COPLANAR)
    d, md = _data(m, [])
    kw = dict(width=16, height=16, camera="top")
    grouped = np.asarray(Renderer(m, unroll=False, **kw).render(d).segmentation)
    unrolled = np.asarray(Renderer(m, unroll=True, **kw).render(d).segmentation)
    c_gid, _, _ = _c_cast(m, md, Renderer(m, **kw), d)
    np.testing.assert_array_equal(grouped, unrolled)
    assert grouped[8, 8] == unrolled[8, 8] == c_gid[8, 8] == 0
    assert np.mean(grouped == c_gid) > 0.9


def test_an_episode_rendered_a_few_steps_per_call_equals_one_call():
    """``render_over_time`` (GIFs of whole episodes: one call for all of a long episode's
    frames needs GBs) gives the frames of one ``task.render`` call, also when the
    episode's length is no multiple of the steps per call."""
    from rlvlmf_jax import envs
    from rlvlmf_jax.run import rollouts

    task = envs.make("cartpole")
    frames = rollouts.random_rollout_frames(task, 0, 6)  # [7, ...]
    pairs = jax.tree.map(lambda x: jnp.stack([x, x[::-1]], axis=1), frames)  # [7, 2, ...]
    whole = np.asarray(task.render(pairs, 16))
    blocks = np.asarray(rollouts.render_over_time(task, pairs, 16, per_step=2,
                                                  frames_per_call=6))  # 3 steps a call
    assert blocks.shape == whole.shape == (7, 2, 16, 16, 3)
    np.testing.assert_array_equal(blocks, whole)
    assert np.any(whole[0] != whole[-1])  # the pole moved: the frames are not all alike
