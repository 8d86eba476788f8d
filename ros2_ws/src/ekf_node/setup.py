from setuptools import setup

package_name = "ekf_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=["ekf", "ekf_node"],
    package_data={"ekf": ["default_config.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml", "ekf/default_config.json"]),
    ],
    install_requires=["setuptools", "numpy", "scipy"],
    zip_safe=False,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="EKF speed estimator baseline and its node.",
    license="MIT",
    entry_points={"console_scripts": ["ekf_node = ekf_node.node:main"]},
)
