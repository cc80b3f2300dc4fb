"""ASAS-torch: the Autonomous Soil Assessment System for planetary rovers.

Terrain classification of rover images (sand / bedrock / gravel) from texture
descriptors with nearest-neighbour classifiers, and an online trafficability
model that learns slip-vs-slope per terrain. After R. Bhardwaj's thesis
(see README.md for the citation).
"""

__version__ = "0.1.0"
