from glob import glob

from setuptools import find_packages, setup

package_name = "view_planner_node"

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
    description="Plans acquisitions (PlanAcquisition action) guided by the reconstructability predictor.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "view_planner = view_planner_node.node:main",
        ],
    },
)
