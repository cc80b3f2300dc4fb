# GIST (thesis 3.2.1): mean magnitude of 32 complex Gabor filters.
name: gist
scales: [1, 2, 4]             # sigmas; thesis [1, 2, 4, 6] (tables 2, 8) scores the same on the sol splits at 1.6x the time (2026-12-24, banded kernel)
n_orientations: 8             # 0, 22.5, ..., 157.5 deg
wavelength: 2sigma            # 4 | 8 | 16 | 2sigma | 4sigma (tables 3-7)
window: 6.0                   # kernel side about window * sigma (odd)
ri: local                     # none | local | global (tables 3-7)
conv: auto                    # auto (banded on the CPU, else separable) | direct (kornia filter2d) | fft | separable | banded
chunk_size: 2048
