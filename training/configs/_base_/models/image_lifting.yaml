# MSSG + Img's pseudo-cube (Sec. 3.4): image features sampled at these heights above each BEV cell, averaged.
model:
  image_lifting:
    heights: [-1.6, -1.0, -0.4, 0.2, 0.8]   # LiDAR frame, m: ~0.2-2.6 m above the road
    reduce: mean
