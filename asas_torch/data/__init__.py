"""Data I/O: image readers (PNG/JPEG/TIFF/PDS), preprocessing and tiling,
labelled-cell folders, scenes with label masks, archive discovery and the
archive index, and the synthetic Mars-like generator (the embedded default
data)."""

from asas_torch.data.cells import (
    CellFolderError,
    LabelledCells,
    load_cell_folder,
    normalize_cells_by_group,
    reference_mean_of,
)
from asas_torch.data.dataset import CellFolder
from asas_torch.data.discover import ArchiveError, find_images
from asas_torch.data.preprocess import (
    Cells,
    crop_far_field,
    normalize_intensity,
    preprocess_image,
    preprocess_images,
    tile,
)
from asas_torch.data.readers import IMAGE_SUFFIXES, ImageReadError, read_image, read_product
from asas_torch.data.scenes import SceneCells, load_scene, read_mask, scene_cells
from asas_torch.data.synthetic import (
    generate_scene,
    generate_split_scene,
    make_synthetic_archive,
    make_synthetic_cells,
)

__all__ = [
    "CellFolder",
    "ArchiveError",
    "find_images",
    "CellFolderError",
    "LabelledCells",
    "load_cell_folder",
    "normalize_cells_by_group",
    "reference_mean_of",
    "Cells",
    "crop_far_field",
    "normalize_intensity",
    "preprocess_image",
    "preprocess_images",
    "tile",
    "IMAGE_SUFFIXES",
    "ImageReadError",
    "read_image",
    "read_product",
    "SceneCells",
    "load_scene",
    "read_mask",
    "scene_cells",
    "generate_scene",
    "generate_split_scene",
    "make_synthetic_archive",
    "make_synthetic_cells",
]
