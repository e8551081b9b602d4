"""Only the package list is computed here (the rest is pyproject.toml): ``runtime/`` is installed as
``hierloc``, so setuptools' ``packages.find`` would name its packages ``runtime.*``; this finds them
under ``runtime/`` and names them ``hierloc.*``, so no hand-kept list can forget a new one."""

from setuptools import find_packages, setup

setup(
    packages=[
        "hierloc",
        *(f"hierloc.{name}" for name in find_packages("runtime")),
        "hierloc.profiles",
        "hierloc.models",
        "hierloc_export",
    ]
)
