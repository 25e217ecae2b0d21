# Franka Emika hand (real meshes shipped in datagen/assets/franka_hand).
defaults:
  - schema
name: franka
max_opening_m: 0.08
finger_travel_m: 0.04
finger_base_z_m: 0.0584
fingertip_depth_m: 0.1034
clearance_m: 0.005
grip_force_n: 70.0
