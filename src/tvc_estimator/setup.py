import glob

from setuptools import find_packages, setup

package_name = "tvc_estimator"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", sorted(glob.glob("config/*.yaml"))),
        # command-line tools on PATH once install/setup.sh is sourced
        ("bin", sorted(glob.glob("bin/*"))),
    ],
    install_requires=["setuptools", "numpy", "numba", "scipy", "pyyaml", "rosbags",
                      "matplotlib", "npTDMS", "h5py", "control"],
    zip_safe=True,
    # colcon test runs pytest for a package that lists it as a test extra
    extras_require={"test": ["pytest", "pytest-timeout"]},
    maintainer="TVC EMA developers",
    maintainer_email="dev@tvc-ema.local",
    description="The paper's estimation experiments, model report and mismatch diagnosis.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "recorder = tvc_estimator.ros.recorder_node:main",
            "replay = tvc_estimator.ros.replay_node:main",
            "estimator_node = tvc_estimator.ros.estimator_node:main",
        ],
    },
)
