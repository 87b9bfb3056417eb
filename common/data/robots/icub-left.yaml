# The iCub's left arm from example-robot-data's icub.urdf, torso held at zero (the right arm's thesis and
# urdf models are the presets "thesis" and "urdf").
name: icub-left
urdf: example-robot-data:icub_description/robots/icub.urdf
base_link: root_link
tip_link: l_hand_dh_frame
hold: [torso_pitch, torso_roll, torso_yaw]
