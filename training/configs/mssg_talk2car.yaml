# MSSG with the paper's settings on real nuScenes + Talk2Car (Sec. 4.3):
# VoxelNet (0.075 m voxels, 180 x 180 BEV), 2-layer BERT, 2 WSA blocks of window 9, lambda 0.25, gamma 0.4,
# Adam(W) one-cycle max lr 1e-3, wd 0.01, momentum 0.85-0.95, 20 epochs, batch 4, global scaling and
# translation, front-camera filter. Needs a GPU; pass --dataroot /data/nuscenes --version v1.0-trainval and
# --set data.train_commands=... --set data.val_commands=... (the Talk2Car files). Checkpoints are selected on a
# scene-disjoint dev split of the train commands (data.dev_fraction), so training sees 90 % of Talk2Car train.
_base_: [_base_/models/mssg.yaml, _base_/models/voxelnet_talk2car.yaml, _base_/data/talk2car.yaml,
         _base_/schedules/adamw_onecycle_20e.yaml]
data:
  version: v1.0-trainval
  augment:
    translate_std: [0.5, 0.5, 0.5]
  dev_fraction: 0.1     # 10 % of the train scenes: RUN/model is the best on them (val is reported, never selected on)
train:
  eval_every_epochs: 2  # on the dev split (data.dev_fraction); the paper does not say how it picked its checkpoint
