# Universal Robots UR5 (example-robot-data's ur5_robot.urdf): shoulder lift, elbow and wrist 1 are parallel.
name: ur5
urdf: example-robot-data:ur_description/urdf/ur5_robot.urdf
base_link: base_link
tip_link: tool0
# The graphical setting: a 10 cm cube on the flange (its centre 6 cm out along tool0's z) with an 8 cm
# marker on each of its four sides.
markers:
  length: 0.08
  poses:
    0: {position: [0.05, 0.0, 0.06], normal: [1, 0, 0], up: [0, 0, 1]}
    1: {position: [0.0, 0.05, 0.06], normal: [0, 1, 0], up: [0, 0, 1]}
    2: {position: [-0.05, 0.0, 0.06], normal: [-1, 0, 0], up: [0, 0, 1]}
    3: {position: [0.0, -0.05, 0.06], normal: [0, -1, 0], up: [0, 0, 1]}
# A camera on a tripod 2 m from the shoulder, 1280 x 960 (the panda's).
camera:
  position: [1.8, 0.6, 1.0]
  look_at: [0.0, 0.0, 0.2]
  width: 1280
  height: 960
  fx: 1029.362
  fy: 1029.362
  cx: 639.5
  cy: 479.5
