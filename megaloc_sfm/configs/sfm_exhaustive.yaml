# Baseline: every image pair is matched (n (n - 1) / 2 pairs), no retrieval.
retrieval: exhaustive
