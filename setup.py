"""ament_python package pdtm_ros (colcon build) and pip-installable project (the `pdtm` command)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "pdtm_ros"
NODES = ["pdtc", "actuator_controller", "hydraulic_actuators", "building", "recorder", "hardware_bridge",
         "site_server", "lab_container"]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["fastdds_localhost.xml", "console/static/*.*", "console/static/vendor/uplot/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pdtm_ros maintainers",
    maintainer_email="pdtm-maintainers@example.com",
    description="ROS 2 emulator of a pseudo-dynamic structural test lab",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": ["pdtm = pdtm_ros.cli:main", "lab_device = pdtm_ros.hil.device:main"]
        + [f"{node} = pdtm_ros.nodes.{node}:main" for node in NODES],
    },
)
