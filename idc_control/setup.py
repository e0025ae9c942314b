import os
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "idc_control"
data_files = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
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
    description="Dynamic optimal tracking for Integrated Decision and Control: vehicle and prediction models, observation encoder, constraints, actor/critic runtime, QP shield and the 10 Hz tracker node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "tracker = idc_control.tracker_node:main",
        ],
    },
)
