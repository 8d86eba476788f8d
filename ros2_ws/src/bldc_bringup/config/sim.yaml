# Parameters of the simulated lab stack. Read by launch/sim.launch.py (`ros2 launch bldc_bringup sim.launch.py`)
# and, on pip-only machines, by `bldc up --sim` and `bldc demo` (same file, passed to every node as
# --params-file). Only values that differ from a node's defaults, or that a lab run should pin, are listed;
# `ros2 param describe /<node> <name>` documents each one. tests/test_replay_launch.py checks that every
# name here is declared by its node.
sim_node:
  ros__parameters:
    profile: random_steps        # fixed | random_steps | training | file | none (only /bldc/speed_ref)
    seed: 0
    on_end: loop                 # loop | stop | hold
    realtime: true
    qos: reliable
    frame_id: sim
icl_estimator_node:
  ros__parameters:
    checkpoint: ""               # "" = shipped low-speed checkpoint, "high" = shipped high-speed one
    backend: auto
    rate_hz: 100.0
    qos: reliable
ekf_node:
  ros__parameters:
    config_file: ""              # "" = the tuned default shipped with ekf_node
    rate_hz: 100.0
    qos: reliable
recorder:
  ros__parameters:
    chunk_size: 1048576          # bytes
    flush_interval_s: 0.2        # a SIGKILL loses at most this much
    fsync_interval_s: 5.0
    compression: zstd
    metadata: ["setup=sim"]
