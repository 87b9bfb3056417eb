# The SO-101 arm (example-robot-data's so101.urdf): five joints to the gripper frame (the jaw is off the path).
name: so-arm
urdf: example-robot-data:so_arm_description/urdf/so101.urdf
base_link: base_link
tip_link: gripper_frame_link
# The graphical setting: a 5 cm cube at the gripper frame with a 4 cm marker on each of its four sides.
markers:
  length: 0.04
  poses:
    0: {position: [0.025, 0.0, 0.0], normal: [1, 0, 0], up: [0, 0, 1]}
    1: {position: [0.0, 0.025, 0.0], normal: [0, 1, 0], up: [0, 0, 1]}
    2: {position: [-0.025, 0.0, 0.0], normal: [-1, 0, 0], up: [0, 0, 1]}
    3: {position: [0.0, -0.025, 0.0], normal: [0, -1, 0], up: [0, 0, 1]}
# A desk camera 0.9 m from the shoulder, 1280 x 960.
camera:
  position: [0.8, 0.3, 0.5]
  look_at: [0.0, 0.0, 0.1]
  width: 1280
  height: 960
  fx: 1029.362
  fy: 1029.362
  cx: 639.5
  cy: 479.5
