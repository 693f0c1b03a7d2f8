"""Tests of the Rerun recording against the real Rerun SDK and viewer (no mocks).

Recordings are read back with Rerun's own reader (``rerun.chunk.RrdReader``; the 0.41
SDK has no ``rerun.dataframe`` any more, and its DataFusion readers need the optional
``datafusion`` package).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

import needlesim
from needlesim.recording import (
    REQUIRED_COLUMNS,
    Recorder,
    add_sink_args,
    classify_geom,
    open_stream,
)

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
# The shared tool sits beside the checkout (CI lays a copy of shared/ beside its clone).
_REPO = Path(__file__).resolve().parent.parent
SCREENSHOT = next(
    (
        p
        for p in (
            _REPO.parent / "shared/tools/rerun-screenshot",
            Path("/work/shared/tools/rerun-screenshot"),
        )
        if p.is_file()
    ),
    _REPO.parent / "shared/tools/rerun-screenshot",
)

# float32 storage: Rerun keeps translations, quaternions, half sizes and line strips as
# float32. For values below 1 m the float32 spacing is below 6e-8 m, so 1e-7 m (absolute)
# is the rounding of the storage and nothing else.
F32_ATOL = 1e-7
# The l timeline is a duration in integer nanoseconds (1 s standing for 1 m): rounding
# to the nearest ns is at most 0.5e-9 m.
L_ATOL = 0.5e-9


# --------------------------------------------------------------------------- fixtures


def helix_columns(n: int = 240, dl: float = 1e-3, kappa: float = 4.0) -> dict[str, np.ndarray]:
    """A consistent closed-form run: a planar arc of curvature kappa in the y-z plane.

    With beta = gamma = 0 and u = 0 the model rows of model.md section 1 reduce to
    x' = 0, y' = -sin(alpha), z' = cos(alpha), alpha' = kappa, so
    alpha = kappa l, y = (cos(kappa l) - 1) / kappa, z = sin(kappa l) / kappa.
    The observer columns are made-up but distinct from the true ones.
    """
    l = np.arange(n) * dl
    alpha = kappa * l
    zero = np.zeros(n)
    x = np.full(n, 2e-3)
    return {
        "step": np.arange(n, dtype=np.int64),
        "l": l,
        "x": x,
        "y": (np.cos(alpha) - 1.0) / kappa,
        "z": np.sin(alpha) / kappa,
        "alpha": alpha,
        "beta": zero + 0.1 * np.sin(30 * l),  # not consistent with x' = 0; tests the rotation
        "gamma": zero + 0.2 * np.cos(20 * l),
        "u": 0.5 * np.sin(25 * l),
        "kappa": np.full(n, kappa),
        "kappa_hat": kappa * (1.0 - np.exp(-l / 0.05)) + 1.0 / 3.0,  # not float32-exact
        "x_hat": x + 1e-3 * np.exp(-l / 0.02),
        "beta_hat": 0.1 * np.sin(30 * l) + 0.01,
        "gamma_hat": 0.2 * np.cos(20 * l) - 0.01,
        "min_clearance": np.where(l > 0.1, 0.03 - 0.1 * l, np.nan),
        "layer": (l > 0.12).astype(np.int64),
    }


MJCF = """
<mujoco model="recording_test">
  <compiler angle="radian"/>
  <worldbody>
    <geom name="tissue_fat" type="box" size="0.05 0.04 0.01" pos="0 -0.03 0.01"
          rgba="1 0.8 0.6 1"/>
    <geom name="layer_muscle" type="box" size="0.05 0.04 0.04" pos="0 -0.03 0.06"
          rgba="0.8 0.3 0.3 1"/>
    <body name="vessel_body" pos="0.0 -0.05 0.08" euler="0 1.5707963 0">
      <geom name="vessel_a" type="capsule" size="0.004 0.03" rgba="0.2 0.2 0.9 1"/>
    </body>
    <geom name="bone_b" type="ellipsoid" size="0.01 0.02 0.008" pos="0.02 -0.02 0.09"
          rgba="0.9 0.9 0.8 1"/>
    <geom name="organ_c" type="cylinder" size="0.006 0.01" pos="-0.02 -0.02 0.05"
          euler="0.3 0.5 0.7"/>
    <!-- As in models/: the target is a site; the needle's own geoms are not drawn. -->
    <site name="target" type="sphere" size="0.004" pos="0 -0.06 0.1" rgba="0 1 0 1"/>
    <geom name="needle_shaft_00_capsule" type="capsule" size="0.0005 0.01" pos="0 0 -0.01"/>
    <geom name="probe" type="sphere" size="0.001" group="5"/>
    <geom name="floor" type="plane" size="0 0 1" pos="0 0 0.2"/>
  </worldbody>
