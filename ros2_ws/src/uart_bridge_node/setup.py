from setuptools import setup

package_name = "uart_bridge_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=["uart_link", "uart_bridge_node"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy", "pyserial"],
    zip_safe=True,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="UART bridge (MCP over ASPEP) to the EVSPIN32G4 drive, with a board emulator.",
    license="MIT",
    entry_points={"console_scripts": ["uart_bridge_node = uart_bridge_node.node:main"]},
)
