"""Build script of the acpo_msgs_py ament_python package (colcon and pip)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "acpo_msgs_py"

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
        "Topic contract of the ACPO stack: topic names, QoS profiles and array "
        "codecs on stock message types."
    ),
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={"console_scripts": []},
)
