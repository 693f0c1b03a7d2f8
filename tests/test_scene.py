"""Scene tests against real MuJoCo: models, geometry queries, events, errors."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from needlesim.errors import ModelError
from needlesim.kinematics import quat_from_euler
from needlesim.scene import MODELS_DIR, Scene, resolve_model_path

ALL_MJCF = sorted(MODELS_DIR.rglob("*.xml"))
SCENES = sorted(MODELS_DIR.glob("scene_*.xml"))
NEEDLE_XML = MODELS_DIR / "needle.xml"


@pytest.fixture(scope="module")
def layered():
    return Scene.from_file(MODELS_DIR / "scene_layered.xml")


@pytest.fixture(scope="module")
def obstacles():
    return Scene.from_file(MODELS_DIR / "scene_obstacles.xml")


def test_models_found():
    # Guards the parametrisation below against silently testing nothing.
    assert {p.name for p in SCENES} >= {
        "scene_homogeneous.xml",
        "scene_layered.xml",
        "scene_obstacles.xml",
    }


@pytest.mark.parametrize("path", ALL_MJCF, ids=lambda p: str(p.relative_to(MODELS_DIR)))
def test_mjcf_compiles_without_warning_and_all_named(path):
    messages = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        m = mujoco.MjModel.from_xml_path(str(path))
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
    finally:
        mujoco.set_mju_user_warning(previous)
    assert messages == []
    assert [d.warning[i].number for i in range(int(mujoco.mjtWarning.mjNWARNING))] == [0] * int(
        mujoco.mjtWarning.mjNWARNING
    )
    for objtype, count, first in (
        (mujoco.mjtObj.mjOBJ_BODY, m.nbody, 1),  # body 0 is the world
        (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom, 0),
        (mujoco.mjtObj.mjOBJ_SITE, m.nsite, 0),
        (mujoco.mjtObj.mjOBJ_CAMERA, m.ncam, 0),
    ):
        unnamed = [i for i in range(first, count) if not mujoco.mj_id2name(m, objtype, i)]
        assert unnamed == [], f"{objtype.name} without a name: {unnamed}"


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.name)
def test_scene_loads_and_tissue_nocollide(path):
    s = Scene.from_file(path)
    # The layers are the geoms named tissue_<layer> (models/README.md), in model order,
    # each with its curvature in user[0]: read from the compiled model directly.
    m = mujoco.MjModel.from_xml_path(str(path))
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
    tissue = [g for g, n in enumerate(names) if n.startswith("tissue_")]
    assert tissue, "a scene without tissue"
    assert s.layer_names == [names[g][len("tissue_") :] for g in tissue]
    np.testing.assert_array_equal(s.layer_kappa, m.geom_user[tissue, 0])
    assert np.all(s.layer_kappa > 0)
    assert {"imaging_yz", "imaging_xz"} <= set(s.camera_names)
    m = s.model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)


def test_set_tip_pose_updates_site_and_quat(layered):
    # Rx(0.3) Ry(0.2) Rz(-0.4): any non-trivial rotation, built as a matrix here.
    a, b, g = 0.3, 0.2, -0.4
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    R = Rx @ Ry @ Rz
    # The scene takes the unit quaternion (w, x, y, z), as the kinematics carries it;
    # MuJoCo's own matrix-to-quaternion conversion is the independent reference for it.
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, R.ravel())
    q_kin = quat_from_euler(a, b, g)[0]
    # The same rotation (up to the sign of q): a few ulps of unit-size numbers, 1e-15.
    np.testing.assert_allclose(q_kin * np.sign(q_kin @ quat), quat, atol=1e-15)
    p = np.array([0.01, -0.02, 0.05])
    layered.set_tip_pose(q_kin, p)
    np.testing.assert_array_equal(layered.data.mocap_quat[layered._tip_mocap], q_kin)
    # mj_kinematics turns quat -> mat to double precision; the site sits at the body
    # origin with the body's frame, so it carries p and R exactly up to rounding: 1e-12.
    np.testing.assert_allclose(layered.tip_pos, p, atol=1e-12)
    np.testing.assert_allclose(
        layered.data.site_xmat[layered.tip_site].reshape(3, 3), R, atol=1e-12
    )


def test_set_shaft_follows_path(layered):
    # A quarter circle of radius 0.1 m in the y-z plane, 0.157 m long (16 segments).
    th = np.linspace(0, np.pi / 2, 200)
    path = np.stack([0 * th, -0.1 * (1 - np.cos(th)), 0.005 + 0.1 * np.sin(th)], axis=1)
    layered.set_shaft(path)
    L = layered.shaft_segment_length
    used = layered.data.mocap_pos[layered._shaft_mocap][:, 2] > -0.5
    assert used.sum() == int(np.ceil(0.1 * np.pi / 2 / L))
    # The tip-most segment ends on the tip: centre + L/2 along its axis.
    m0 = layered._shaft_mocap[0]
    zaxis = np.empty(9)
    mujoco.mju_quat2Mat(zaxis, layered.data.mocap_quat[m0])
    end = layered.data.mocap_pos[m0] + 0.5 * L * zaxis.reshape(3, 3)[:, 2]
    np.testing.assert_allclose(end, path[-1], atol=1e-12)
    # Every used segment centre is near the arc: chord sagitta L^2/(8 r) = 0.125 mm, plus
    # the path discretisation; 0.3 mm bounds both. (The last may stick out past the entry.)
    c = layered.data.mocap_pos[layered._shaft_mocap][used][:-1]
    r = np.hypot(c[:, 1] + 0.1, c[:, 2] - 0.005)
    assert np.all(np.abs(r - 0.1) < 3e-4)
    layered.set_shaft(path[:1])  # nothing inserted: all parked
    assert np.all(layered.data.mocap_pos[layered._shaft_mocap][:, 2] == -1.0)


@pytest.mark.parametrize(
    "z, layer",
    [
        (-1e-4, -1),
        (1e-4, 0),  # skin surface z = 0
        (0.003 - 1e-4, 0),
        (0.003 + 1e-4, 1),  # skin / fat
        (0.12 - 1e-4, 1),
        (0.12 + 1e-4, 2),  # fat / muscle
        (0.4 - 1e-4, 2),
        (0.4 + 1e-4, -1),  # bottom of the block
    ],
)
def test_layer_lookup_either_side_of_boundaries(layered, z, layer):
    # 1e-4 m either side: mj_geomDistance is exact for sphere-box to ~1e-15 m.
    assert layered.layer_at([0.0, -0.05, z]) == layer
    k = layered.kappa_at([0.0, -0.05, z])
    if layer < 0:
        assert np.isnan(k)
    else:
        assert k == layered.layer_kappa[layer]
    # The one-pass probe the loop uses says the same (no obstacles, no target here).
    pr = layered.probe([0.0, -0.05, z])
    assert pr.layer == layer and pr.events == (["left_tissue"] if layer < 0 else [])
    np.testing.assert_equal(pr.kappa, k)
    assert pr.target_error is None and pr.clearances.shape == (0,)
    assert layered.layer_kappa.tolist() == [6.0, 6.0, 10.0]


def test_layer_lookup_sides_and_shared_face(layered):
    # Lateral faces x = +-0.1, y = +-0.4.
    assert layered.layer_at([0.1 - 1e-4, 0, 0.2]) == 2
    assert layered.layer_at([0.1 + 1e-4, 0, 0.2]) == -1
    assert layered.layer_at([0, -0.4 - 1e-4, 0.2]) == -1
    # Exactly on the shared fat/muscle face: the last declared layer wins, never -1.
    assert layered.layer_at([0, 0, 0.12]) == 2


def _single_geom_scene(tmp_path, geom_xml: str) -> Scene:
    xml = f"""<mujoco model="probe_test">
  <include file="{NEEDLE_XML}"/>
  <size nuser_geom="1"/>
  <worldbody>
    <geom name="tissue_block" type="box" size="1 1 1" pos="0 0 1" contype="0"
          conaffinity="0" user="5"/>
    {geom_xml}
  </worldbody>
