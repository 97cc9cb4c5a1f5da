"""ament_python package physreflect_ros: builds with colcon in a ROS 2 workspace and with pip in a venv."""

from __future__ import annotations

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "physreflect_ros"

# One console script per node (module, node name and executable share one name), plus the CLI.
# Only nodes whose module exists get an executable, so the package installs at every stage of work.
_HERE = Path(__file__).resolve().parent
NODES = tuple(
    n
    for n in (
        "perception_state",
        "policy_sampler",
        "feasibility_scorer",
        "reflector",
        "arm_driver",
        "recorder",
        "episode_manager",
        "trajectory_bridge",
    )
    if (_HERE / PACKAGE / "nodes" / f"{n}.py").is_file()
)

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    package_data={PACKAGE: ["sim/assets/*.xml", "fastdds_loopback.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", glob("params/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="physreflect developers",
    maintainer_email="dev@physreflect.invalid",
    description="PhysReflect-VLA for ROS 2: feasibility-filtered, reflection-guided VLA execution.",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "physreflect = physreflect_ros.cli.main:main",
            *[f"{n} = {PACKAGE}.nodes.{n}:main" for n in NODES],
        ],
    },
)
