# MSSG + Pre (the paper's pre-training) on the embedded dataroot: mssg_sim.yaml, run with the detector's
# point encoder and BEV backbone as the starting point (detector_sim.yaml has the same sections):
#   python -m training.train --config training/configs/mssg_pre_sim.yaml --init-from runs/det_sim/model --out runs/mssg_pre_sim
_base_: mssg_sim.yaml
name: mssg_pre_sim
