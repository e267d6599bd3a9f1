# CenterPoint-style detector on nuScenes trainval (Talk2Car keyframes), VoxelNet as in the paper (Sec. 4.3),
# with mssg_talk2car.yaml's 0.075 m grid and backbone (_base_/models/voxelnet_talk2car.yaml), on the
# front-camera points MSSG sees, so that mssg_pre_talk2car.yaml can start from it.
#   python -m training.train --config training/configs/detector_talk2car.yaml --dataroot /data/nuscenes --out runs/det
_base_: [_base_/models/centerpoint_talk2car.yaml, _base_/data/talk2car.yaml, _base_/data/detection.yaml,
         _base_/schedules/adamw_onecycle_20e.yaml]
name: detector_talk2car
model:
  type: detector
  loss:
    reg_weight: 0.25
data:
  version: v1.0-trainval
train:
  log_every: 50
  save_every_steps: 1000
