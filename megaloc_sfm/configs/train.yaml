# MegaLoc's training mixture (paper, section 2 and implementation details):
# one sub-batch of 32 places x 4 images per dataset per iteration, two for SF-XL
# (frontal + lateral), i.e. 6 sub-batches of 128 images at 224x224, 40k iterations,
# multi-similarity loss per sub-batch, one backward per sub-batch, one AdamW step.
# Set each dataset's root, e.g.
#   megaloc-train --config configs/train.yaml --output runs/megaloc \
#     datasets.0.root=/data/sf_xl/raw/train/panoramas datasets.1.root=/data/gsv_cities ...
# SF-XL: EigenPlaces crops the whole 360 panoramas of raw/train/panoramas (panoramas: true);
# for the 512x512 crops of processed/train set panoramas: false instead.
# MSLS: cities: null takes every train_val/ city except the val cities cph and sf (MSLS val).
# MSLS hard places as CliqueMining: the model being trained describes 10k places every 1000
# iterations (one image each, at train.image_size; about 40 refreshes of 10-30 s on a GPU).
seed: 0
device: auto
# the paper's start: a DINOv2 ViT-B/14 backbone, SALAD and the linear layer initialised anew;
# weights: dinov2_vitb14_pretrain.pth (null: downloaded once into torch hub's cache).
# init: megaloc fine-tunes a MegaLoc checkpoint instead (weights null: $MEGALOC_WEIGHTS, the hub)
init: dinov2
weights: null
datasets:
  - type: sf_xl          # EigenPlaces classes: gives 2 sub-batches (frontal, lateral)
    root: /data/sf_xl/raw/train/panoramas
    cell_size: 15.0
    group_stride: 3
    focal_distance: 10.0
    min_images: 4
    panoramas: true      # whole 360 panoramas, cropped towards each class's focal point
  - type: gsv_cities
    root: /data/gsv_cities
  - type: msls           # hard-place batches (CliqueMining), mined with the trained model
    root: /data/msls
    cities: null         # every train_val/ city except MSLS's val cities (cph, sf)
    exclude_panoramas: true  # leave out raw.csv pano=True rows, as mapillary_sls does
    descriptors: null    # optional start (megaloc-extract --images /data/msls --output msls.h5)
    refresh_every: 1000  # iterations between refreshes of the descriptors (null: never)
    refresh_places: 10000  # places described per refresh (random among the usable ones)
    refresh_images: 1    # images averaged per place
  - type: colmap         # MegaScenes: reconstructions with their images
    root: /data/megascenes/images
    reconstructions: /data/megascenes/sparse
    min_overlap: 0.01
  - type: posed          # ScanNet scans (scene/color + scene/pose)
    root: /data/scannet/scans
    max_distance: 10.0
    max_angle: 30.0
train:
  iterations: 40000
  places_per_batch: 32
  images_per_place: 4
  image_size: 224
  trainable_blocks: 4
  lr: 6.0e-5             # SALAD's value; the MegaLoc paper does not give its learning rate
  weight_decay: 1.0e-4
  warmup: 1000
  schedule: cosine
  min_lr_ratio: 0.1
  grad_clip: null
  precision: bf16
  num_workers: 8         # image loaders per dataset; null: one per available CPU, at most 4
  log_every: 50
  save_every: 1000
loss: {alpha: 1.0, beta: 50.0, base: 0.0, epsilon: 0.1}
augment: {enabled: true, ops: 3, magnitude: 9.0}
val:
  root: null             # e.g. an MSLS-val or Pitts30k export: query/, ref/, ground_truth.txt
  queries: query
  database: ref
  ground_truth: ground_truth.txt
  image_size: 322
  every: 2000
