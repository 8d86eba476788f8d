"""Where the launch files and parameter YAML live, for `bldc up` (pip-only machines without ros2launch).

Editable/pip installs find them beside this package (the source tree); a colcon install finds them in
the package's share directory. Both the launch files and `bldc up` read the same YAML.
"""

from __future__ import annotations

from pathlib import Path


def share_dir() -> Path:
    here = Path(__file__).resolve().parent.parent
    if (here / "config").is_dir():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("bldc_bringup"))
    except Exception as exc:  # noqa: BLE001 - ament index absent or package unknown
        raise FileNotFoundError(f"bldc_bringup config not found beside {here} nor in the ament index") from exc


def config_path(name: str) -> Path:
    """config/<name>.yaml (name 'sim' or 'hw', or a path to any params YAML)."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return p
    path = share_dir() / "config" / f"{name}.yaml"
    if not path.exists():
        raise FileNotFoundError(f"no parameter file {path}; choose sim or hw, or give a YAML path")
    return path


def launch_path(name: str) -> Path:
    return share_dir() / "launch" / f"{name}.launch.py"
