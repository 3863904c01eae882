"""ManiSkill asks with ``input()`` before downloading missing assets. This project never
downloads at run time and never waits on a prompt: the question is answered with an error."""

from __future__ import annotations


class AssetDownloadRefused(RuntimeError):
    pass


def _refuse(message: str) -> bool:
    raise AssetDownloadRefused(
        f"ManiSkill wants to download assets ({message.strip()}); roboseek_ms never downloads at run "
        "time. Put the assets in place beforehand (python -m mani_skill.utils.download_asset ID) "
        "or use an environment that needs none."
    )


def install() -> None:
    from mani_skill.utils import download_asset

    download_asset.prompt_yes_no = _refuse


install()