</mujoco>
"""


def scene():
    model = mujoco.MjModel.from_xml_string(MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def args_for(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_sink_args(parser)
    return parser.parse_args(list(argv))


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> {column name -> values}, chunks concatenated in step order.

    Static chunks go under the entity path + "#static".
    """
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        d = {}
        for field, column in zip(rb.schema, rb.columns, strict=True):
            if field.name in ("rerun.controls.RowId", "log_time", "log_tick"):
                continue  # row ids, and the timelines only rr.log adds
            if pa.types.is_duration(field.type) or pa.types.is_timestamp(field.type):
                column = column.cast(pa.int64())  # nanoseconds, exactly
            d[field.name] = column.to_pylist()
        key = chunk.entity_path + ("#static" if chunk.is_static else "")
        slot = out.setdefault(key, {})
        for name, values in d.items():
            slot.setdefault(name, []).extend(values)
    for slot in out.values():  # put every entity's rows in step order
        if "step" in slot:
            order = np.argsort(slot["step"], kind="stable")
            for name in slot:
                slot[name] = [slot[name][i] for i in order]
    return out


def write_run(path: Path, cols, *, chunk: int | None = None, batched: bool = True, **kw):
    rec = Recorder.from_args(args_for("--headless", "--save", str(path)), None, batched=batched)
    if chunk is None:
        rec.log_result(cols, **kw)
    else:
        n = len(cols["step"])
        for k in range(0, n, chunk):
            sl = {key: v[k : k + chunk] for key, v in cols.items()}
            ev = [e for e in kw.get("events", []) if k <= e[0] < k + chunk]
            fr = [f for f in kw.get("frames", []) if k <= f[0] < k + chunk]
            rec.log_chunk(sl, events=ev, frames=fr)
    assert rec.close() == []
    return rec


def scalar_column(data, entity) -> np.ndarray:
    return np.array([v[0] for v in data[entity]["Scalars:scalars"]], float)


# --------------------------------------------------------------------------- values


def test_values_round_trip(tmp_path):
    cols = helix_columns()
    events = [(0, "insertion starts"), (120, "layer 1 entered")]
    write_run(tmp_path / "run.rrd", cols, events=events)
    data = read_rrd(tmp_path / "run.rrd")

    expected = {
        "/world/needle/tip",
        "/world/needle/path",
        "/world/needle/path_estimate",
        "/plots/states/x/true",
        "/plots/states/x/estimate",
        "/plots/states/beta/true",
        "/plots/states/beta/estimate",
        "/plots/states/gamma/true",
        "/plots/states/gamma/estimate",
        "/plots/curvature/true",
        "/plots/curvature/estimate",
        "/plots/control/u",
        "/plots/clearance/min",
        "/plots/layer",
        "/events",
    }
    assert expected <= set(data)

    # Scalars are float64 in Rerun: the logged series equal the input exactly (x and the
    # clearance in mm, as in the figures: the same product 1e3 * value).
    for entity, key, unit in [
        ("/plots/curvature/estimate", "kappa_hat", 1.0),
        ("/plots/curvature/true", "kappa", 1.0),
        ("/plots/states/x/estimate", "x_hat", 1e3),
        ("/plots/states/gamma/true", "gamma", 1.0),
        ("/plots/control/u", "u", 1.0),
    ]:
        np.testing.assert_array_equal(scalar_column(data, entity), unit * cols[key])
    kh = data["/plots/curvature/estimate"]
    np.testing.assert_array_equal(kh["step"], cols["step"])
    l_logged = np.array(kh["l"], np.int64) * 1e-9  # ns -> m (1 s standing for 1 m)
    np.testing.assert_allclose(l_logged, cols["l"], rtol=0, atol=L_ATOL + 1e-15)

    # Clearance: the nan rows are left out, the others are exact.
    ok = np.isfinite(cols["min_clearance"])
    clear = data["/plots/clearance/min"]
    np.testing.assert_array_equal(clear["step"], cols["step"][ok])
    np.testing.assert_array_equal(
        scalar_column(data, "/plots/clearance/min"), 1e3 * cols["min_clearance"][ok]
    )

    # Tip pose: translation = (x, y, z); the quaternion turns e3 into the needle axis R e3.
    tip = data["/world/needle/tip"]
    trans = np.array([v[0] for v in tip["Transform3D:translation"]])
    np.testing.assert_allclose(
        trans, np.column_stack([cols["x"], cols["y"], cols["z"]]), rtol=0, atol=F32_ATOL
    )
    quat = np.array([v[0] for v in tip["Transform3D:quaternion"]], float)  # (x, y, z, w)
    from scipy.spatial.transform import Rotation

    axis = Rotation.from_quat(quat).apply([0.0, 0.0, 1.0])
    a, b = cols["alpha"], cols["beta"]
    needle_axis = np.column_stack([np.sin(b), -np.sin(a) * np.cos(b), np.cos(a) * np.cos(b)])
    # quaternion stored as float32: error of a unit quaternion component <= 6e-8, doubled
    # by the rotation, so 1e-6 leaves a safe margin and still catches any wrong convention.
    np.testing.assert_allclose(axis, needle_axis, rtol=0, atol=1e-6)

    # Paths: segment i runs from point i-1 to point i (the first one is degenerate).
    p = np.column_stack([cols["x"], cols["y"], cols["z"]])
    seg = np.array([v[0] for v in data["/world/needle/path"]["LineStrips3D:strips"]])
    assert seg.shape == (len(p), 2, 3)
    np.testing.assert_allclose(seg[:, 1], p, atol=F32_ATOL, rtol=0)
    np.testing.assert_allclose(seg[1:, 0], p[:-1], atol=F32_ATOL, rtol=0)
    # The estimate: a bead at the first row of every BEAD_SPACING of insertion.
    from needlesim.recording.style import BEAD_SPACING

    est_data = data["/world/needle/path_estimate"]
    est = np.array([v[0] for v in est_data["Points3D:positions"]])
    bead = np.floor(cols["l"] / BEAD_SPACING)
    rows = np.flatnonzero(bead != np.concatenate([[-1.0], bead[:-1]]))
    assert len(rows) > 1 and est_data["step"] == rows.tolist()
    np.testing.assert_allclose(est[:, 0], cols["x_hat"][rows], atol=F32_ATOL, rtol=0)
    np.testing.assert_allclose(est[:, 1:], p[rows, 1:], atol=F32_ATOL, rtol=0)

    ev = data["/events"]
    assert [t[0] for t in ev["TextLog:text"]] == [t for _, t in events]
    assert ev["step"] == [s for s, _ in events]

    # The blueprint travels inside the file.
    assert RrdReader(tmp_path / "run.rrd").blueprints()


