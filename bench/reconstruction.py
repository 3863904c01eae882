"""Real2sim over the whole proxy-real library, with the default capture (24 views, 640x480).

Each object is captured alone on the table (RealSense-style depth noise), reconstructed into a
package, and scored against its ground truth: Chamfer-L1 and F-score against the visible surface
and the full one, volume IoU, hull count, seconds per object (reconstruction; the capture
apart). The reference measured in the same run is the raw depth itself: the mean distance of the
noisy back-projected points to the true surface; the ratio says how much fusion improves on it.
Articulated objects are also captured opened (drawer 0.15 m, oven door 0.35 rad, microwave door
1.0 rad) and their joints estimated from the two states. Goals (issue): median visible Chamfer
<= 3 mm, median visible F@5mm >= 0.90, axis error <= 2 deg, origin error <= 5 mm, <= 32 hulls
and <= 60 s per object.

    python bench/reconstruction.py [--objects banana cup ...] [--report bench_out/reconstruction.json]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import roboseek_ms  # noqa: F401
from roboseek_ms.reconstruct.articulation import build_articulated_package, ground_truth_joint
from roboseek_ms.reconstruct.build import reconstruct_capture
from roboseek_ms.reconstruct.capture import CaptureConfig, library_scene, link_poses, load_capture, render_capture
from roboseek_ms.reconstruct.metrics import joint_errors
from roboseek_ms.reconstruct.objects import LIBRARY
from roboseek_ms.utils.io import save_atomic

OPENED = {"drawer_cabinet": ("drawer_joint", 0.15), "oven": ("door_joint", 0.35), "microwave": ("door_joint", 1.0)}


def raw_depth_accuracy_mm(capture: Path) -> float:
    """Mean distance (mm) from the capture's noisy depth points of the object to its true surface."""
    import trimesh
    from scipy.spatial import cKDTree

    from roboseek_ms.reconstruct.fusion import backproject
    from roboseek_ms.reconstruct.metrics import sample_parts_surface
    from roboseek_ms.reconstruct.package import read_package

    cap = load_capture(capture)
    obj = cap.ground_truth()["objects"][0]
    pkg = read_package(obj["package"])
    poses = link_poses(pkg, np.asarray(obj["pose"]), obj.get("qpos"))
    parts = [trimesh.load(f"{pkg['root']}/{rel}", force="mesh").apply_transform(poses[lk["name"]])
             for lk in pkg["links"] for rel in lk["collision_parts"]]
    tree = cKDTree(sample_parts_surface(parts, 100000))
    pts = np.concatenate([backproject(f.depth, cap.K, f.cam_to_world, f.mask == obj["id"], stride=3) for f in cap.frames])
    return 1000 * float(tree.query(pts)[0].mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", nargs="*", default=sorted(LIBRARY))
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--report", type=Path, default=Path("bench_out/reconstruction.json"))
    ap.add_argument("--plot", type=Path, default=Path("bench_out/reconstruction.png"))
    args = ap.parse_args()
    ccfg = CaptureConfig(views=args.views)
    work = Path(tempfile.mkdtemp(prefix="roboseek-bench-recon-"))
    rows, joints = [], []
    for cat in args.objects:
        t = time.time()
        cap = render_capture(library_scene([cat], library_dir=work / "library"), work / f"{cat}_capture", ccfg,
                             progress=False)
        t_cap = time.time() - t
        rep = reconstruct_capture(cap, work / "packages", names=[cat], progress=False)
        m = rep["objects"][0]["metrics"]
        raw = raw_depth_accuracy_mm(cap)
        row = {"object": cat, "capture_s": round(t_cap, 1), "raw_depth_accuracy_mm": raw, **m}
        rows.append(row)
        print(f"{cat:18s} vis CD {m['visible_chamfer_l1_mm']:5.2f} mm  vis F@5 {m['visible_fscore_5mm']:.3f}  "
              f"full CD {m['full_chamfer_l1_mm']:5.2f} mm  IoU {m['volume_iou']:.3f}  hulls {m['hulls']:2d}  "
              f"{m['seconds']:5.1f} s  (raw depth {raw:.2f} mm, accuracy ratio {m['visible_accuracy_mm'] / raw:.2f})",
              flush=True)
        if cat in OPENED:
            jn, q = OPENED[cat]
            t = time.time()
            opened = render_capture(library_scene([cat], library_dir=work / "library", qpos={cat: {jn: q}}),
                                    work / f"{cat}_opened", ccfg, progress=False)
            t_cap2 = time.time() - t
            t = time.time()
            arep = build_articulated_package(cap, opened, work / "articulated" / cat, name=cat, progress=False)
            err = joint_errors(arep["estimate_world"], ground_truth_joint(opened))
            joints.append({"object": cat, "joint_value": q, "estimate": arep["estimate_world"]["value"], **err,
                           "hulls": arep["metrics"]["hulls"], "seconds": round(time.time() - t, 1),
                           "capture_s": round(t_cap2, 1)})
            print(f"{'':18s} {arep['joint']['type']} joint: axis {err['axis_error_deg']:.2f} deg, origin "
                  f"{err['origin_error_mm']:.2f} mm, value {arep['estimate_world']['value']:.4f} (true {q}), "
                  f"{arep['metrics']['hulls']} hulls, {time.time() - t:.1f} s", flush=True)

    def med(key):
        return statistics.median(r[key] for r in rows)

    summary = {
        "median_visible_chamfer_l1_mm": med("visible_chamfer_l1_mm"),
        "median_visible_fscore_5mm": med("visible_fscore_5mm"),
        "median_full_chamfer_l1_mm": med("full_chamfer_l1_mm"),
        "median_volume_iou": med("volume_iou"),
        "max_hulls": max(r["hulls"] for r in rows),
        "median_seconds_per_object": med("seconds"),
        "max_seconds_per_object": max(r["seconds"] for r in rows),
        "median_raw_depth_accuracy_mm": med("raw_depth_accuracy_mm"),
        "median_accuracy_ratio_vs_raw_depth": statistics.median(r["visible_accuracy_mm"] / r["raw_depth_accuracy_mm"]
                                                                for r in rows),
    }
    if joints:
        summary["max_axis_error_deg"] = max(j["axis_error_deg"] for j in joints)
        summary["max_origin_error_mm"] = max(j["origin_error_mm"] for j in joints)
        summary["max_articulated_seconds"] = max(j["seconds"] for j in joints)
    goals = {"median_visible_chamfer_l1_mm": ("<=", 3.0), "median_visible_fscore_5mm": (">=", 0.90),
             "max_hulls": ("<=", 32), "max_seconds_per_object": ("<=", 60.0), "max_axis_error_deg": ("<=", 2.0),
             "max_origin_error_mm": ("<=", 5.0)}
    print("\nsummary (goal)")
    for k, v in summary.items():
        g = goals.get(k)
        ok = "" if g is None else ("  ok" if (v <= g[1] if g[0] == "<=" else v >= g[1]) else "  MISSED")
        print(f"  {k:38s} {v:10.3f}" + (f"  ({g[0]} {g[1]}){ok}" if g else ""))
    save_atomic({"summary": summary, "objects": rows, "joints": joints,
                 "capture": {"views": ccfg.views, "width": ccfg.width, "height": ccfg.height}}, args.report)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(12, 4))
        names = [r["object"] for r in rows]
        x = np.arange(len(rows))
        ax[0].bar(x - 0.2, [r["visible_chamfer_l1_mm"] for r in rows], 0.4, label="reconstruction (visible CD)")
        ax[0].bar(x + 0.2, [r["raw_depth_accuracy_mm"] for r in rows], 0.4, label="raw depth accuracy")
        ax[0].axhline(3.0, color="k", ls="--", lw=0.8, label="goal 3 mm")
        ax[0].set_ylabel("mm")
        ax[1].bar(x, [r["seconds"] for r in rows])
        ax[1].axhline(60, color="k", ls="--", lw=0.8)
        ax[1].set_ylabel("seconds per object")
        for a in ax:
            a.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
        ax[0].legend(fontsize=8)
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        save_atomic(lambda tmp: fig.savefig(tmp, dpi=110), args.plot)
        print(f"plot: {args.plot}")
    except ImportError:
        pass
    print(f"report: {args.report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
