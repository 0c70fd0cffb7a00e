"""The ament_python package ``visform`` (colcon builds it): ``ros2 run visform follower`` and ``ros2 run visform sim``.

It installs no Python code of its own: the executables run ``visform.ros.cli``'s ``ros2`` commands from the
visform Python package (``pip install 'visform[vision]'`` next to your distribution's rclpy; docs/ros.md).
"""

from setuptools import setup

PACKAGE = "visform"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/visform"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", ["../launch/formation.launch.py"]),  # ros2 launch visform formation.launch.py
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="visform",
    maintainer_email="visform@example.invalid",
    description="visform's ROS 2 follower and simulator nodes",
    license="BSD-3-Clause",
    entry_points={"console_scripts": [
        "follower = visform.ros.cli:ros2_run_follower",
        "sim = visform.ros.cli:ros2_run_sim",
    ]},
)