def test_planned_paths_and_core_style_events(tmp_path):
    cols = helix_columns(n=30)
    rec = Recorder.from_args(args_for("--headless", "--save", str(tmp_path / "p.rrd")), None)
    plan = np.column_stack([np.zeros(5), np.linspace(0, -0.05, 5), np.linspace(0, 0.1, 5)])
    rec.log_planned_path("initial", plan)  # static
    rec.log_planned_path("replanned", plan * 0.5, step=10, l=0.01)  # from step 10 on
    # The core's RunResult.events are (step, l, text) triples.
    rec.log_result(cols, events=[(5, 0.005, "left_tissue")])
    rec.close()
    data = read_rrd(tmp_path / "p.rrd")
    got = np.array(data["/world/planned/initial#static"]["LineStrips3D:strips"][0][0])
    np.testing.assert_allclose(got, plan, atol=F32_ATOL, rtol=0)
    assert data["/world/planned/replanned"]["step"] == [10]
    assert data["/events"]["TextLog:text"] == [["left_tissue"]]
    assert data["/events"]["step"] == [5]


def test_rows_after_a_stop_and_a_diverged_pose_are_skipped(tmp_path):
    """The core pads stopped runs with NaN rows; a diverged run has NaN poses."""
    cols = {k: np.asarray(v, float).copy() for k, v in helix_columns(n=40).items()}
    for k in cols:
        cols[k][30:] = np.nan  # stopped at step 29
    cols["alpha"][25:30] = np.nan  # pose lost for 5 steps before the stop
    write_run(tmp_path / "nan.rrd", cols)
    data = read_rrd(tmp_path / "nan.rrd")
    assert data["/plots/curvature/estimate"]["step"] == list(range(30))
    assert data["/world/needle/tip"]["step"] == list(range(25))
    assert data["/world/needle/path"]["step"] == list(range(25))


def _comparable(data):
    return {
        e: {k: v for k, v in cols.items()}
        for e, cols in data.items()
        if not e.startswith("/__properties")
    }


