from setuptools import find_packages, setup

package_name = "tvc_common"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy", "pyyaml"],
    zip_safe=True,
    # colcon test runs pytest for a package that lists it as a test extra
    extras_require={"test": ["pytest", "pytest-timeout"]},
    maintainer="TVC EMA developers",
    maintainer_email="dev@tvc-ema.local",
    description="What the three TVC packages share: the paper's table, the topic contract, "
                "the trace type, the parameters file, errors, atomic output, the node runtime.",
    license="Apache-2.0",
)
