from glob import glob

from setuptools import find_packages, setup

package_name = "proxy_builder_node"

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
    description="Publishes the scene proxy (mesh + sample points) from a file or a pre-flight.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "proxy_builder = proxy_builder_node.node:main",
        ],
    },
)
