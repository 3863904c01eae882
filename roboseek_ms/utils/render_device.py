"""Whether SAPIEN finds a Vulkan render device, and if not, what to install."""

from __future__ import annotations

import os
import subprocess

INSTALL_HINT = (
    "SAPIEN found no Vulkan render device: install the Vulkan loader and Mesa's lavapipe "
    "(apt-get install libvulkan1 mesa-vulkan-drivers; SAPIEN needs Mesa >= 24.3, on Debian 12 from "
    "bookworm-backports: apt-get install -t bookworm-backports mesa-vulkan-drivers) or run `make setup`"
)


class RenderDeviceMissing(RuntimeError):
    pass


def _mesa_version() -> str | None:
    try:
        out = subprocess.run(
            ["dpkg-query", "-W", "-f=${Version}", "mesa-vulkan-drivers"], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def render_device_problem() -> str | None:
    """None when a render device is available, else one line saying what is missing."""
    try:
        import sapien

        sapien.render.RenderSystem()
    except Exception as e:  # SAPIEN raises RuntimeError("failed to find a rendering device")
        mesa = _mesa_version()
        extra = f" (installed mesa-vulkan-drivers: {mesa})" if mesa else " (mesa-vulkan-drivers is not installed)"
        if os.environ.get("VK_ICD_FILENAMES"):
            extra += f"; VK_ICD_FILENAMES={os.environ['VK_ICD_FILENAMES']} is set"
        return f"{INSTALL_HINT}{extra}; SAPIEN said: {e}"
    return None


def require_render_device() -> None:
    problem = render_device_problem()
    if problem is not None:
        raise RenderDeviceMissing(problem)
