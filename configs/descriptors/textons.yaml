# MR8 Textons (thesis 3.2.3): 38-filter MR8 bank, k-means texton dictionary, 32-bin histogram.
name: textons
n_textons: 32                 # dictionary size = descriptor length
textons_pixels_per_cell: 100  # random pixels per training cell for k-means
textons_scales: [1, 2, 4]     # edge/bar filter scales (sigma across; 3 sigma along)
kmeans_iters: 100             # Lloyd iterations at most
seed: 0                       # pixel sampling and k-means++ start
chunk_size: 2048
