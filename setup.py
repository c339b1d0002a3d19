"""ament_python package definition of dpcr_ros (colcon or pip)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "dpcr_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["weights/*.pt", "weights/*.md", "samples/*", "samples/**/*"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
    ],
    # what the node and the library import; the offline tools' own needs are extras (requirements-dev.txt has all)
    install_requires=["setuptools", "numpy", "scipy", "open3d", "torch"],
    extras_require={"train": ["pyyaml", "tqdm", "matplotlib"],  # train, build_dataset, evaluate, calibrate, plots
                    "bags": ["rosbags"],                        # bag_replay, bag_record, demo
                    "slam": ["kiss-slam==0.0.2", "evo==1.38.1"],  # the KISS-SLAM gate and its benchmark
                    "test": ["pytest"]},
    zip_safe=False,
    maintainer="dpcr_ros developers",
    maintainer_email="dpcr_ros@example.org",
    description="Decision PCR registration verification (SVC + KPConv decision model) as a ROS 2 node",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "verifier_node = dpcr_ros.ros.verifier_node:main",
            "verifier_lifecycle_node = dpcr_ros.ros.verifier_lifecycle_node:main",
            "train = dpcr_ros.train:main",
            "evaluate = dpcr_ros.evaluate:main",
            "register = dpcr_ros.cli.register:main",
            "simulate = dpcr_ros.cli.simulate:main",
            "build_dataset = dpcr_ros.cli.build_dataset:main",
            "bag_replay = dpcr_ros.ros.bag_tools:replay_main",
            "bag_record = dpcr_ros.ros.bag_tools:record_main",
            "demo = dpcr_ros.ros.demo:main",
        ],
    },
)
