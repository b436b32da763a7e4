"""Package discovery for pss-drake's folder layout; the metadata lives in pyproject.toml.

Three top-level folders are subpackages of ``pss_drake`` (the layers of the README's layout):
``systems/`` is ``pss_drake.systems``, ``diagrams/`` is ``pss_drake.diagrams`` and ``models/``
is ``pss_drake.models``. Every package below each folder is found, so a new subpackage ships
without a listing to update.
"""

from setuptools import find_packages, setup

FOLDERS = {
    "pss_drake": "pss_drake",
    "pss_drake.systems": "systems",
    "pss_drake.diagrams": "diagrams",
    "pss_drake.models": "models",
}
"""Each installed package and the folder it lives in."""


def discover() -> list[str]:
    """Every package of :data:`FOLDERS` and the packages below them."""
    packages = []
    for package, folder in FOLDERS.items():
        packages.append(package)
        packages.extend(f"{package}.{sub}" for sub in find_packages(folder))
    return packages


setup(package_dir=FOLDERS, packages=discover())
