# Universal Robots UR5 (example-robot-data's ur5_robot.urdf): shoulder lift, elbow and wrist 1 are parallel.
name: ur5
urdf: example-robot-data:ur_description/urdf/ur5_robot.urdf
base_link: base_link
tip_link: tool0
