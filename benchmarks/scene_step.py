"""Per-step cost of the scene loop and per-frame cost of imaging, against the core loop.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/scene_step.py [--repeat R]

Everything is measured in this one run, so the ratios hold on a noisy machine:
- baseline: the core closed loop (``needlesim.simulate``, the compiled kernel) on the
  obstacle scenario with no scene (homogeneous tissue, position + Gaussian noise), per
  control step (batch building included, as a user calls it), the compiled kernel
  alone on a prebuilt batch (``run_kernel``), and the same on the per-step driver
  (``engine="steps"``), which is what runs the parts that are Python code;
- the same scenario inside the MuJoCo scene (mocap write, layer lookup, clearances,
  events) without imaging, then with analytic imaging: the kernel's step body called
  once per control step (the default engine for a scene whose parts it has), and the
  same on the per-step driver;
- the pieces alone: one kinematics step, Scene.set_tip_pose + Scene.probe,
  one analytic imaging frame, one rendered imaging frame (two 640x480 renders + segmentation).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import needlesim  # noqa: E402
from needlesim import kinematics as kin  # noqa: E402
from needlesim.imaging import Imager  # noqa: E402
from needlesim.loop import compose
from needlesim.loop.batch import Batch  # noqa: E402
from needlesim.loop.drivers import StopFlag, run_kernel  # noqa: E402
from needlesim.scene import MODELS_DIR, Scene  # noqa: E402

SCEN = "obstacles_offplane"


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def loop_cost(overrides: dict, repeat: int, engine: str = "auto") -> tuple[float, int]:
    s = needlesim.load(SCEN, overrides)
    rows = len(needlesim.simulate(s, engine=engine)["l"])  # also compiles / loads

    def go():
        needlesim.simulate(s, engine=engine)

    return best_of(go, repeat) / rows, rows


def kernel_cost(overrides: dict, repeat: int) -> float:
    b = Batch.from_scenarios([needlesim.load(SCEN, overrides)])
    parts = compose.parts(b)
    return best_of(lambda: run_kernel(b, parts, None, None, 256, 1, StopFlag(False)),
                   repeat) / (b.steps + 1)  # fmt: skip


def per_call(fn, n: int) -> float:
    fn(0)
    t = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    plain = {"scene.model": "", "imaging.mode": "none", "imaging.save_frames": 0,
             "measurement.noise": 3e-4}  # fmt: skip
    base, steps = loop_cost(plain, args.repeat)
    kernel = kernel_cost(plain, args.repeat)
    stepper, _ = loop_cost(plain, args.repeat, engine="steps")
    scene_only, _ = loop_cost(
        {"imaging.mode": "none", "imaging.save_frames": 0, "measurement.noise": 3e-4}, args.repeat
    )
    scene_img, _ = loop_cost({"imaging.save_frames": 0}, args.repeat)
    scene_img_steps, _ = loop_cost({"imaging.save_frames": 0}, args.repeat, engine="steps")

    scene = Scene.from_file(MODELS_DIR / "scene_obstacles.xml")
    pts = np.column_stack(
        [np.linspace(-0.01, 0.01, 200), np.linspace(-0.05, 0.0, 200), np.linspace(0.01, 0.3, 200)]
    )
    quat, p = kin.pose_from_coordinates([0.003, 0, 0.005, 0, 0.15, 0])

    def kin_step(i):
        kin.step(quat, p, 4.0, 1.0, 1e-4)

    def scene_step(i):
        q = pts[i % len(pts)]
        scene.set_tip_pose(quat[0], q)
        scene.probe(q)

    t_kin = per_call(kin_step, 2000)
    t_scene = per_call(scene_step, 2000)
    analytic = Imager(scene, mode="analytic", pixel_noise_px=0.3)
    t_analytic = per_call(lambda i: analytic.measure(pts[i % len(pts)]), 2000)
    render = Imager(scene, mode="render")
    t_render = per_call(lambda i: render.measure(pts[i % len(pts)]), 10)
    render.close()

    print(f"obstacle scenario, {steps} control steps, best of {args.repeat}")
    print(f"{'what':58s} {'per step':>12s} {'x core loop':>12s}")
    rows = [
        ("core closed loop, no scene (baseline, kernel)", base),
        ("core closed loop, no scene, kernel alone (prebuilt batch)", kernel),
        ("core closed loop, no scene, per-step driver", stepper),
        ("closed loop in the MuJoCo scene, no imaging", scene_only),
        ("closed loop in the scene, analytic imaging", scene_img),
        ("the same on the per-step driver (engine='steps')", scene_img_steps),
        ("  one kinematics step (kin.step, N = 1)", t_kin),
        ("  scene queries: set_tip_pose + probe (layer, clearances)", t_scene),
        ("  one analytic imaging frame (project, noise, triangulate)", t_analytic),
        ("  one rendered imaging frame (2 x 640x480 + segmentation)", t_render),
    ]
    for name, t in rows:
        print(f"{name:58s} {t * 1e6:10.1f} us {t / base:11.2f}x")


if __name__ == "__main__":
    main()
