# Franka Emika Panda, example-robot-data's URDF: the flange's TCP observed.
name: panda
urdf: example-robot-data:panda_description/urdf/panda.urdf
base_link: panda_link0
tip_link: panda_hand_tcp
