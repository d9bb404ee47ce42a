"""The SemanticKITTI class table: learning ids, raw-id maps, colours, frequencies, weights.

Learning ids (what the network predicts): 0 empty, 1 car, 2 bicycle, 3 motorcycle,
4 truck, 5 other-vehicle, 6 person, 7 bicyclist, 8 motorcyclist, 9 road, 10 parking,
11 sidewalk, 12 other-ground, 13 building, 14 fence, 15 vegetation, 16 trunk,
17 terrain, 18 pole, 19 traffic-sign; 255 = unknown / invalid, ignored everywhere.

Raw ids are those stored in ``.label`` files (semantic-kitti.yaml). ``learning_map``
follows the yaml, with the rule of the official ``evaluate_completion.py``: a raw id that
maps to 0 but is not raw 0 itself (outlier 1, other-structure 52, other-object 99, and any
id the yaml does not list) becomes 255, because it is "unlabelled", not "empty".

Colours are the paper's legend (RGB), identical to semantic-kitti.yaml's BGR colour map
flipped. Frequencies are MonoScene's published voxel counts on the SemanticKITTI training
split; weights are MonoScene's 1 / ln(f + 0.001).
"""
from __future__ import annotations

import numpy as np

CLASS_NAMES = (
    "empty", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person",
    "bicyclist", "motorcyclist", "road", "parking", "sidewalk", "other-ground",
    "building", "fence", "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)
NUM_CLASSES = len(CLASS_NAMES)          # 20
IGNORE = 255
FOREGROUND = tuple(range(1, 9))         # the paper's "objects": mIoU_obj
BACKGROUND = tuple(range(9, 20))        # mIoU_bg

# The paper's legend, RGB (Sec. IV, \definecolor lines).
COLORS_RGB = np.array([
    (0, 0, 0),          # empty
    (100, 150, 245),    # car
    (100, 230, 245),    # bicycle
    (30, 60, 150),      # motorcycle
    (80, 30, 180),      # truck
    (0, 0, 255),        # other-vehicle
    (255, 30, 30),      # person
    (255, 40, 200),     # bicyclist
    (150, 30, 90),      # motorcyclist
    (255, 0, 255),      # road
    (255, 150, 255),    # parking
    (75, 0, 75),        # sidewalk
    (175, 0, 75),       # other-ground
    (255, 200, 0),      # building
    (255, 120, 50),     # fence
    (0, 175, 0),        # vegetation
    (135, 60, 0),       # trunk
    (150, 240, 80),     # terrain
    (255, 240, 150),    # pole
    (255, 0, 0),        # traffic-sign
], dtype=np.uint8)

# semantic-kitti.yaml learning_map (raw id -> learning id).
RAW_TO_LEARNING = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8,
    40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17,
    80: 18, 81: 19, 99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}
# semantic-kitti.yaml learning_map_inv (learning id -> raw id).
LEARNING_TO_RAW = {
    0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 31, 8: 32, 9: 40, 10: 44, 11: 48,
    12: 49, 13: 50, 14: 51, 15: 70, 16: 71, 17: 72, 18: 80, 19: 81,
}

# MonoScene, monoscene/data/semantic_kitti/params.py: voxel counts per learning class.
CLASS_FREQUENCIES = np.array([
    5.41773033e09, 1.57835390e07, 1.25136000e05, 1.18809000e05, 6.46799000e05,
    8.21951000e05, 2.62978000e05, 2.83696000e05, 2.04750000e05, 6.16887030e07,
    4.50296100e06, 4.48836500e07, 2.26992300e06, 5.68402180e07, 1.57196520e07,
    1.58442623e08, 2.06162300e06, 3.69705220e07, 1.15198800e06, 3.34146000e05,
])
CLASS_WEIGHTS = 1.0 / np.log(CLASS_FREQUENCIES + 0.001)   # MonoScene's CE weights


def _build_lut() -> np.ndarray:
    # Raw ids are uint16 in .label files; any id not in the yaml is unlabelled -> 255.
    lut = np.full(1 << 16, IGNORE, dtype=np.uint8)
    for raw, learn in RAW_TO_LEARNING.items():
        lut[raw] = learn
    lut[lut == 0] = IGNORE      # evaluate_completion.py: 0 means "unlabelled" ...
    lut[0] = 0                  # ... except raw 0, which is empty space
    return lut


LEARNING_LUT = _build_lut()                          # (65536,) uint8
INV_LUT = np.zeros(256, dtype=np.uint16)             # learning id -> raw id; 255 -> 0
for _l, _r in LEARNING_TO_RAW.items():
    INV_LUT[_l] = _r


def to_learning(raw: np.ndarray) -> np.ndarray:
    """Raw SemanticKITTI ids (any integer array) -> learning ids uint8 (255 = ignore)."""
    raw = np.asarray(raw)
    if raw.dtype.kind not in "ui":
        raise TypeError(f"raw labels must be integers, got {raw.dtype}")
    # .label voxels are uint16; per-point .label files are uint32 with the instance id in
    # the upper 16 bits (the semantic id is the lower 16).
    return LEARNING_LUT[raw.astype(np.int64) & 0xFFFF]


def to_raw(learning: np.ndarray) -> np.ndarray:
    """Learning ids -> raw ids uint16 (learning_map_inv). 255 (unknown) becomes raw 0."""
    learning = np.asarray(learning)
    if learning.size and (learning.min() < 0 or (learning.max() >= NUM_CLASSES and not np.all((learning < NUM_CLASSES) | (learning == IGNORE)))):
        raise ValueError(f"learning ids must be in 0..{NUM_CLASSES - 1} or {IGNORE}")
    return INV_LUT[learning.astype(np.int64)]


def colorize(labels: np.ndarray, unknown=(128, 128, 128)) -> np.ndarray:
    """Learning ids (...,) -> RGB uint8 (..., 3); 255 gets ``unknown``."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    lut[:NUM_CLASSES] = COLORS_RGB
    lut[IGNORE] = unknown
    return lut[np.asarray(labels).astype(np.int64)]
