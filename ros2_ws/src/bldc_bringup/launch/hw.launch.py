"""Real drive (uart_bridge_node) + transformer + EKF (+ MCAP recorder):  ros2 launch bldc_bringup hw.launch.py [record:=true bag:=run.mcap]

The same nodes and the same parameter file as `bldc up --hw` (bldc_tools.launcher.STACKS["hw"]).
"""

from bldc_bringup.launch_common import stack_description


def generate_launch_description():
    return stack_description("hw", "uart_bridge_node", "uart_bridge_node")
