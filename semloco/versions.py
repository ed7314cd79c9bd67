"""The package versions a result was made with, recorded beside it.

Training writes them into ``summary.json`` and every checkpoint, the benchmark into
``protocol.json``, so a figure can always be traced to the stack that produced it (the tested
stack is pinned in ``constraints.txt``).

Example:
    >>> from semloco.versions import package_versions
    >>> sorted(package_versions())[:3]
    ['mujoco', 'numpy', 'pinocchio']
"""

from __future__ import annotations

import platform
from importlib import metadata

RECORDED_PACKAGES: dict[str, str] = {
    "torch": "torch",
    "torchrl": "torchrl",
    "tensordict": "tensordict",
    "mujoco": "mujoco",
    "pinocchio": "pin",
    "numpy": "numpy",
    "semloco": "semloco",
}
"""Name in the record → distribution name on PyPI (Pinocchio's wheel is called ``pin``)."""


def package_versions() -> dict[str, str]:
    """``{name: version}`` of :data:`RECORDED_PACKAGES` and ``python``; ``"not installed"`` where a
    distribution is missing (e.g. semloco run from a source tree without ``pip install -e .``)."""
    versions = {"python": platform.python_version()}
    for name, dist in RECORDED_PACKAGES.items():
        try:
            versions[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions
