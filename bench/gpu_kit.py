"""Build the site-packages kit that lets ``bench/gpu_check.sh`` run on a bare, offline GPU machine.

The GPU machine has Python, CUDA torch, numpy, scipy, matplotlib, pytest, ... but not SAPIEN,
ManiSkill, gymnasium, tyro and their small dependencies. This script downloads the wheels of
exactly the versions installed in the interpreter that runs it (the project's venv), for the GPU
machine's Python and x86-64 Linux, unpacks them into one site folder, drops the bulk that no code
on our GPU/training path reads, and writes

    <out>/site.tar.xz      the site folder (extract with ``tar -xJf site.tar.xz -C /tmp/site``)
    <out>/MANIFEST.json    packages, versions, wheels, python version, sizes, what was trimmed

    .venv/bin/python bench/gpu_kit.py --python-version 3.12 --out .gpu_kit

The package list is what ``import roboseek_ms``, the Reach env on physx_cpu/physx_cuda,
``roboseek_ms.cli train`` / ``eval-actuator`` and pytest of tests/test_gpu.py and
tests/test_assets.py import, less what the GPU machine already has (IPython, for one, is imported
by ManiSkill's camera module through IPython.display; GitPython, mplib and imageio-ffmpeg are
never imported on these paths). ``--extra NAME`` adds more.

SAPIEN's GPU physics also needs libPhysXGpu_64.so, which SAPIEN fetches from GitHub on first use
(into ~/.sapien/physx/<physx version>/) and which no PyPI wheel ships. Where you have that file
(or the linux-so.zip that holds it), ``--physx-gpu FILE`` copies it into ``<out>/physx/``, and
gpu_check.sh puts it where SAPIEN looks. Without it the GPU tests cannot run offline.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata as md
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
import zipfile
from fnmatch import fnmatch
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# distribution names; versions are read from the running interpreter's installed packages
PACKAGES = [
    "sapien",
    "mani-skill",
    "gymnasium",
    "farama-notifications",  # gymnasium
    "dacite",  # mani_skill.envs.sapien_env
    "defusedxml",  # mani_skill.utils.building (imported by mani_skill.envs)
    "ipython",  # mani_skill.utils.visualization.jupyter_utils: IPython.display
    "traitlets",  # IPython
    "pytorch-kinematics",  # mani_skill.agents.controllers (pd_ee_pose)
    "arm-pytorch-utilities",  # pytorch_kinematics
    "pytorch-seed",  # pytorch_kinematics, arm_pytorch_utilities
    "transforms3d",  # sapien, mani_skill
    "trimesh",  # mani_skill, roboseek_ms.agents.urdf_builder, roboseek_ms.reconstruct.objects, tests
    "tabulate",  # mani_skill (the GPU machine may have it; small)
    "tyro",  # roboseek_ms.cli
    "docstring-parser",  # tyro
    "typeguard",  # tyro
]

PLATFORMS = ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"]

# (pattern relative to the site folder, why it can go, strings that would mean roboseek_ms uses it).
# A pattern ending in "/" drops a folder; "**/" matches at any depth; "BIG:" drops the non-.py
# files over 64 KiB below that folder.
TRIM = [
    ("mani_skill/assets/robots/", "ManiSkill's own robots' meshes/URDFs; ours are built by roboseek_ms.agents",
     ["assets/robots", "PACKAGE_ASSET_DIR"]),
    ("mani_skill/assets/environment_maps/", "HDR environment maps, only for ManiSkill's ray-traced scenes",
     ["environment_maps"]),
    ("mani_skill/assets/*.glb", "ManiSkill2 demo scene meshes", ["maniskill2-scene"]),
    ("BIG:mani_skill/utils/scene_builder/", "tables/kitchens/ReplicaCAD meshes and maps of ManiSkill's scene builders",
     ["scene_builder", "SceneBuilder"]),
    ("BIG:mani_skill/utils/building/", "floor textures of ManiSkill's ground builder",
     ["build_ground", "mani_skill.utils.building"]),
    ("mani_skill/examples/", "ManiSkill's example scripts and baselines", ["mani_skill.examples"]),
    ("sapien/sensor/assets/patterns/", "IR patterns of SAPIEN's simulated stereo depth sensor",
     ["StereoDepth", "sapien.sensor"]),
    ("sapien/include/", "C++ headers", []),
    # sapien/oidn_library stays: libsvulkan2.so links libOpenImageDenoise.so.2 (and it the core)
    ("**/*.dylib", "macOS libraries", []),
    ("**/__pycache__/", "bytecode (rebuilt at import)", []),
]


class KitError(RuntimeError):
    pass


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return str(n)


def installed_version(name: str) -> str:
    try:
        return md.version(name)
    except md.PackageNotFoundError:
        raise KitError(f"{name} is not installed in {sys.executable}; run this script with the project's "
                       "venv (.venv/bin/python bench/gpu_kit.py ...)") from None


def download(name: str, version: str, python_version: str, dest: Path) -> Path:
    before = set(dest.iterdir())
    # a local version label (torch's "+cpu") never reaches PyPI
    spec = f"{name}=={version.split('+')[0]}"
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
           "--python-version", python_version, "--implementation", "cp",
           *[a for p in PLATFORMS for a in ("--platform", p)], "-d", str(dest), "-q", spec]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=dest)  # no stray pip.py in the cwd
    if r.returncode != 0:
        raise KitError(f"pip could not download {spec} for CPython {python_version} on {'/'.join(PLATFORMS)} "
                       f"(exit {r.returncode}).\ncommand: {' '.join(cmd)}\n{(r.stderr or r.stdout).strip()[-2000:]}")
    new = [p for p in set(dest.iterdir()) - before if p.suffix == ".whl"]
    if not new:  # already there from an earlier package (should not happen with --no-deps)
        stem = name.replace("-", "_").lower()
        new = [p for p in dest.glob("*.whl") if p.name.lower().startswith(stem + "-")]
    if len(new) != 1:
        raise KitError(f"pip download {spec} left {len(new)} wheels in {dest}: {[p.name for p in new]}")
    return new[0]


def unpack(wheel: Path, site: Path) -> None:
    """Install a wheel by unzipping it: X.data/purelib and X.data/platlib go to the site root,
    the rest of X.data (scripts, headers, data) is dropped; file modes are kept."""
    with zipfile.ZipFile(wheel) as z:
        for info in z.infolist():
            parts = info.filename.split("/")
            if parts[0].endswith(".data"):
                if len(parts) < 3 or parts[1] not in ("purelib", "platlib"):
                    continue
                rel = "/".join(parts[2:])
            else:
                rel = info.filename
            if not rel or rel.endswith("/"):
                continue
            target = site / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            with z.open(info) as src, open(target, "wb") as dst:
                shutil.copyfileobj(src, dst)
            mode = (info.external_attr >> 16) & 0o777
            if mode:
                os.chmod(target, mode | 0o644)


def tree_size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def roboseek_sources() -> dict[str, str]:
    return {str(p.relative_to(REPO)): p.read_text(errors="replace") for p in (REPO / "roboseek_ms").rglob("*.py")}


def check_unused(telltales: list[str], sources: dict[str, str], what: str) -> None:
    for rel, text in sources.items():
        for t in telltales:
            if t in text:
                raise KitError(f"refusing to drop {what}: {rel} mentions {t!r}; keep it (edit TRIM in "
                               "bench/gpu_kit.py) or check that the use is not on the GPU path")


def trim(site: Path) -> list[dict]:
    sources = roboseek_sources()
    dropped = []
    for pattern, why, telltales in TRIM:
        check_unused(telltales, sources, pattern)
        if pattern.startswith("BIG:"):
            base = site / pattern[4:]
            victims = [p for p in base.rglob("*") if p.is_file() and p.suffix not in (".py", ".pyi")
                       and p.stat().st_size > 64 * 1024] if base.exists() else []
        elif pattern.startswith("**/"):
            tail = pattern[3:]
            if tail.endswith("/"):
                victims = [p for p in site.rglob(tail.rstrip("/")) if p.is_dir()]
            else:
                victims = [p for p in site.rglob("*") if p.is_file() and fnmatch(p.name, tail)]
        elif pattern.endswith("/"):
            victims = [site / pattern.rstrip("/")]
        else:
            victims = list(site.glob(pattern))
        size = 0
        for v in victims:
            if not v.exists():
                continue
            size += tree_size(v)
            shutil.rmtree(v) if v.is_dir() else v.unlink()
        dropped.append({"pattern": pattern, "why": why, "bytes": size, "count": len(victims)})
    return dropped


def write_archive(site: Path, archive: Path, preset: int) -> None:
    tmp = archive.with_name(f".{archive.name}.tmp-{os.getpid()}")

    def clean(ti: tarfile.TarInfo) -> tarfile.TarInfo:
        ti.uid = ti.gid = 0
        ti.uname = ti.gname = "root"
        return ti

    try:
        with tarfile.open(tmp, "w:xz", preset=preset) as tar:
            for p in sorted(site.rglob("*")):
                if p.is_file() and not p.is_symlink():
                    tar.add(p, arcname=str(p.relative_to(site)), filter=clean, recursive=False)
        os.replace(tmp, archive)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def add_physx_gpu(src: Path, out: Path) -> dict:
    """Copy libPhysXGpu_64.so (or the linux-so.zip holding it) into <out>/physx/."""
    import sapien

    if not src.is_file():
        raise KitError(f"--physx-gpu {src}: no such file")
    dest_dir = out / "physx"
    dest_dir.mkdir(parents=True, exist_ok=True)
    if src.suffix == ".zip":
        with zipfile.ZipFile(src) as z:
            names = [n for n in z.namelist() if n.endswith("libPhysXGpu_64.so")]
            if not names:
                raise KitError(f"--physx-gpu {src}: the zip holds no libPhysXGpu_64.so")
            tmp = dest_dir / ".libPhysXGpu_64.so.tmp"
            with z.open(names[0]) as f, open(tmp, "wb") as g:
                shutil.copyfileobj(f, g)
    else:
        tmp = dest_dir / ".libPhysXGpu_64.so.tmp"
        shutil.copyfile(src, tmp)
    os.replace(tmp, dest_dir / "libPhysXGpu_64.so")
    (dest_dir / "VERSION").write_text(sapien.physx.version() + "\n")
    so = dest_dir / "libPhysXGpu_64.so"
    return {"file": "physx/libPhysXGpu_64.so", "physx_version": sapien.physx.version(), "bytes": so.stat().st_size}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--python-version", default="3.12", help="the GPU machine's Python, e.g. 3.12 (default)")
    ap.add_argument("--out", type=Path, default=Path(".gpu_kit"), help="output folder (default .gpu_kit)")
    ap.add_argument("--extra", action="append", default=[], metavar="NAME",
                    help="another installed distribution to add (repeatable)")
    ap.add_argument("--max-mib", type=float, default=40.0, help="fail when the archive is larger (default 40)")
    ap.add_argument("--xz-preset", type=int, default=6)
    ap.add_argument("--physx-gpu", type=Path, default=None,
                    help="libPhysXGpu_64.so or linux-so.zip for SAPIEN's GPU physics (see above)")
    ap.add_argument("--keep-site", action="store_true", help="keep the unpacked site folder at <out>.site")
    args = ap.parse_args(argv)

    t0 = time.time()
    out: Path = args.out
    names = list(dict.fromkeys(PACKAGES + args.extra))
    versions = {n: installed_version(n) for n in names}

    with tempfile.TemporaryDirectory(prefix="gpu_kit_") as tmpd:
        wheels_dir, site = Path(tmpd) / "wheels", Path(tmpd) / "site"
        wheels_dir.mkdir()
        site.mkdir()
        packages = []
        for n in names:
            print(f"download {n}=={versions[n]} (cp{args.python_version.replace('.', '')})", flush=True)
            whl = download(n, versions[n], args.python_version, wheels_dir)
            packages.append({"name": n, "version": versions[n], "wheel": whl.name, "wheel_bytes": whl.stat().st_size})
        for p in packages:
            unpack(wheels_dir / p["wheel"], site)
        unpacked = tree_size(site)
        dropped = trim(site)
        kept = tree_size(site)
        print(f"unpacked {human(unpacked)}, trimmed {human(unpacked - kept)}, kept {human(kept)}; compressing",
              flush=True)
        out.mkdir(parents=True, exist_ok=True)
        archive = out / "site.tar.xz"
        write_archive(site, archive, args.xz_preset)
        if args.keep_site:
            dest = out.with_name(out.name + ".site")
            shutil.rmtree(dest, ignore_errors=True)
            shutil.copytree(site, dest)

    size = archive.stat().st_size
    physx = add_physx_gpu(args.physx_gpu, out) if args.physx_gpu else None
    manifest = {
        "python_version": args.python_version,
        "implementation": "cp",
        "platforms": PLATFORMS,
        "built_with": f"Python {sys.version.split()[0]}",
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "packages": packages,
        "unpacked_bytes": unpacked,
        "trimmed": dropped,
        "site_bytes": kept,
        "archive": archive.name,
        "archive_bytes": size,
        "archive_sha256": sha256(archive),
        "physx_gpu": physx,
        "extract": "mkdir -p /tmp/site && tar -xJf site.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site",
    }
    write_json_atomic(out / "MANIFEST.json", manifest)
    print(f"{archive}: {human(size)} ({size} bytes), {len(packages)} packages, {time.time() - t0:.0f} s")
    if physx is None:
        print("note: no --physx-gpu given: SAPIEN's GPU physics needs libPhysXGpu_64.so (it downloads it from "
              "GitHub on first use, which an offline machine cannot)")
    if size > args.max_mib * 1024 * 1024:
        print(f"error: the archive is {human(size)}, over the {args.max_mib:g} MiB limit", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KitError as e:
        print(f"gpu_kit: error: {e}", file=sys.stderr)
        sys.exit(2)
