# GBD-BERT (MSSG paper Sec. 3.2) on nuScenes/Talk2Car: frozen detector_talk2car proposals (K = 128),
# 5-point BEV RoI features, the first 2 BERT layers ([CLS]) as text encoder, cosine matching in a 512-d space.
#   python -m training.train --dataroot /data/nuscenes --config training/configs/gbd_bert_talk2car.yaml --init-from runs/det_talk2car/model --out runs/gbd_bert_talk2car
# model.detector is detector_talk2car.yaml's architecture (_base_/models/centerpoint_talk2car.yaml).
_base_:
  - {file: _base_/models/centerpoint_talk2car.yaml, key: model, into: model.detector}
  - _base_/models/gbd_bert.yaml
  - _base_/data/talk2car.yaml
  - _base_/schedules/sgd_step_20e.yaml   # the paper's schedule
name: gbd_bert_talk2car
train:
  log_every: 50
  save_every_steps: 1000
