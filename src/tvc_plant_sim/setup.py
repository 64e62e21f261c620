import glob

from setuptools import find_packages, setup

package_name = "tvc_plant_sim"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", sorted(glob.glob("config/*.yaml"))),
    ],
    install_requires=["setuptools", "numpy", "numba", "scipy", "pyyaml"],
    zip_safe=True,
    # colcon test runs pytest for a package that lists it as a test extra
    extras_require={"test": ["pytest", "pytest-timeout"]},
    maintainer="TVC EMA developers",
    maintainer_email="dev@tvc-ema.local",
    description="Simulated TVC actuator-pendulum rig (linear and nonlinear models).",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "plant_node = tvc_plant_sim.plant_node:main",
        ],
    },
)
