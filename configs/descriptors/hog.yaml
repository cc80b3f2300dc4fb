# Simplified HOG (thesis 3.2.2). Load with build_descriptor("configs/descriptors/hog.yaml")
# or sweep a field with --set descriptor.<field>=<value>.
name: hog
scales: [1, 2, 4]             # sigmas, chosen on the sol-range split (issue 12); thesis: [1,2,4,6] (tables 10, 12)
n_orientations: 8             # centralised bins of 180/8 = 22.5 deg, bin 0 wraps around 180
ri: local                     # none | local | global (table 11)
normalize: none               # none | l1 | l2; "none" measured best on the real Mars cells (0.77 vs 0.59 for l1)
resize: 1/sigma               # 1/sigma (3.4.2 sizes 50, 25, 12, 8) | 0.5/sigma (3.2.2 text)
hog_magnitude: mean           # mean: each scale's bins / its pixel count; sum: raw sums
hog_mirror: true              # bins averaged with their reflection: a cell and its mirror image match (issue 12)
chunk_size: 2048              # cells per forward pass (bounds memory)
