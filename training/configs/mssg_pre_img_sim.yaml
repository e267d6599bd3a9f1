# MSSG + Pre + Img on the embedded dataroot: the image branch of mssg_img_sim.yaml, with the point encoder and
# BEV backbone initialised from a detector trained on the same data (the paper's best row):
#   python -m training.train --config mssg_pre_img_sim.yaml --init-from runs/det_img_sim/model --out runs/mssg_pre_img_sim
# With detector_img_sim as DET, the image branch is pre-trained too. On the held-out seed-1 dataroot (2,000
# commands) this gains 2.8 BEV AP@A over MSSG+Pre, but only 0.3 on colour commands (README).
# --init-from copies every tensor whose name and shape match.
_base_: [mssg_pre_sim.yaml, mssg_img_sim.yaml]
name: mssg_pre_img_sim
