# Fine-tune MegaLoc on your own COLMAP reconstructions (e.g. maps built with megaloc-sfm).
#   megaloc-train --config configs/train_colmap.yaml --output runs/mymap \
#     datasets.0.root=/maps/images datasets.0.reconstructions=/maps/sparse
# Each reconstruction (or connected cluster) is a class; a quadruplet is 4 images that
# pairwise share >= 1% of their 3D points; quadruplets of one batch never overlap.
# Fewer places per batch than the paper: a handful of maps rarely holds 32 separate places.
seed: 0
device: auto
weights: null
datasets:
  - type: colmap
    root: /maps/images
    reconstructions: /maps/sparse
    min_overlap: 0.01
    classes: component
train:
  iterations: 2000
  places_per_batch: 16
  image_size: 224
  lr: 1.0e-5
  warmup: 100
  schedule: cosine
  grad_clip: 1.0
  save_every: 500
val:
  root: null             # a held-out place-recognition set: query/, ref/, ground_truth.txt
  every: 250
