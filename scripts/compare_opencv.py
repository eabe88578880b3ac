#!/usr/bin/env python3
"""Bad-2 and run time of stereonav's matcher against OpenCV StereoBM and StereoSGBM, and
stereonav's whole cycle (stereo to path, with obstacle memory and planning) against
SGBM's disparity alone on a 640x480 pair.

Runs on a pair with ground truth (KITTI/Middlebury 16-bit PNG, disparity x 256, 0 = unknown).
Bad-2: share of ground-truth pixels whose disparity is missing or off by more than 2 px.
The whole cycle runs on `--cycle-left/--cycle-right/--cycle-camera` (default: the OAK-D
`cycles` pair) with `stereonav bench --goal`; SGBM runs on the same pair with the same
disparity range (SGBM's count rounded up to a multiple of 16, as it requires).
Needs: opencv-python-headless, numpy (not a test dependency):
    python3 -m venv /tmp/cv && /tmp/cv/bin/pip install opencv-python-headless numpy
    /tmp/cv/bin/python scripts/compare_opencv.py [--data ../shared/data/middlebury-motorcycle]
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np


def bad2(disp, gt):
    known = gt > 0
    ok = (disp > 0) & (np.abs(disp - gt) <= 2.0)
    return 1.0 - ok[known].sum() / known.sum()


def timed(fn, runs):
    fn()
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return out, float(np.median(ts)), min(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.path.join(os.path.dirname(__file__), "../../shared/data/middlebury-motorcycle"))
    ap.add_argument("--bin", default=os.path.join(os.path.dirname(__file__), "../target/release/stereonav"))
    ap.add_argument("--runs", type=int, default=10)
    oakd = os.path.join(os.path.dirname(__file__), "../../shared/data/oakd-indoor")
    ap.add_argument("--cycle-camera", default=os.path.join(oakd, "camera.json"))
    ap.add_argument("--cycle-left", default=os.path.join(oakd, "cycles_left.png"))
    ap.add_argument("--cycle-right", default=os.path.join(oakd, "cycles_right.png"))
    ap.add_argument("--cycle-goal", default="2,0", help="goal X,Y of the whole cycle, metres")
    ap.add_argument("--config", help="pipeline TOML for every stereonav run (e.g. `binning = 2`)")
    a = ap.parse_args()
    a.config_args = ["--config", a.config] if a.config else []
    cam = json.load(open(os.path.join(a.data, "camera.json")))
    nd = int(cam.get("max_disparity", 64))
    left = cv2.imread(os.path.join(a.data, "left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(os.path.join(a.data, "right.png"), cv2.IMREAD_GRAYSCALE)
    gt = cv2.imread(os.path.join(a.data, "gt_disp.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
    rows = []
    bm = cv2.StereoBM_create(numDisparities=nd, blockSize=15)
    d, med, best = timed(lambda: bm.compute(left, right), a.runs)
    rows.append(("OpenCV StereoBM (15x15)", bad2(d.astype(np.float32) / 16.0, gt), med, best))
    sg = cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=5, P1=8 * 25, P2=32 * 25,
                               uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                               disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d, med, best = timed(lambda: sg.compute(left, right), a.runs)
    rows.append(("OpenCV StereoSGBM 3-way (5x5)", bad2(d.astype(np.float32) / 16.0, gt), med, best))
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "disp.png")
        args = [a.bin, "disparity", "--camera", os.path.join(a.data, "camera.json"),
                "--left", os.path.join(a.data, "left.png"), "--right", os.path.join(a.data, "right.png"),
                "--out", out] + a.config_args
        subprocess.run(args, check=True)
        ours = cv2.imread(out, cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
        bench = subprocess.run([a.bin, "bench"] + args[2:8] + a.config_args + ["-n", str(a.runs)], check=True,
                               capture_output=True, text=True).stdout
        stage = lambda name: [float(x) for x in [l for l in bench.splitlines() if l.startswith(name)][0].split()[-3:]]
        # With binning, binning the pair and upsampling the answer are part of the matcher's time.
        stereo = [s + b for s, b in zip(stage("stereo"), stage("binning") if "binned " in bench else [0, 0, 0])]
        paths = bench.split("SGM paths ")[1].split(",")[0]
        binned = bench.splitlines()[0].split("binned ")[1].split(":")[0] if "binned " in bench else None
        name = f"stereonav census/SGM, {paths} paths" + (f", binned {binned}" if binned else "")
        rows.append((name, bad2(ours, gt), stereo[1], stereo[0]))
    print(f"{os.path.basename(os.path.normpath(a.data))}: {left.shape[1]}x{left.shape[0]}, {nd} disparities, "
          f"OpenCV {cv2.__version__}, {os.cpu_count()} cores")
    print(f"| matcher | bad-2 (all GT px, missing = bad) | median ms | min ms |")
    print(f"|---|---|---|---|")
    for name, b, med, best in rows:
        print(f"| {name} | {100 * b:.1f}% | {med:.1f} | {best:.1f} |")
    whole_cycle(a)


def sgbm_for(nd):
    """The SGBM above for `nd` disparities (a multiple of 16)."""
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def whole_cycle(a):
    """stereonav's whole cycle (bench --goal: memory and planner in the `plan` stage) against
    SGBM's disparity alone, on one pair, back to back."""
    left = cv2.imread(a.cycle_left, cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(a.cycle_right, cv2.IMREAD_GRAYSCALE)
    bench = subprocess.run([a.bin, "bench", "--camera", a.cycle_camera, "--left", a.cycle_left,
                            "--right", a.cycle_right, "--goal", a.cycle_goal, "-n", str(a.runs)] + a.config_args,
                           check=True, capture_output=True, text=True).stdout
    first = bench.splitlines()[0]
    nd = int(first.split(",")[1].split()[0])
    _, med, best = timed(lambda: sgbm_for(-(-nd // 16) * 16).compute(left, right), a.runs)
    line = lambda name: [l for l in bench.splitlines() if l.startswith(name)][0].split()
    total, stereo, plan = line("total"), line("stereo"), line("plan")
    print()
    print(f"whole cycle, {os.path.basename(a.cycle_left)}: {left.shape[1]}x{left.shape[0]}, {nd} disparities, "
          f"goal {a.cycle_goal} ({first})")
    print("| what | median ms | min ms | ÷ SGBM (median, min) |")
    print("|---|---|---|---|")
    print(f"| OpenCV StereoSGBM 3-way (5x5), disparity only | {med:.1f} | {best:.1f} | 1 |")
    rows = [("stereonav stereo stage", stereo), ("stereonav plan stage (memory, planner)", plan),
            ("stereonav whole cycle (stereo to path)", total)]
    if "binned " in first:
        rows.insert(0, ("stereonav binning (the pair in, the answers out)", line("binning")))
    for name, row in rows:
        print(f"| {name} | {float(row[-2]):.1f} | {float(row[-3]):.1f} | "
              f"{float(row[-2]) / med:.2f}, {float(row[-3]) / best:.2f} |")


if __name__ == "__main__":
    sys.exit(main())
