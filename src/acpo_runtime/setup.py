"""Build script of the acpo_runtime ament_python package (colcon and pip)."""

from setuptools import find_packages, setup

PACKAGE = "acpo_runtime"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ACPO stack maintainers",
    maintainer_email="maintainers@acpo-stack.org",
    description=(
        "Light policy runtime for robots: a trained ACPO policy file acted on with numpy "
        "(no torch, no MuJoCo), and a deployment node on plain observation and action topics."
    ),
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={"console_scripts": ["deploy_node = acpo_runtime.deploy_node:main"]},
)
