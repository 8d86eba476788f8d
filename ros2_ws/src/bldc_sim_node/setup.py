from setuptools import setup

package_name = "bldc_sim_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=["bldc_sim", "bldc_sim_node"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy"],
    zip_safe=True,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="BLDC simulator and sim node.",
    license="MIT",
    entry_points={"console_scripts": ["sim_node = bldc_sim_node.node:main"]},
)
