from setuptools import setup

package_name = "bldc_tools"

setup(
    name=package_name,
    version="0.1.0",
    packages=["bldc_tools"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    # mcap (writer/reader), rosbags (schemas, CDR without rclpy, independent reader), yaml, matplotlib
    install_requires=["setuptools", "numpy", "mcap", "rosbags", "pyyaml", "matplotlib"],
    zip_safe=True,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="MCAP recorder/replay nodes, bag tools, report, launcher, demo and pipeline bench.",
    license="MIT",
    entry_points={"console_scripts": [
        "recorder = bldc_tools.recorder:main",
        "replay = bldc_tools.replay:main",
    ]},
)
