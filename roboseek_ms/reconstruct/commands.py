"""The real2sim commands: ``roboseek capture | reconstruct | articulate | import-mesh``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tyro.conf import Positional

from roboseek_ms.reconstruct.articulation import (
    ArticulationConfig,
    build_articulated_package,
    fit_template,
    ground_truth_joint,
)
from roboseek_ms.reconstruct.build import ReconstructConfig, reconstruct_capture
from roboseek_ms.reconstruct.capture import CaptureConfig, DepthNoise, library_scene, load_capture, render_capture
from roboseek_ms.reconstruct.fusion import FusionConfig
from roboseek_ms.reconstruct.import_mesh import import_mesh
from roboseek_ms.reconstruct.metrics import joint_errors
from roboseek_ms.reconstruct.package import read_package
from roboseek_ms.reconstruct.preview import write_preview
from roboseek_ms.utils.flags import PositiveInt
from roboseek_ms.utils.io import check_output_path, save_atomic


@dataclass(frozen=True)
class CaptureCmd:
    """Place library objects on a table and render an RGB-D capture folder (CPU renderer,
    RealSense-style depth noise), with the ground truth for scoring."""

    objects: tuple[str, ...] = ("banana", "cup")
    """Library categories, laid out in a row along y."""
    out: Path = Path("captures/scene")
    seed: int = 0
    """Object shapes and the depth noise."""
    qpos: tuple[str, ...] = ()
    """Joint values as CATEGORY.JOINT=VALUE, e.g. drawer_cabinet.drawer_joint=0.15."""
    views: PositiveInt = 24
    width: PositiveInt = 640
    height: PositiveInt = 480
    masks: bool = True
    """Write instance masks (frames/<id>.mask.png)."""
    noise: bool = True
    """RealSense-style depth noise; --no-noise for exact depth."""
    overwrite: bool = False
    """Replace an existing --out folder (without it, an existing folder is refused)."""


@dataclass(frozen=True)
class ReconstructCmd:
    """Capture folder -> one asset package per object (TSDF fusion, segmentation, carved watertight
    solid, CoACD), with metrics against the ground truth when the capture has one."""

    capture: Positional[Path]
    """The capture folder."""
    out: Path = Path("assets/reconstructed")
    report: Path | None = None
    names: tuple[str, ...] = ()
    """Package names, one per object in segment order (default object_<id>)."""
    density: float = 400.0
    voxel_size: float = 0.0025
    preview: Path | None = None
    """PNG of the packages beside the ground truth."""
    overwrite: bool = False
    """Replace existing packages of the same names in --out."""

    def __post_init__(self):
        check_output_path(self.report)
        check_output_path(self.preview, "--preview", ".png")


@dataclass(frozen=True)
class ArticulateCmd:
    """Articulated package from two captures (closed, then opened) or from one and a template."""

    capture: Positional[Path]
    """The capture of the closed state."""
    out: Path = Path("assets/reconstructed/articulated")
    opened: Path | None = None
    """The opened state; without it --template is fitted to the one capture."""
    template: str | None = None
    """drawer, door_bottom, door_left or door_right: physical priors, and the fit for one capture."""
    name: str = "articulated"
    density: float = 400.0
    report: Path | None = None
    preview: Path | None = None
    overwrite: bool = False
    """Replace an existing package at --out."""

    def __post_init__(self):
        check_output_path(self.report)
        check_output_path(self.preview, "--preview", ".png")


@dataclass(frozen=True)
class ImportMeshCmd:
    """A mesh from an image-to-3D generator (GLB/OBJ/PLY) as a package, scaled and placed by
    aligning it to an object's depth points in a capture."""

    mesh: Positional[Path]
    """GLB, OBJ, PLY, STL or OFF."""
    capture: Positional[Path]
    """The capture whose depth places it."""
    out: Path = Path("assets/imported")
    name: str | None = None
    segment: int | None = None
    """Object id in the capture (the largest by default)."""
    density: float = 400.0
    report: Path | None = None
    overwrite: bool = False
    """Replace an existing package at --out/NAME."""

    def __post_init__(self):
        check_output_path(self.report)


def _refuse_existing(path: Path, overwrite: bool, what: str) -> None:
    """Before any work: an existing output is replaced only with --overwrite."""
    if path.exists() and not overwrite:
        raise FileExistsError(f"{what} {path} exists (pass --overwrite to replace it)")


def _parse_qpos(items) -> dict:
    out: dict = {}
    for it in items:
        try:
            key, val = it.split("=")
            cat, joint = key.split(".", 1)
            out.setdefault(cat, {})[joint] = float(val)
        except ValueError as e:
            raise ValueError(f"--qpos {it!r}: expected CATEGORY.JOINT=VALUE, e.g. drawer_cabinet.drawer_joint=0.15") from e
    return out


