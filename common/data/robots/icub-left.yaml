# The iCub's left arm from example-robot-data's icub.urdf, torso held at zero (the right arm's thesis and
# urdf models are the presets "thesis" and "urdf").
name: icub-left
urdf: example-robot-data:icub_description/robots/icub.urdf
base_link: root_link
tip_link: l_hand_dh_frame
# The observed frame: the left hand's frame in the URDF is the right's mirror image through the root's y = 0
# plane turned 180 deg about its x axis (R_left = M R_right M Rx(180), M = diag(1, -1, 1)); turned back, it
# is the right hand frame's exact mirror image, so the thesis's root-frame noise model (Table 4.3, which
# depends on the hand's rotation angle) means on this arm what it means on the right one. Without it, the
# geometric setting's orientation noise is ~2.5x the right arm's at the same poses (docs/robots/README.md).
tool: {rpy: [3.141592653589793, 0, 0]}
hold: [torso_pitch, torso_roll, torso_yaw]
# The graphical setting: the right hand's two 3 cm markers (common.markers.icub_hand_layout), mirrored onto
# the left hand (its frame is the right's mirror image through the root's y = 0 plane, turned 180 deg about
# its x axis: a marker at p with normal n and up u in the right hand's frame sits at D p with normal D n
# and up -D u in the left's, D = diag(1, 1, -1); the mirror turns the printed pattern's handedness, the
# minus keeps the marker's frame right-handed).
markers:
  length: 0.03
  poses:
    0: {position: [-0.036, 0.0081, 0.016], normal: [0, -1, 0], up: [0, 0, 1]}
    1: {position: [-0.036, 0.0327, 0.016], normal: [0, 1, 0], up: [0, 0, -1]}
camera:
  position: [-1.1, -0.6, 0.5]
  look_at: [-0.1, -0.12, 0.22]
  width: 1280
  height: 960
  fx: 2000.0
  fy: 2000.0
  cx: 639.5
  cy: 479.5
