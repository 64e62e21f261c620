"""The packages' installed configuration files, found through the ament index.

Each package installs its ``config/`` into ``share/<package>/config`` (``setup.py``
``data_files``); a tool or node asks for a file by package and name instead of a path into the
source tree, so the same call works from an installed workspace and in CI.
"""

from __future__ import annotations

import os

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

from tvc_common.errors import InvalidParameter

__all__ = ["config_file"]


def config_file(package: str, name: str) -> str:
    """Path of ``share/<package>/config/<name>`` in the installed workspace.

    Raises :class:`~tvc_common.errors.InvalidParameter` (one line, what to do) when the
    package is not installed or the file is not part of it.
    """
    try:
        share = get_package_share_directory(package)
    except PackageNotFoundError:
        raise InvalidParameter(f"package {package!r} is not installed (build the workspace and "
                               "source install/setup.sh, or scripts/env.sh)") from None
    path = os.path.join(share, "config", name)
    if not os.path.isfile(path):
        raise InvalidParameter(f"{path}: no such configuration file in {package!r} "
                               "(rebuild the workspace)")
    return path
