# The SO-101 arm (example-robot-data's so101.urdf): five joints to the gripper frame (the jaw is off the path).
name: so-arm
urdf: example-robot-data:so_arm_description/urdf/so101.urdf
base_link: base_link
tip_link: gripper_frame_link