def test_chunks_and_per_row_logging_give_the_same_recording(tmp_path):
    cols = helix_columns(n=200)
    events = [(3, "a"), (77, "b"), (150, "c")]
    img = np.zeros((8, 10, 3), np.uint8)
    nan = (float("nan"), float("nan"))  # needlesim.imaging's "tip not found"
    frames = [(10, "us", img, (4.0, 5.0)), (90, "us", img + 50, None), (120, "us", img, nan)]
    write_run(tmp_path / "whole.rrd", cols, events=events, frames=frames)
    write_run(tmp_path / "chunks.rrd", cols, chunk=37, events=events, frames=frames)
    write_run(tmp_path / "rows.rrd", cols, chunk=64, batched=False, events=events, frames=frames)
    whole = _comparable(read_rrd(tmp_path / "whole.rrd"))
    assert "/cameras/us/image/tip" in whole
    # The tip that was not detected is an empty batch, which clears the previous point.
    tips = whole["/cameras/us/image/tip"]["Points2D:positions"]
    assert tips[0] == [[4.0, 5.0]] and tips[1] == [] and tips[2] == []
    for other in ("chunks.rrd", "rows.rrd"):
        data = _comparable(read_rrd(tmp_path / other))
        assert set(data) == set(whole), other
        for entity, columns in whole.items():
            assert data[entity] == columns, (other, entity)


def test_validation_names_missing_columns():
    cols = helix_columns(n=5)
    del cols["kappa_hat"]
    stream, _, _ = open_stream(None, None)
    with pytest.raises(ValueError, match="missing \\['kappa_hat'\\]"):
        Recorder(stream).log_result(cols)
    assert "kappa_hat" in REQUIRED_COLUMNS


# --------------------------------------------------------------------------- scene


def test_classifier():
    assert classify_geom("tissue_fat") == "tissue"
    assert classify_geom("Layer_2") == "tissue"
    assert classify_geom("vessel_aorta") == "obstacles"
    assert classify_geom("bone_rib") == "obstacles"
    assert classify_geom("organ_liver") == "obstacles"
    assert classify_geom("target") == "target"
    assert classify_geom("floor") == "other"
    assert classify_geom("") == "other"
    assert classify_geom("needle_shaft_03_capsule") is None  # drawn from the columns
    assert classify_geom("probe", group=5) is None  # models/README.md: never rendered
    assert classify_geom("gel", group=1) == "tissue"  # the group decides when the name can't
    assert classify_geom("tissue_x", group=2) == "tissue"  # the name wins over the group


def test_static_scene_from_mjcf(tmp_path):
    model, data = scene()
    rec = Recorder.from_args(args_for("--headless", "--save", str(tmp_path / "s.rrd")), None)
    assert rec.log_scene(model, data) == []
    rec.log_result(helix_columns(n=20))
    rec.close()
    out = read_rrd(tmp_path / "s.rrd")

    def gid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    box = out["/world/tissue/tissue_fat#static"]
    # half sizes are stored as float32; the model's are float64 (see F32_ATOL).
    np.testing.assert_allclose(
        box["Boxes3D:half_sizes"][0][0], model.geom_size[gid("tissue_fat")], rtol=0, atol=F32_ATOL
    )
    np.testing.assert_allclose(
        box["Boxes3D:centers"][0][0], data.geom_xpos[gid("tissue_fat")], rtol=0, atol=F32_ATOL
    )
    assert box["Boxes3D:colors"][0][0] & 0xFF <= 64  # tissue is translucent (alpha <= 25 %)
    assert "/world/tissue/layer_muscle#static" in out

    assert not [e for e in out if "needle_shaft" in e or "probe" in e]
    sphere = out["/world/target#static"]  # the site called "target" is the target itself
    np.testing.assert_allclose(sphere["Ellipsoids3D:half_sizes"][0][0], [0.004] * 3, atol=F32_ATOL)
    assert sphere["Ellipsoids3D:colors"][0][0] == 0x00FF00FF  # rgba 0 1 0 1, opaque

    ell = out["/world/obstacles/bone_b#static"]
    np.testing.assert_allclose(
        ell["Ellipsoids3D:half_sizes"][0][0], [0.01, 0.02, 0.008], atol=F32_ATOL
    )

    # The capsule lies along world x (body rotated pi/2 about y): Rerun's capsule starts
    # at its translation and runs along its local +z for `length` = 2 * half-length.
    cap = out["/world/obstacles/vessel_a#static"]
    assert cap["Capsules3D:lengths"][0][0] == pytest.approx(0.06, abs=F32_ATOL)
    assert cap["Capsules3D:radii"][0][0] == pytest.approx(0.004, abs=F32_ATOL)
    start = np.array(cap["Capsules3D:translations"][0][0])
    np.testing.assert_allclose(start, [-0.03, -0.05, 0.08], atol=1e-6)  # pi/2 given to 8 digits
    q = np.array(cap["Capsules3D:quaternions"][0][0])  # (x, y, z, w)
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(Rotation.from_quat(q).apply([0, 0, 1]), [1, 0, 0], atol=1e-6)

    # Every drawn primitive carries the geom's world rotation (a generic one for organ_c):
    # this catches a (w, x, y, z) / (x, y, z, w) mix-up, which the capsule alone would not.
    for name, arch in [
        ("tissue_fat", "Boxes3D"),
        ("vessel_a", "Capsules3D"),
        ("bone_b", "Ellipsoids3D"),
        ("organ_c", "Cylinders3D"),
    ]:
        entity = next(e for e in out if e.endswith(f"/{name}#static"))
        qn = np.array(out[entity][f"{arch}:quaternions"][0][0], float)
        Rq = Rotation.from_quat(qn).as_matrix()
        np.testing.assert_allclose(Rq, data.geom_xmat[gid(name)].reshape(3, 3), atol=1e-6)
    cyl = out["/world/obstacles/organ_c#static"]
    assert cyl["Cylinders3D:lengths"][0][0] == pytest.approx(0.02, abs=F32_ATOL)
    plane = out["/world/other/floor#static"]  # infinite plane drawn 0.1 m wide, flat
    np.testing.assert_allclose(plane["Boxes3D:half_sizes"][0][0], [0.1, 0.1, 0.0], atol=F32_ATOL)


