# The embedded dataroot (python -m training.sim --out data/sim): the points MSSG sees (front-camera filter),
# one sweep, no image, global scaling and translation.
data:
  dataroot: data/sim
  front_camera_filter: true
  load_image: false
  n_sweeps: 0
  augment:
    scale_range: [0.95, 1.05]
    translate_std: [0.5, 0.5, 0.2]
