# MegaLoc pairs, then pycolmap's global SfM (GLOMAP) instead of incremental mapping.
retrieval: megaloc
mapping:
  mapper: global