# --------------------------------------------------------------------------- sinks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_viewer_warns_and_still_writes_the_file(tmp_path):
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    rec = Recorder.from_args(args_for("--connect", "--url", url), tmp_path)
    rec.log_result(helix_columns(n=50))
    notes = rec.close()
    assert len(rec.warnings) == 1 and url in rec.warnings[0], rec.warnings
    assert notes == []
    # A GrpcSink to nobody blocks set_sinks ~5 s and raises on flush; the probe avoids
    # that. Not asserted as a time: this machine is shared and timing tests flake.
    data = read_rrd(tmp_path / "run.rrd")
    np.testing.assert_array_equal(
        scalar_column(data, "/plots/curvature/estimate"), helix_columns(n=50)["kappa_hat"]
    )


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _stop_session(pid: int, reap, timeout: float = 10.0) -> None:
    """SIGTERM the process group led by ``pid`` (a session of its own), SIGKILL what is
    left, wait until it is empty; ``reap()`` collects the leader once it exits, so it
    does not linger as a zombie."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(pid, sig)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + timeout
        while _group_alive(pid) and time.monotonic() < deadline:
            reap()
            time.sleep(0.05)
        if not _group_alive(pid):
            break
    assert not _group_alive(pid), f"process group {pid} survived SIGKILL"


def _stop_group(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Stop the session ``proc`` leads (start_new_session=True: its pid is the group's)."""
    _stop_session(proc.pid, proc.poll, timeout)
    proc.wait(timeout=timeout)


