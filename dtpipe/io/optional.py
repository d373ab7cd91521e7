"""Optional dependencies of the format modules, imported where a file of their type is read or written."""

from __future__ import annotations

import importlib

from dtpipe.errors import MissingDependency


def require(module: str, package: str):
    """Import an optional dependency, or fail saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingDependency(
            f"reading/writing this file type needs '{module}': pip install {package}"
        ) from err
