# nuScenes + Talk2Car (pass --dataroot /data/nuscenes): as sim.yaml without a default dataroot. data.version,
# where a variant leaves it out, is found in the dataroot (training.dataset.find_version).
data:
  front_camera_filter: true
  load_image: false
  n_sweeps: 0
  augment:
    scale_range: [0.95, 1.05]
    translate_std: [0.5, 0.5, 0.2]
