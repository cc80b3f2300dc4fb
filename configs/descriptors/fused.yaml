# HOG + GIST + Textons side by side, each block standardised on the training
# cells and divided by sqrt(its length) (asas_torch/descriptors/fused.py).
# Load with build_descriptor("configs/descriptors/fused.yaml"); the parts use
# the other fields here (their defaults) exactly as the single descriptors do.
name: fused
parts: [hog, gist, textons]   # any of hog, gist, textons, each once
chunk_size: 2048