@pytest.fixture
def grpc_proxy():
    """A real Rerun gRPC proxy (no window) on a free port; yields its URL.

    ``.venv/bin/rerun`` is a Python wrapper that runs the real binary as its child
    (rerun_cli: ``subprocess.call``) and does not pass SIGTERM on: terminating the
    wrapper alone left the binary serving, reparented to init, after the test run. So
    the proxy gets its own session (process group), and the whole group is stopped.
    """
    port = _free_port()
    proc = subprocess.Popen(
        [str(VENV_BIN / "rerun"), "--serve-grpc", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"rerun --serve-grpc did not listen on {port}")
                time.sleep(0.1)
        yield f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        _stop_group(proc)


def test_file_and_live_viewer_at_the_same_time(tmp_path, grpc_proxy):
    """--connect to a real gRPC proxy (the `rerun` binary, no window): no warning, full file."""
    rec = Recorder.from_args(args_for("--connect", "--url", grpc_proxy), tmp_path)
    cols = helix_columns(n=50)
    rec.log_result(cols)
    assert rec.close() == []
    assert rec.warnings == []
    data = read_rrd(tmp_path / "run.rrd")
    assert data["/world/needle/tip"]["step"] == list(range(50))
    np.testing.assert_array_equal(
        scalar_column(data, "/plots/curvature/estimate"), cols["kappa_hat"]
    )


def _stop_pid_group(pid: int) -> None:
    """Stop the session led by ``pid``: a child of this process without a Popen here."""

    def reap():
        try:
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:  # already reaped, or not ours
            pass

    _stop_session(pid, reap)


def test_served_viewer_listens_on_localhost_and_outlives_the_run(tmp_path):
    """--serve: a web viewer on 127.0.0.1 only (issue 11), up after the recording closes."""
    import re
    import urllib.request

    import psutil

    grpc, web = _free_port(), _free_port()
    url = f"rerun+http://127.0.0.1:{grpc}/proxy"
    rec = Recorder.from_args(args_for("--serve", "--url", url, "--web-port", str(web)), tmp_path)
    pid = None
    try:
        assert len(rec.warnings) == 1, rec.warnings
        found = re.search(r"kill (\d+)", rec.warnings[0])
        assert found and f"127.0.0.1:{web}" in rec.warnings[0], rec.warnings
        pid = int(found.group(1))
        cols = helix_columns(n=40)
        rec.log_result(cols)
        assert rec.close() == []
        # Still serving after the run's stream is closed, on this machine's loopback only.
        proc = psutil.Process(pid)
        assert proc.is_running() and proc.status() != psutil.STATUS_ZOMBIE
        listening = {(c.laddr.ip, c.laddr.port) for c in proc.net_connections("inet")
                     if c.status == psutil.CONN_LISTEN}  # fmt: skip
        assert listening == {("127.0.0.1", grpc), ("127.0.0.1", web)}, listening
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        # A second run logs to the viewer already served instead of starting another.
        again = Recorder.from_args(args_for("--serve", "--url", url), tmp_path / "again")
        assert "already served" in again.warnings[0], again.warnings
        again.log_result(cols)
        assert again.close() == []
        data = read_rrd(tmp_path / "run.rrd")  # the file is written as well, in full
        assert data["/world/needle/tip"]["step"] == list(range(40))
    finally:
        if pid is not None:
            _stop_pid_group(pid)


def test_no_display_gives_a_warning_not_a_crash(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform in ("darwin", "win32"):
        pytest.skip("a display is always assumed on macOS and Windows")
    rec = Recorder.from_args(args_for(), tmp_path)  # default: spawn a viewer
    rec.log_result(helix_columns(n=5))
    rec.close()
    assert any("no display" in w for w in rec.warnings)
    # The file is still written in full (a non-empty file could hold the static part only).
    data = read_rrd(tmp_path / "run.rrd")
    assert data["/world/needle/tip"]["step"] == list(range(5))


# --------------------------------------------------------------------------- viewer scripts


def write_results(folder: Path, cols, controller: str) -> Path:
    folder.mkdir(parents=True)
    keys = list(cols)
    table = np.column_stack([np.asarray(cols[k], float) for k in keys])
    np.savetxt(folder / "trajectory.csv", table, delimiter=",", header=",".join(keys), comments="")
    (folder / "summary.json").write_text(
        json.dumps(
            {
                "controller": controller,
                # the core's format, and the plain (step, text) pair
                "events": [{"step": 0, "l": 0.0, "event": "start"}, [40, "done"]],
            }
        )
    )
    return folder


def run_script(name: str, *argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "viewer_scripts" / name), *argv],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.mark.slow
def test_viewer_scripts_save(tmp_path):
    base = helix_columns(n=60)
    adaptive = dict(base, kappa_hat=base["kappa_hat"] * 0.5)
    a = write_results(tmp_path / "baseline", base, "baseline")
    b = write_results(tmp_path / "adaptive", adaptive, "adaptive")

    r = run_script("replay_results.py", str(a), "--save", str(tmp_path / "replay.rrd"))
    assert r.returncode == 0, r.stderr
    data = read_rrd(tmp_path / "replay.rrd")
    # CSV round trip: np.savetxt writes 18 significant digits, so float64 survives exactly.
    np.testing.assert_array_equal(
        scalar_column(data, "/plots/curvature/estimate"), base["kappa_hat"]
    )
    assert [t[0] for t in data["/events"]["TextLog:text"]] == ["start", "done"]
    assert "/summary#static" in data

    r = run_script("overlay_runs.py", str(a), str(b), "--save", str(tmp_path / "both.rrd"))
    assert r.returncode == 0, r.stderr
    data = read_rrd(tmp_path / "both.rrd")
    np.testing.assert_array_equal(
        scalar_column(data, "/runs/adaptive/plots/curvature/estimate"), adaptive["kappa_hat"]
    )
    np.testing.assert_array_equal(
        scalar_column(data, "/runs/baseline/plots/curvature/estimate"), base["kappa_hat"]
    )
    assert "/runs/baseline/world/needle/path" in data

    r = run_script(
        "open_recording.py", str(tmp_path / "both.rrd"), "--save", str(tmp_path / "again.rrd")
    )
    assert r.returncode == 0, r.stderr
    again = read_rrd(tmp_path / "again.rrd")
    assert set(again) == set(data)
    assert RrdReader(tmp_path / "again.rrd").blueprints()

    r = run_script("replay_results.py", str(tmp_path / "nowhere"), "--save", "x.rrd")
    assert r.returncode == 2 and "trajectory.csv" in r.stderr


def _view_classes(path: Path) -> list[str]:
    """The class of every view in a recording's blueprint ("3D", "TimeSeries", ...)."""
    reader = RrdReader(path)
    return [
        cls
        for chunk in reader.stream(store=reader.blueprints()[0])
        for row in chunk.to_record_batch().to_pylist()
        for cls in (row.get("ViewBlueprint:class_identifier") or [])
    ]


def test_the_overlay_has_an_events_panel_only_when_a_run_has_events(tmp_path):
    # (it showed an empty Events panel for runs without events)
    quiet = [needlesim.run("paper_adaptive", tmp_path / n, recording=False) for n in "ab"]
    assert all(not r.summary.events for r in quiet)
    r = run_script("overlay_runs.py", str(tmp_path / "a"), str(tmp_path / "b"), "--save",
                   str(tmp_path / "quiet.rrd"))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "TextLog" not in _view_classes(tmp_path / "quiet.rrd")
    assert needlesim.run("planar/target_behind", tmp_path / "c", recording=False).summary.events
    r = run_script("overlay_runs.py", str(tmp_path / "a"), str(tmp_path / "c"), "--save",
                   str(tmp_path / "events.rrd"))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "TextLog" in _view_classes(tmp_path / "events.rrd")


# --------------------------------------------------------------------------- the real viewer


@pytest.mark.slow
def test_viewer_renders_the_recording(tmp_path):
    if shutil.which("xvfb-run") is None and os.environ.get("CI", "").lower() != "true":
        pytest.skip(f"xvfb-run is not installed (run {SCREENSHOT} once)")
    assert SCREENSHOT.is_file(), f"{SCREENSHOT} is missing"
    model, data = scene()
    rrd = tmp_path / "run.rrd"
    rec = Recorder.from_args(args_for("--headless", "--save", str(rrd)), None, camera_names=["us"])
    rec.log_scene(model, data)
    yy, xx = np.mgrid[0:120, 0:160]
    img = np.stack([xx * 255 // 160, yy * 255 // 120, np.full_like(xx, 90)], -1).astype(np.uint8)
    rec.log_result(helix_columns(), events=[(0, "start")], frames=[(100, "us", img, (80, 60))])
    rec.close()
    png = tmp_path / "shot.png"
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    r = subprocess.run(
        [str(SCREENSHOT), str(rrd), str(png), "1280x800"],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    from PIL import Image

    pixels = np.asarray(Image.open(png).convert("RGB"))
    # A blank or single-colour window has std ~0 and a handful of colours; the dark
    # viewer with plots, a 3D scene and a gradient image has std ~20+ and thousands.
    assert pixels.std() > 8.0
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 500


# --------------------------------------------------------------------------- end to end


def test_needlesim_run_recording_equals_its_csv_and_logging_leaves_the_csv_unchanged(tmp_path):
    from needlesim import cli
    from needlesim.loop.result import read_trajectory

    common = ["run", "obstacles_offplane", "--set", "insertion.length=0.05", "--headless"]
    assert cli.main([*common, "--out", str(tmp_path / "on")]) == 0
    assert cli.main([*common, "--out", str(tmp_path / "off"), "--no-recording"]) == 0
    assert not (tmp_path / "off/run.rrd").exists()
    on = (tmp_path / "on/trajectory.csv").read_bytes()
    assert on == (tmp_path / "off/trajectory.csv").read_bytes()  # logging changes nothing

    cols = read_trajectory(tmp_path / "on/trajectory.csv")
    data = read_rrd(tmp_path / "on/run.rrd")
    # Values go through float64 unchanged, so equality is exact.
    np.testing.assert_array_equal(
        scalar_column(data, "/plots/curvature/estimate"), cols["kappa_hat"]
    )
    np.testing.assert_array_equal(scalar_column(data, "/plots/states/x/true"), 1e3 * cols["x"])
    np.testing.assert_array_equal(scalar_column(data, "/plots/control/u"), cols["u"])
    np.testing.assert_array_equal(
        scalar_column(data, "/plots/clearance/min"), 1e3 * cols["min_clearance"]
    )
    # The scene's own geometry is there, static: tissue, the three obstacles, the target
    # and its tolerance ball (3 mm, site user[0]).
    static = {k for k in data if k.endswith("#static")}
    tol = data["/world/target/tolerance#static"]
    assert np.allclose(np.asarray(tol["Ellipsoids3D:half_sizes"]).ravel(), 0.003), tol.keys()
    assert any(k.startswith("/world/tissue/") for k in static)
    assert sum(k.startswith("/world/obstacles/") for k in static) >= 3
    assert any(k.startswith("/world/target") for k in static)


def test_a_recorded_cli_run_does_not_import_pandas_and_keeps_its_blueprint(tmp_path):
    """pyarrow (under Rerun) imports pandas at its first list conversion, to ask whether
    the list is a pandas object; the command line, as a whole process, makes pandas
    unimportable (0.2-0.35 s of a recorded run). The blueprint's visible time ranges are
    such a conversion (a list of timeline names), so they show that it still works;
    strict mode turns any failed Rerun conversion into an error. An in-process
    ``cli.main([...])`` leaves pandas alone: pyarrow would remember "no pandas" and then
    stop recognising a pandas Series (its missing values) for the rest of the process."""
    pytest.importorskip("pandas")  # with no pandas installed there is nothing to avoid
    argv = ["run", "paper_adaptive", "--headless", "--out"]
    whole = (
        "import sys\n"
        "import rerun as rr\n"
        "rr.set_strict_mode(True)\n"
        "from needlesim import cli\n"
        f"sys.argv = ['needlesim', *{[*argv, str(tmp_path / 'whole')]!r}]\n"
        "rc = cli.main()\n"  # the whole process, as `needlesim run` calls it
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'pandas'))\n"
        "sys.exit(rc)\n"
    )
    in_process = (
        "import sys\n"
        "from needlesim import cli\n"
        f"rc = cli.main({[*argv, str(tmp_path / 'in_process')]!r})\n"
        "import pandas, pyarrow\n"
        "print(pyarrow.array(pandas.Series([1.0, None, 3.0])).null_count)\n"
        "sys.exit(rc)\n"
    )
    for code, last in ((whole, "[]"), (in_process, "1")):
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=120)  # fmt: skip
        assert p.returncode == 0, p.stderr
        assert p.stdout.strip().splitlines()[-1] == last, p.stdout
        assert "Warning" not in p.stderr, p.stderr
    reader = RrdReader(tmp_path / "whole/run.rrd")
    ranges = [
        row["VisibleTimeRanges:ranges"]
        for chunk in reader.stream(store=reader.blueprints()[0])
        if chunk.entity_path.endswith("/VisibleTimeRanges")
        for row in chunk.to_record_batch().to_pylist()
    ]
    assert [[r["timeline"] for r in rr] for rr in ranges] == [["step", "l"]]
    assert len(scalar_column(read_rrd(tmp_path / "whole/run.rrd"), "/plots/control/u")) == 4001


def test_the_sink_flags_are_rerun_script_add_args():
    # needlesim declares Rerun's script flags itself (so parsing a command line never
    # imports rerun); they must stay those of rr.script_add_args: names, defaults, kinds.
    import argparse

    import rerun as rr

    from needlesim.sink_args import SERVE_FLAGS, add_sink_args

    def flags(add):
        p = argparse.ArgumentParser()
        add(p)
        return {(tuple(a.option_strings), a.dest, a.default, type(a).__name__)
                for a in p._actions}  # fmt: skip

    ours = flags(add_sink_args)
    added = {f for f in ours if f[0][0] in SERVE_FLAGS}  # --bind, --web-port: ours
    assert len(added) == len(SERVE_FLAGS)
    assert ours - added == flags(rr.script_add_args)


def test_the_3d_view_frames_the_tissue_and_the_target():
    # scene_obstacles.xml: tissue_gel x in [-0.1, 0.1], y in [-0.3, 0.3], z in [0, 0.35]
    # (its header comment), target inside it; the frame is that box, to rounding.
    from needlesim.recording.blueprint import EYE_DISTANCE, eye_for
    from needlesim.recording.scene import scene_bounds, target_tolerance
    from needlesim.scene import Scene

    scene = Scene.from_file(ROOT / "models" / "scene_obstacles.xml")
    lo, hi = scene_bounds(scene.model, scene.data)
    np.testing.assert_allclose(lo, [-0.1, -0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(hi, [0.1, 0.3, 0.35], atol=1e-12)
    centre, tol = target_tolerance(scene.model, scene.data)
    np.testing.assert_allclose(centre, [0.0, -0.149, 0.246], atol=1e-12)
    assert tol == 0.003
    eye = eye_for((lo, hi))  # looks at the box's centre from EYE_DISTANCE half-diagonals
    pos = np.asarray(eye.position.as_arrow_array().to_pylist()[0])
    target = np.asarray(eye.look_target.as_arrow_array().to_pylist()[0])
    np.testing.assert_allclose(target, (lo + hi) / 2)
    half_diag = np.linalg.norm(hi - lo) / 2
    assert np.linalg.norm(pos - target) == pytest.approx(EYE_DISTANCE * half_diag)
    assert pos[0] > hi[0] and pos[2] < lo[2]  # outside the box, on the +x side, above the skin
