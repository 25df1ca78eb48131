# megaloc-sfm defaults: MegaLoc retrieval -> SIFT -> matching of those pairs -> incremental SfM.
# Every key is checked: a misspelled key, or a pycolmap option pycolmap does not have, is an error.
retrieval: megaloc          # megaloc | exhaustive | sequential | file (pairs_file)
pairs_file: null            # retrieval file: a pairs file to match (--pairs-file)
num_pairs: 20               # retrieved pairs per image (--num)
sequential_overlap: 10      # for retrieval: sequential
descriptors:
  preset: megaloc           # megaloc_sfm.extract preset: megaloc (322x322), megaloc-max512, ...
  conf: {}                  # overrides of that preset, e.g. {batch_size: 4}
pairs: {}                   # overrides of megaloc_sfm.pairs' conf, e.g. {min_score: 0.3}
features:
  max_image_size: 1600      # SIFT long side in px (--max-image-size)
  camera_mode: auto         # single (one shared camera) | per_folder | per_image | auto | exif
  camera_model: SIMPLE_RADIAL
  device: auto              # auto | cpu | cuda
  num_threads: -1
  extraction: {}            # pycolmap.FeatureExtractionOptions, e.g. {sift: {max_num_features: 8192}}
  reader: {}                # pycolmap.ImageReaderOptions, e.g. {camera_params: "1200,800,600,0"}
matching:
  num_threads: -1
  device: auto
  matching: {}              # pycolmap.FeatureMatchingOptions, e.g. {sift: {max_ratio: 0.8}}
  verification: {}          # pycolmap.TwoViewGeometryOptions, e.g. {min_num_inliers: 15}
mapping:
  mapper: incremental       # incremental | global (--mapper)
  num_threads: -1
  seed: 0
  incremental: {}           # pycolmap.IncrementalPipelineOptions, e.g. {mapper: {init_min_num_inliers: 100}}
  global: {}                # pycolmap.GlobalPipelineOptions
  retries: 1                # map again (next seed) when the largest model holds under half
min_registered: 2           # fewer registered images -> exit status 1 (--min-registered)
check_disk_space: true      # refuse SIFT when the disk cannot hold the database's estimate
