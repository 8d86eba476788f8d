from glob import glob

from setuptools import setup

package_name = "bldc_bringup"

setup(
    name=package_name,
    version="0.1.0",
    packages=["bldc_bringup"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="Launch files and parameter YAML for the bldc-icl nodes.",
    license="MIT",
)
