"""Fine-tuning MegaLoc as the paper trains it (``megaloc-train``).

Modules: ``loop`` (the stage: ``main(conf, output)``), ``options`` (defaults and the
checks made before any work), ``resume`` (``--resume`` takes the run's saved config),
``losses`` (multi-similarity loss + miner), ``trainable`` (frozen/trained split, forward
without autograd on the frozen prefix), ``augment`` (224 px, RandAugment, ImageNet
normalisation), ``data`` (reproducible sub-batch loading), ``sampler`` (covisibility
cliques, hard-place batches), ``datasets`` (folders, gsv_cities, sf_xl, msls, colmap,
posed), ``validate`` (recall@K), ``checkpoint`` (run folders), ``distributed``
(torchrun), ``toydata`` (tiny datasets for tests and demos).
"""
