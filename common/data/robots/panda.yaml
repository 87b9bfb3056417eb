# Franka Emika Panda, example-robot-data's URDF: the flange's TCP observed.
name: panda
urdf: example-robot-data:panda_description/urdf/panda.urdf
base_link: panda_link0
tip_link: panda_hand_tcp
# The graphical setting: two 8 cm markers on the hand's two flat sides (the hand is a 64 x 208 x 92 mm
# block whose sides lie at x = +-32 mm of the TCP frame, from 37 to 129 mm behind the TCP), on 13 mm
# standoffs (the visual mesh bulges past the sides).
markers:
  length: 0.08
  poses:
    0: {position: [0.045, 0.0, -0.083], normal: [1, 0, 0], up: [0, 0, 1]}
    1: {position: [-0.045, 0.0, -0.083], normal: [-1, 0, 0], up: [0, 0, 1]}
# A camera on a tripod in front of the arm, 2 m from the middle of its reach (the shoulder), looking at it:
# the reach (0.86 m from the shoulder) fills the picture's height; 1280 x 960 (the 64 deg field of view of
# the iCub's eyes) so that an 8 cm marker 2 m away is 40 px wide.
camera:
  position: [1.8, 0.6, 1.1]
  look_at: [0.0, 0.0, 0.4]
  width: 1280
  height: 960
  fx: 1029.362
  fy: 1029.362
  cx: 639.5
  cy: 479.5
