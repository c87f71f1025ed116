"""Build script of the acpo_msgs_py ament_python package (colcon and pip)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "acpo_msgs_py"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={PACKAGE: ["fastdds_profiles.xml"]},  # acpo_msgs_py/middleware.py
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,  # the Fast DDS profile is read from its path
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
