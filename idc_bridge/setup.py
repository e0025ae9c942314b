import os
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "idc_bridge"
data_files = [
    ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
    (f"share/{PACKAGE}", ["package.xml"]),
    (f"share/{PACKAGE}/launch", ["launch/idc_car.launch.py"]),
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
    description="Vehicle and simulation bridge for Integrated Decision and Control: CAN interface with DBC, RTK to map frame, ego-state fusion, SUMO co-simulation, command gate and a simulated vehicle.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "bridge = idc_bridge.bridge_node:main",
            "vehicle_sim = idc_bridge.vehicle_sim_node:main",
            "viz = idc_bridge.viz_node:main",
        ],
    },
)
