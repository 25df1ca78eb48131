# megaloc-localize defaults.
num: 10                     # retrieved reference images per query (--num)
descriptors:
  preset: megaloc           # must be the preset the reference descriptors were made with
  conf: {}
features:
  max_image_size: null      # null: the reference megaloc-sfm run's setting (its config.yaml)
  extraction: {}            # pycolmap SIFT options, merged over the reference run's own
max_ratio: 0.8              # SIFT ratio test
max_distance: 0.7           # SIFT max angular distance (rad)
ransac_threshold: 12.0      # px, LO-RANSAC (--ransac-threshold)
min_inliers: 12             # fewer -> the query is reported as failed (--min-inliers)
refine_focal: true          # refine the focal length of EXIF / reference-camera / default guesses
refine_extra_params: false  # also their distortion (unstable from one image); query lists: kept
fallback: none              # none | top1 (--fallback)
seed: 0                     # RANSAC random seed (-1: random)
