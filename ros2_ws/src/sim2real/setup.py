from setuptools import setup

package_name = "sim2real"

setup(
    name=package_name,
    version="0.1.0",
    packages=[package_name],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy", "scipy", "matplotlib"],
    zip_safe=False,
    maintainer="bldc-icl developers",
    maintainer_email="dev@bldc-icl.example.com",
    description="Sim-to-real gap diagnosis: calibration, residual localisation, effect fitting and ranking (bldc diagnose).",
    license="MIT",
)
