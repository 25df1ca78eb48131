# Baseline for videos/sequences: each image with its next 10 in name order, no retrieval.
retrieval: sequential
sequential_overlap: 10
