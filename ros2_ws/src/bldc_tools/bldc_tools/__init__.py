"""bldc_tools: the lab workflow around the nodes -- record (MCAP), replay, import, score, launch.

Pure modules (no rclpy): bag (MCAP write/read/recover), bag_recording (bag <-> Recording, CSV import),
report (segments, figures, HTML). ROS nodes: recorder, replay. Process tools: launcher (`bldc up`),
demo (`bldc demo`), bench (`bldc bench pipeline|recorder`). CLI hooks: cli.register.
"""
