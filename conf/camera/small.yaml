# Quarter-resolution camera for quick runs and tests.
defaults:
  - schema
name: small
width: 320
height: 240
fov_y_deg: 42.0
frames: 8
first_height_m: 0.67
radius_m: [0.5, 0.7]
polar_deg: [0.0, 45.0]
noise: true
