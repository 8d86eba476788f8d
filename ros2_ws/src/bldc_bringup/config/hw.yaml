# Parameters of the real lab stack (EVSPIN32G4 drive on a serial port). Read by launch/hw.launch.py and by
# `bldc up --hw` (same file, passed to every node as --params-file). docs/uart_protocol.md explains the
# uart_bridge_node fields; tests/test_replay_launch.py checks that every name here is declared by its node.
uart_bridge_node:
  ros__parameters:
    port: /dev/ttyACM0
    baud: 1843200
    autostart: false             # start the motor with: ros2 service call /uart_bridge_node/start std_srvs/srv/Trigger
    qos: reliable
    frame_id: evspin32g4
icl_estimator_node:
  ros__parameters:
    checkpoint: ""
    backend: auto
    rate_hz: 100.0
    qos: reliable
ekf_node:
  ros__parameters:
    config_file: ""
    rate_hz: 100.0
    qos: reliable
recorder:
  ros__parameters:
    chunk_size: 1048576
    flush_interval_s: 0.2
    fsync_interval_s: 5.0
    compression: zstd
    metadata: ["setup=hw", "motor=Maxon EC-i 40", "drive=EVSPIN32G4"]
