# MSSG + Pre + Img on the embedded dataroot: the image branch of mssg_img_sim.yaml, with the point encoder and
# BEV backbone initialised from a detector trained on the same data (the paper's best row):
#   python -m training.train --config mssg_pre_img_sim.yaml --init-from runs/det_img_sim/model --out runs/mssg_pre_img_sim
# With detector_img_sim as DET, the image branch is pre-trained too: colour-tagged BEV AP@A 36.8 against 33.3
# with detector_sim (embedded val).
# --init-from copies every tensor whose name and shape match.
_base_: [mssg_pre_sim.yaml, mssg_img_sim.yaml]
name: mssg_pre_img_sim
