"""Software-in-the-loop: pybullet vehicle over MAVLink, fault injection, rosbag replay, assessment, plots."""
