"""Per-step cost of the scene loop and per-frame cost of imaging.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/scene_step.py [--steps N]

Baseline, measured in the same run: a bare numpy SE(3) step of the needle (Rodrigues
rotation for the body twist of model.md section 1 over dl), a stand-in for the core's
kinematics which is not on this branch.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from needlesim.imaging import Imager  # noqa: E402
from needlesim.scene import MODELS_DIR, Scene  # noqa: E402


def rodrigues(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * (K @ K)


def per_call(fn, n: int) -> float:
    fn(0)
    t = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()

    scene = Scene.from_file(MODELS_DIR / "scene_obstacles.xml")
    kappa, u, dl = 4.0, 2.0, 1e-4
    state = {"R": np.eye(3), "p": np.array([0.003, 0.0, 0.005])}

    def baseline(_):
        R = state["R"]
        # p advances along the mid-step axis; R by the body twist (kappa, 0, u) dl.
        state["p"] = state["p"] + (R @ rodrigues(np.array([kappa, 0, u]) * dl / 2))[:, 2] * dl
        state["R"] = R @ rodrigues(np.array([kappa, 0, u]) * dl)

    path = np.stack([np.zeros(300), np.zeros(300), np.linspace(0.005, 0.3, 300)], axis=1)

    def scene_step(i):
        p = path[i % 300]
        scene.set_tip_pose(state["R"], p)
        scene.layer_at(p)
        scene.clearances(p)

    def scene_events(i):
        scene.events(path[i % 300])

    def shaft(_):
        scene.set_shaft(path)

    t_base = per_call(baseline, args.steps)
    t_step = per_call(scene_step, args.steps)
    t_events = per_call(scene_events, args.steps)
    t_shaft = per_call(shaft, args.steps // 10)

    analytic = Imager(scene, mode="analytic", pixel_noise_px=1.0)
    render = Imager(scene, mode="render")
    pts = np.array([[0.0, -0.05 * np.sin(k / 10), 0.05 + 0.002 * k] for k in range(100)])
    t_an = per_call(lambda i: analytic.measure(pts[i % 100]), args.steps)
    t_re = per_call(lambda i: render.measure(pts[i % 100]), args.frames)
    render.close()

    def line(name, t):
        print(f"{name:<46s} {t * 1e6:10.1f} us  {t / t_base:8.1f} x baseline")

    print(f"scene_obstacles.xml: {len(scene.layer_names)} layer(s), "
          f"{len(scene.obstacle_names)} obstacles, {scene.model.ngeom} geoms")
    line("baseline: numpy SE(3) needle step", t_base)
    line("scene step: set_tip_pose + layer_at + clearances", t_step)
    line("scene events(p)", t_events)
    line("set_shaft (300-point path)", t_shaft)
    line("imaging frame, analytic (2 cams + triangulate)", t_an)
    line("imaging frame, render 640x480 (2 renders)", t_re)


if __name__ == "__main__":
    main()
