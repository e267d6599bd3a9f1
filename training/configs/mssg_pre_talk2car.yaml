# MSSG + Pre on nuScenes/Talk2Car: mssg_talk2car.yaml initialised from detector_talk2car.yaml (same point
# encoder and BEV backbone):
#   python -m training.train --config training/configs/mssg_pre_talk2car.yaml --dataroot /data/nuscenes \
#       --init-from runs/det_talk2car/model --out runs/mssg_pre_talk2car
_base_: mssg_talk2car.yaml
name: mssg_pre_talk2car
