from glob import glob

from setuptools import setup

package_name = "icl_estimator_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=["icl", "icl_estimator_node"],
    package_data={"icl": ["checkpoints/*.pt", "checkpoints/*.onnx"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/checkpoints", glob("icl/checkpoints/*.pt") + glob("icl/checkpoints/*.onnx")),
    ],
    install_requires=["setuptools", "numpy", "torch"],
    zip_safe=False,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="In-context-learning transformer speed estimator and its ROS 2 node.",
    license="MIT",
    entry_points={"console_scripts": ["icl_estimator_node = icl_estimator_node.node:main"]},
)
