from setuptools import find_packages, setup

package_name = "bldc_core"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy"],
    zip_safe=True,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="Pure-Python core of bldc-icl (no rclpy).",
    license="MIT",
    entry_points={"console_scripts": ["bldc = bldc_core.cli:main"]},
)
