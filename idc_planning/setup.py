import os
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "idc_planning"
# The repository's config/ holds every package's files; each package installs its own under
# share/<package>/config (idc_planning.resources finds them there in an installed workspace).
_REPO = Path(__file__).resolve().parent
_CONFIG = _REPO.parent / "config"


def config_files(*patterns: str) -> list[tuple[str, list[str]]]:
    """data_files entries installing the config files matching ``patterns`` (globs relative to config/)."""
    by_folder: dict[str, list[str]] = {}
    for pattern in patterns:
        for path in sorted(_CONFIG.glob(pattern)):
            if path.is_file():
                dest = f"share/{PACKAGE}/{path.parent.relative_to(_CONFIG.parent).as_posix()}"
                by_folder.setdefault(dest, []).append(os.path.relpath(path, _REPO))
    return sorted(by_folder.items())


data_files = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
    *config_files("scenarios/*.yaml", "planner.yaml"),
]


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=data_files,
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="IDC maintainers",
    maintainer_email="idc@example.com",
    description=(
        "Static path planning for Integrated Decision and Control: scenario model, cubic Bezier "
        "candidate paths, path queries and the planner node."
    ),
    license="Apache-2.0",
    entry_points={"console_scripts": ["planner = idc_planning.planner_node:main"]},
)
