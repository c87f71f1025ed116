"""Build script of the safe_sim_bridge ament_python package (colcon and pip)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "safe_sim_bridge"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ACPO stack maintainers",
    maintainer_email="maintainers@acpo-stack.org",
    description=(
        "MuJoCo safety tasks compatible with Safety-Gymnasium, and the ROS 2 simulation node."
    ),
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={"console_scripts": ["sim_node = safe_sim_bridge.sim_node:main"]},
)
