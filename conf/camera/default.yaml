# The paper's camera: 640 x 480, ~42 deg vertical FOV, first view straight down from 0.67 m,
# the rest on a 0.5-0.7 m sphere at 0-45 deg polar angle; Kinect-style depth noise.
defaults:
  - schema
name: default
width: 640
height: 480
fov_y_deg: 42.0
frames: 20
first_height_m: 0.67
radius_m: [0.5, 0.7]
polar_deg: [0.0, 45.0]
noise: true
