"""A torchvision weights entry -> the local file of its weights: a given path, the torch hub cache,
or, when online, a download through torchvision's own weights API (its progress bar and hash check)."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from urllib.parse import urlparse

import torch
from torchvision.models import WeightsEnum

from stipgraph.errors import InputError

OFFLINE_ENV = "STIPGRAPH_OFFLINE"
"""Set to 1 (or true/yes) to forbid every download, as `--offline` does."""
DOWNLOAD_TIMEOUT_S = 60.0
"""Seconds a stalled connection may wait before the download fails (no network means a clear error, not a hang)."""


def offline_mode(offline: bool = False) -> bool:
    """True when downloads are forbidden: by the caller, or by STIPGRAPH_OFFLINE in the environment."""
    return bool(offline) or os.environ.get(OFFLINE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def file_name(weights: WeightsEnum) -> str:
    """The file name torchvision gives these weights in the hub cache (the URL's last part)."""
    return Path(urlparse(weights.url).path).name


def hub_path(weights: WeightsEnum) -> Path:
    """Where the torch hub cache keeps these weights: $TORCH_HOME/hub/checkpoints/<file name>."""
    return Path(torch.hub.get_dir()) / "checkpoints" / file_name(weights)


def _reason(error: BaseException) -> str:
    return (str(error).strip() or type(error).__name__).splitlines()[0]


def weights_file(weights: WeightsEnum, given: str | Path | None, what: str, option: str,
                 offline: bool = False) -> Path:
    """The file holding `weights` (`what` names them in messages, `option` is the flag that passes a file).

    A `given` file is used as it is. Otherwise the hub cache is looked in, and a missing file is
    fetched with `weights.get_state_dict(progress=True, check_hash=True)` unless downloads are off
    (`offline_mode`); a failed or forbidden download is one InputError naming the file to provide.
    """
    if given is not None:
        path = Path(given)
        if not path.is_file():
            raise InputError(f"{what} weights not found (the file given with {option})", path)
        return path
    path = hub_path(weights)
    if path.is_file():
        return path
    provide = f"put {file_name(weights)} ({weights.url}) at {path} or pass it with {option} FILE"
    if offline_mode(offline):
        raise InputError(f"{what} weights not found and downloads are off (--offline or {OFFLINE_ENV}=1), so "
                         f"nothing is downloaded: {provide}", path)
    previous = socket.getdefaulttimeout()
    socket.setdefaulttimeout(DOWNLOAD_TIMEOUT_S)
    try:
        weights.get_state_dict(progress=True, check_hash=True)
    except Exception as error:  # URLError, a hash mismatch (RuntimeError), a full disk: all one message
        path.unlink(missing_ok=True)
        raise InputError(f"could not download the {what} weights ({_reason(error)}); {provide}", path) from None
    finally:
        socket.setdefaulttimeout(previous)
    if not path.is_file():
        raise InputError(f"the download of the {what} weights left no file; {provide}", path)
    return path
