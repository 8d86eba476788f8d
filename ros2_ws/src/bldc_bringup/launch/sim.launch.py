"""Simulated motor + transformer + EKF (+ MCAP recorder):  ros2 launch bldc_bringup sim.launch.py [record:=true bag:=run.mcap]

The same nodes and the same parameter file as `bldc up --sim` (bldc_tools.launcher.STACKS["sim"]).
"""

from bldc_bringup.launch_common import stack_description


def generate_launch_description():
    return stack_description("sim", "bldc_sim_node", "sim_node")