def run_capture(cfg: CaptureCmd) -> int:
    import time


    t = time.time()
    _refuse_existing(cfg.out, cfg.overwrite, "capture folder")
    qpos = _parse_qpos(cfg.qpos)
    unknown = set(qpos) - set(cfg.objects)
    if unknown:
        raise ValueError(f"--qpos names {sorted(unknown)}, which are not among --objects {list(cfg.objects)}")
    objs = library_scene(list(cfg.objects), seed=cfg.seed, qpos=qpos)
    ccfg = CaptureConfig(views=cfg.views, width=cfg.width, height=cfg.height, masks=cfg.masks,
                         noise=DepthNoise() if cfg.noise else None, seed=cfg.seed)
    out = render_capture(objs, cfg.out, ccfg, overwrite=cfg.overwrite)
    print(f"wrote {out}: {cfg.views} views {cfg.width}x{cfg.height} of {', '.join(cfg.objects)} "
          f"({time.time() - t:.1f} s)")
    return 0


def _print_objects(report: dict) -> None:
    cols = ("visible_chamfer_l1_mm", "visible_fscore_5mm", "full_chamfer_l1_mm", "volume_iou", "hulls", "seconds")
    print(f"{'object':22s} {'truth':20s} " + " ".join(f"{c:>12s}" for c in ("vis CD mm", "vis F@5", "full CD mm",
                                                                             "vol IoU", "hulls", "s")))
    for o in report["objects"]:
        m = o["metrics"]
        vals = [m.get(c) for c in cols]
        print(f"{o['name']:22s} {str(m.get('ground_truth', '-')):20s} "
              + " ".join(f"{v:12.3f}" if isinstance(v, float) else f"{str(v if v is not None else '-'):>12s}" for v in vals))


def run_reconstruct(cfg: ReconstructCmd) -> int:

    rcfg = ReconstructConfig(fusion=FusionConfig(voxel_size=cfg.voxel_size), density=cfg.density)
    if cfg.names:
        for name in cfg.names:
            _refuse_existing(cfg.out / name, cfg.overwrite, "asset package")
    # the report is rewritten after each package: complete only once all of them are written
    report = reconstruct_capture(cfg.capture, cfg.out, rcfg, names=list(cfg.names) or None, overwrite=cfg.overwrite,
                                 on_object=(lambda rep: save_atomic(rep, cfg.report)) if cfg.report else None)
    _print_objects(report)
    print(f"{len(report['objects'])} packages in {cfg.out} ({report['seconds']:.1f} s)")
    if cfg.preview:
        _preview_capture(cfg.preview, [o["package"] for o in report["objects"]], cfg.capture)
    return 0


def _preview_capture(png, packages, capture) -> None:

    rec = [(p, np.asarray(read_package(p)["capture_pose"]), {}) for p in packages]
    gt = load_capture(capture).ground_truth()
    truth = [(o["package"], np.asarray(o["pose"]), o.get("qpos", {})) for o in gt["objects"]] if gt else None
    print(f"preview: {write_preview(png, rec, truth)}")


def run_articulate(cfg: ArticulateCmd) -> int:

    acfg = ArticulationConfig(template=cfg.template)
    _refuse_existing(cfg.out, cfg.overwrite, "asset package")
    if cfg.opened is not None:
        report = build_articulated_package(cfg.capture, cfg.opened, cfg.out, cfg.name, acfg, cfg.density)
        truth = ground_truth_joint(cfg.opened)
    else:
        if cfg.template is None:
            raise ValueError("articulate: give --opened (a second capture) or --template for a single capture")
        report = fit_template(cfg.capture, cfg.template, cfg.out, cfg.name, acfg, density=cfg.density)
        truth = ground_truth_joint(cfg.capture)
    est = report["estimate_world"]
    if truth is not None:
        report["errors"] = joint_errors(est, truth)
        report["ground_truth_joint"] = truth
    j = report["joint"]
    print(f"{j['type']} joint, axis {np.round(est['axis'], 4).tolist()}, range {np.round(j['limits'], 4).tolist()}"
          + (f"; vs truth: axis {report['errors']['axis_error_deg']:.2f} deg, origin {report['errors']['origin_error_mm']:.1f} mm"
             if truth else "") + f" -> {report['package']}")
    if cfg.report:
        save_atomic(report, cfg.report)
    if cfg.preview:
        _preview_capture(cfg.preview, [report["package"]], cfg.capture)
    return 0


def run_import_mesh(cfg: ImportMeshCmd) -> int:

    name = cfg.name or cfg.mesh.stem
    _refuse_existing(cfg.out / name, cfg.overwrite, "asset package")
    report = import_mesh(cfg.mesh, cfg.capture, cfg.out / name, name=name, segment_id=cfg.segment, density=cfg.density)
    a = report["metrics"]["alignment"]
    print(f"{report['package']}: scale {a['scale']:.4f}, mean distance to the depth points {a['mean_distance_mm']:.2f} mm, "
          f"{report['metrics']['hulls']} hulls ({report['seconds']:.1f} s)")
    if cfg.report:
        save_atomic(report, cfg.report)
    return 0


COMMANDS = {"capture": (CaptureCmd, run_capture), "reconstruct": (ReconstructCmd, run_reconstruct),
            "articulate": (ArticulateCmd, run_articulate), "import-mesh": (ImportMeshCmd, run_import_mesh)}

