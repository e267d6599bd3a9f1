# GBD-BERT (MSSG paper Sec. 3.2) on nuScenes/Talk2Car: frozen detector_talk2car proposals (K = 128),
# 5-point BEV RoI features, the first 2 BERT layers ([CLS]) as text encoder, cosine matching in a 512-d space.
#   python -m training.train --dataroot /data/nuscenes --config training/configs/gbd_bert_talk2car.yaml --init-from runs/det_talk2car/model --out runs/gbd_bert_talk2car
# model.detector must be detector_talk2car.yaml's architecture (test_gbd checks they agree).
name: gbd_bert_talk2car
# paper schedule: SGD momentum 0.9, wd 1e-4, lr 0.01 x 0.1 at epoch 16 of 20, batch 4
model:
  type: gbd
  detector:
    point_encoder:
      type: voxelnet
      point_cloud_range: [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
      voxel_size: [0.075, 0.075, 0.2]
      max_points_per_voxel: 10
      channels: [16, 32, 64, 128]
      blocks_per_stage: 2
      out_channels: 128
    bev_backbone:
      type: second
      layer_nums: [5, 5]
      layer_strides: [1, 2]
      num_filters: [128, 256]
      upsample_strides: [1, 2]
      num_upsample_filters: [256, 256]
    head: {head_channels: 64, sub_head_convs: 2}
    decode: {pre_max: 1000, num_proposals: 128, score_threshold: 0.0}
  text_encoder: {type: bert, pretrained: null, num_layers: 2, max_length: 64}
  matching: {latent_dim: 512, hidden_dim: 512, temperature: 10.0, learn_temperature: true}
data:
  front_camera_filter: true
  load_image: false
  n_sweeps: 0
  augment:
    scale_range: [0.95, 1.05]
    translate_std: [0.5, 0.5, 0.2]
train:
  optimizer: sgd
  schedule: step
  lr: 0.01
  momentum: 0.9
  weight_decay: 0.0001
  milestones: [0.8]
  lr_drop: 0.1
  epochs: 20
  batch_size: 4
  seed: 0
  log_every: 50
  save_every_steps: 1000
  eval_every_epochs: 0
eval: {batch_size: 4}
