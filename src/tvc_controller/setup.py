from setuptools import find_packages, setup

package_name = "tvc_controller"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy", "numba"],
    zip_safe=True,
    # colcon test runs pytest for a package that lists it as a test extra
    extras_require={"test": ["pytest", "pytest-timeout", "scipy"]},
    maintainer="TVC EMA developers",
    maintainer_email="dev@tvc-ema.local",
    description="PID position, PI current and DFF control of the TVC actuator.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "controller_node = tvc_controller.controller_node:main",
        ],
    },
)
