from glob import glob

from setuptools import find_packages, setup

package_name = "sim_camera_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", glob("config/*.yaml")),
        (f"share/{package_name}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="Recon planner maintainers",
    maintainer_email="maintainers@recon-planner.org",
    description="Simulation fake of the drone's camera driver: renders the simulated vehicle's photos "
                "at their true poses and publishes them.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim_camera = sim_camera_node.node:main",
        ],
    },
)
