"""The camera side of the perception front-end P: object poses from an RGB-D camera and fiducial tags.

No ROS and no MuJoCo here: the same code runs on the simulated camera (sim/camera.py renders it,
with tags on the objects) and on a real camera's topics (nodes/perception_state.py). docs/camera.md
says how to calibrate a camera and place the tags on a robot cell.

  camera.py     the pinhole model of a calibrated camera (intrinsics, pose in the base frame)
  tags.py       the tag dictionary, tag specs (which tag sits where on which object), the printable faces
  estimator.py  tag detection, tag and object poses from RGB-D, the per-object track
"""
