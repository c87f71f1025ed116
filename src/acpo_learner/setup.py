"""Build script of the acpo_learner ament_python package (colcon and pip)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "acpo_learner"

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
        "ACPO and constrained policy-optimisation baselines: learner core, offline "
        "runner, learner and executor nodes."
    ),
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={
        "console_scripts": [
            "acpo-train = acpo_learner.cli.train:main",
            "acpo-eval = acpo_learner.cli.evaluate:main",
            "acpo-plot = acpo_learner.cli.plot:main",
            "acpo-export = acpo_learner.cli.export:main",
            "acpo-inspect = acpo_learner.cli.inspect:main",
            "acpo-record = acpo_learner.cli.record:main",
            "acpo-stack = acpo_learner.nodes.stack:main",
            "stack = acpo_learner.nodes.stack:main",
            "learner_node = acpo_learner.nodes.learner_node:main",
            "policy_executor = acpo_learner.nodes.policy_executor:main",
        ]
    },
)