</mujoco>"""
    f = tmp_path / "probe_test.xml"
    f.write_text(xml)
    return Scene.from_file(f)


def test_clearance_sphere_capsule_box_analytic(tmp_path):
    s = _single_geom_scene(
        tmp_path,
        """<geom name="obstacle_ball" type="sphere" size="0.02" pos="0.1 0 0.2"
                 contype="0" conaffinity="0"/>
           <geom name="obstacle_vessel" type="capsule" size="0.003"
                 fromto="-0.1 -0.05 0.2 -0.1 0.05 0.2" contype="0" conaffinity="0"/>
           <geom name="obstacle_bone" type="box" size="0.01 0.02 0.03" pos="0 0.1 0.2"
                 contype="0" conaffinity="0"/>""",
    )
    assert s.obstacle_names == ["ball", "vessel", "bone"]

    def sphere(p):
        return np.linalg.norm(p - [0.1, 0, 0.2]) - 0.02

    def capsule(p):
        a, b = np.array([-0.1, -0.05, 0.2]), np.array([-0.1, 0.05, 0.2])
        t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(p - (a + t * (b - a))) - 0.003

    def box(p):
        q = np.abs(p - [0, 0.1, 0.2]) - [0.01, 0.02, 0.03]
        return np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0.0)

    rng = np.random.default_rng(1)
    pts = np.concatenate(
        [
            rng.uniform([-0.15, -0.1, 0.1], [0.15, 0.15, 0.3], (40, 3)),
            [
                [0.1, 0, 0.19],
                [-0.1, 0.0, 0.2015],
                [0, 0.1, 0.2],
                [0, 0.1, 0.225],
                [0.005, 0.09, 0.2],
            ],
        ]
    )
    for p in pts:
        expected = [sphere(p), capsule(p), box(p)]
        # Native sphere-sphere/capsule/box colliders: exact up to rounding; 1e-9 m.
        np.testing.assert_allclose(s.clearances(p), expected, atol=1e-9, err_msg=str(p))
        # The loop's one-pass probe: the same distances, and a hit exactly where the
        # analytic distance is <= 0 (every point is >= 1.5 mm from every surface, far
        # beyond the 1e-9 m error, so the sign cannot flip; 6 of them are inside).
        pr = s.probe(p)
        np.testing.assert_allclose(pr.clearances, expected, atol=1e-9, err_msg=str(p))
        hits = [f"hit_obstacle:{n}" for n, d in zip(s.obstacle_names, expected, strict=True)
                if d <= 0]  # fmt: skip
        assert pr.events == hits and pr.layer == 0 and pr.kappa == 5.0, str(p)


def test_obstacle_scene_layout(obstacles):
    assert obstacles.obstacle_names == ["vessel", "bone", "organ"]
    np.testing.assert_allclose(obstacles.target_pos, [0, -0.149, 0.246])
    assert obstacles.target_tolerance == 0.003
    # Every obstacle at least 2 cm from the plane x = 0 over the region the needle visits
    # (sampled on the plane; 2e-2 m is the documented margin).
    ys, zs = np.meshgrid(np.linspace(-0.3, 0.3, 61), np.linspace(0.0, 0.35, 36))
    pts = np.stack([0 * ys.ravel(), ys.ravel(), zs.ravel()], axis=1)
    clear = np.array([obstacles.clearances(p) for p in pts])
    assert clear.min() >= 0.02 - 1e-6  # ellipsoid distance via convex solver: 1e-6 m
    assert obstacles.layer_at(obstacles.target_pos) == 0


def test_events_fire_at_the_right_place(obstacles):
    s = obstacles
    assert s.events([0, 0, 0.1]) == []
    assert s.events([0, 0, -1e-4]) == ["left_tissue"]
    assert s.events([0, 0, 0.35 + 1e-4]) == ["left_tissue"]
    # Vessel axis at x = 0.025, radius 3 mm: 0.1 mm inside / outside its surface.
    assert s.events([0.025 - 0.003 + 1e-4, -0.1, 0.12]) == ["hit_obstacle:vessel"]
    assert s.events([0.025 - 0.003 - 1e-4, -0.1, 0.12]) == []
    # Bone near face x = -0.03; organ near face x = -0.03 at its centre's y, z.
    assert s.events([-0.03 - 1e-4, -0.05, 0.1]) == ["hit_obstacle:bone"]
    assert s.events([-0.03 - 1e-4, -0.15, 0.2]) == ["hit_obstacle:organ"]
    assert s.events([-0.03 + 1e-4, -0.15, 0.2]) == []
    t, tol = s.target_pos, s.target_tolerance
    assert s.events(t + [0, 0, tol - 1e-5]) == ["target_reached"]
    assert s.events(t + [0, 0, tol + 1e-5]) == []
    assert s.target_error(t + [0, 0.002, 0]) == pytest.approx(0.002, abs=1e-12)


def test_no_target_scene(layered):
    assert layered.target_pos is None and layered.target_tolerance is None
    assert layered.target_error([0, 0, 0.1]) is None
    assert layered.obstacle_names == [] and layered.clearances([0, 0, 0.1]).shape == (0,)


def _one_line_naming(exc: ModelError, path) -> None:
    msg = str(exc)
    assert "\n" not in msg
    assert msg.startswith(str(path))


def test_missing_model_file(tmp_path):
    path = tmp_path / "nope.xml"
    with pytest.raises(ModelError, match="not found") as ei:
        Scene.from_file(path)
    _one_line_naming(ei.value, path)


def test_malformed_model_file(tmp_path):
    path = tmp_path / "bad.xml"
    path.write_text("<mujoco><worldbody><geom type='box' size='1 1'></worldbody>")
    with pytest.raises(ModelError, match="does not compile") as ei:
        Scene.from_file(path)
    _one_line_naming(ei.value, path)


def test_non_compiling_model_file(tmp_path):
    path = tmp_path / "bad_attr.xml"
    path.write_text(
        "<mujoco><worldbody><geom name='g' type='sphere' size='-1'/></worldbody></mujoco>"
    )
    with pytest.raises(ModelError, match="does not compile") as ei:
        Scene.from_file(path)
    _one_line_naming(ei.value, path)


def test_model_without_needle_or_tissue(tmp_path):
    path = tmp_path / "empty.xml"
    path.write_text("<mujoco><worldbody><geom name='g' size='0.1'/></worldbody></mujoco>")
    with pytest.raises(ModelError, match="needle_tip") as ei:
        Scene.from_file(path)
    _one_line_naming(ei.value, path)
    path = tmp_path / "no_tissue.xml"
    path.write_text(f"<mujoco><include file='{NEEDLE_XML}'/></mujoco>")
    with pytest.raises(ModelError, match="no tissue layer") as ei:
        Scene.from_file(path)
    _one_line_naming(ei.value, path)


def test_mujoco_warning_on_forward_is_an_error(tmp_path):
    # A slide joint whose qpos0 (ref) exceeds mjMAXVAL makes mj_forward warn BADQPOS.
    path = tmp_path / "warns.xml"
    path.write_text(f"""<mujoco><include file='{NEEDLE_XML}'/><size nuser_geom="1"/>
      <worldbody><geom name="tissue_gel" type="box" size="1 1 1" user="5"/>
      <body name="slider"><joint name="slide" type="slide" ref="1e12"/>
      <geom name="slider_geom" size="0.1"/></body></worldbody></mujoco>""")
    with pytest.raises(ModelError, match="warning") as ei:
        Scene.from_file(path)
    _one_line_naming(ei.value, path)


def test_resolve_model_path(tmp_path, monkeypatch):
    assert resolve_model_path("scene_layered.xml") == MODELS_DIR / "scene_layered.xml"
    assert resolve_model_path("models/scene_layered.xml") == MODELS_DIR / "scene_layered.xml"
    local = tmp_path / "mine.xml"
    local.write_text("<mujoco/>")
    scenario = tmp_path / "scenario.toml"
    assert resolve_model_path("mine.xml", scenario_file=scenario) == local
    with pytest.raises(ModelError, match="not found"):
        resolve_model_path("nope.xml", scenario_file=scenario)
    assert resolve_model_path(local) == local  # an absolute path is used as is
    # The bundled folder does not depend on the working directory, and a relative name
    # is not looked up there.
    monkeypatch.chdir(tmp_path)
    assert resolve_model_path("scene_layered.xml") == MODELS_DIR / "scene_layered.xml"
    assert (MODELS_DIR / "scene_layered.xml").is_file() and MODELS_DIR.is_absolute()
    with pytest.raises(ModelError, match="not found"):
        resolve_model_path("mine.xml")


def _reference_run(kappa, x0, beta0, lam, length=0.4, dl=1e-3):
    """Full SE(3) needle under the baseline controller (model.md sections 1-2), true kappa.

    Exact SE(3) exponential per step (scipy.linalg.expm of the 4x4 twist); this is the run
    documented in models/README.md that placed the obstacle scene's target.
    """
    from scipy.linalg import expm

    c, s_ = np.cos(beta0), np.sin(beta0)
    G = np.eye(4)
    G[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]  # Ry(beta0)
    G[:3, 3] = [x0, 0, 0.005]
    k1, k2, k3 = lam**3, 3 * lam**2, 3 * lam
    out = [G[:3, 3].copy()]
    for _ in range(int(round(length / dl))):
        R, p = G[:3, :3], G[:3, 3]
        beta, gamma = np.arcsin(R[0, 2]), np.arctan2(-R[0, 1], R[0, 0])
        w = (p[0], np.sin(beta), kappa * np.cos(beta) * np.sin(gamma))
        v = -k1 * w[0] - k2 * w[1] - k3 * w[2]
        u = (v + kappa**2 * np.sin(beta)) / (kappa * np.cos(beta) * np.cos(gamma))
        T = np.zeros((4, 4))
        T[:3, :3] = [[0, -u, 0], [u, 0, -kappa], [0, kappa, 0]]  # hat(kappa e1 + u e3)
        T[2, 3] = 1.0
        G = G @ expm(T * dl)
        out.append(G[:3, 3].copy())
    return np.array(out)


def test_obstacle_scene_reference_run_reaches_target_first(obstacles):
    P = _reference_run(obstacles.layer_kappa[0], 0.003, 0.15, 20.0)
    first = next((k for k, p in enumerate(P) if obstacles.events(p)), None)
    assert first is not None
    assert obstacles.events(P[first]) == ["target_reached"]
    # Reached near l = 0.30 m (README); 1 cm of slack in insertion length.
    assert abs(first * 1e-3 - 0.30) < 0.01
    assert min(obstacles.clearances(p).min() for p in P[: first + 1]) > 0.01


@pytest.mark.parametrize(
    "name, overrides, reason",
    [
        ("obstacles_offplane", {"initial.beta": -0.4, "insertion.length": 0.5}, "left_tissue"),
        (
            "layered_kallem_cowan",
            {"insertion.length": 1.0, "imaging.save_frames": 2},
            "left_tissue",
        ),
    ],
)
def test_a_scene_run_that_stops_is_the_same_on_both_engines(name, overrides, reason):
    # The kernel one step per call (the default for these parts) against the per-step
    # driver, on a run that stops on an event: columns, summary (its events, scene
    # fields) and the kept frames, the one at the stop included, bit for bit.
    import needlesim

    s = needlesim.load(name, overrides)
    kern, steps = (needlesim.simulate(s, engine=e) for e in ("kernel", "steps"))
    assert kern.summary.stopped_reason == reason and kern.summary.events[-1].event == reason
    for k in steps.columns:
        np.testing.assert_array_equal(kern[k], steps[k], err_msg=k)
    assert kern.summary.to_dict() == steps.summary.to_dict()
    assert len(kern.frames) == len(steps.frames) > 0
    assert kern.frames[-1][0] == len(kern["l"]) - 1  # a frame of the stop row
    for fa, fb in zip(kern.frames, steps.frames, strict=True):
        assert fa[:2] == fb[:2] and np.array_equal(fa[2], fb[2])
        np.testing.assert_array_equal(fa[3], fb[3])
