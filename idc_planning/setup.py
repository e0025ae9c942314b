import os
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "idc_planning"
data_files = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
]
# The repository's config/ (scenarios, ROS parameter files, DBC, trained models) is installed once, here,
# so that an installed workspace finds it under share/idc_planning/config.
_CONFIG = Path(__file__).resolve().parent.parent / "config"
for folder in sorted({p.parent for p in _CONFIG.rglob("*") if p.is_file()}):
    rel = folder.relative_to(_CONFIG.parent)
    data_files.append(
        (f"share/{PACKAGE}/{rel}", [os.path.relpath(p, Path(__file__).parent) for p in sorted(folder.iterdir()) if p.is_file()])
    )


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=data_files,
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="IDC maintainers",
    maintainer_email="idc@example.com",
    description="Static path planning for Integrated Decision and Control: scenario model, cubic Bezier candidate paths, path queries and the planner node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "planner = idc_planning.planner_node:main"
        ],
    },
)
