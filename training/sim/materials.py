"""Surface materials: what the LiDAR measures (reflectivity) and what the camera sees (colour).

The two are deliberately independent: an object's paint colour only exists on the camera side, the
LiDAR intensity depends on the surface type (paint, glass, tyre, retro-reflector, ...), its incidence
angle and range. So a command that names a colour can only be grounded with the image branch.
"""
from __future__ import annotations

import numpy as np

# Material ids (index into the tables below).
ASPHALT, LANE_PAINT, SIDEWALK, GRASS, CURB = 0, 1, 2, 3, 4
PAINT, GLASS, TYRE, PLATE, DARK_PLASTIC = 5, 6, 7, 8, 9
CLOTH, SKIN, CONE_PLASTIC, RETRO, BARRIER_PLASTIC = 10, 11, 12, 13, 14
CONCRETE, BRICK_FACADE, METAL, FOLIAGE, BARK, SIGN = 15, 16, 17, 18, 19, 20
EGO_BODY = 21
N_MATERIALS = 22

# Diffuse reflectivity seen by the LiDAR (fraction of 255 at normal incidence, short range).
REFLECTIVITY = np.zeros(N_MATERIALS)
REFLECTIVITY[[ASPHALT, LANE_PAINT, SIDEWALK, GRASS, CURB]] = [0.058, 0.40, 0.09, 0.065, 0.1]
REFLECTIVITY[[PAINT, GLASS, TYRE, PLATE, DARK_PLASTIC]] = [0.075, 0.03, 0.025, 0.85, 0.05]
REFLECTIVITY[[CLOTH, SKIN, CONE_PLASTIC, RETRO, BARRIER_PLASTIC]] = [0.08, 0.07, 0.12, 0.9, 0.14]
REFLECTIVITY[[CONCRETE, BRICK_FACADE, METAL, FOLIAGE, BARK, SIGN]] = [0.08, 0.07, 0.1, 0.06, 0.06, 0.95]
REFLECTIVITY[EGO_BODY] = 0.1
# Retro-reflectors return almost independently of the incidence angle.
RETROREFLECTIVE = np.zeros(N_MATERIALS, dtype=bool)
RETROREFLECTIVE[[PLATE, RETRO, SIGN]] = True
# Probability that a return is lost (glass transmits, foliage is porous, tyres absorb).
DROPOUT = np.full(N_MATERIALS, 0.01)
DROPOUT[[GLASS, FOLIAGE, TYRE]] = [0.45, 0.25, 0.08]

# Object colours: name -> RGB (the camera-side identity of an object; never seen by the LiDAR).
COLOURS: dict[str, tuple[int, int, int]] = {
    "white": (238, 238, 235),
    "black": (30, 30, 33),
    "silver": (168, 171, 176),
    "grey": (108, 109, 113),
    "red": (182, 28, 30),
    "blue": (32, 62, 168),
    "green": (34, 118, 52),
    "yellow": (232, 196, 32),
    "orange": (236, 118, 22),
    "brown": (112, 70, 38),
}
COLOUR_NAMES = tuple(COLOURS)

# Fixed camera colours of the non-object materials.
BASE_RGB = np.zeros((N_MATERIALS, 3))
BASE_RGB[ASPHALT] = (66, 66, 70)
BASE_RGB[LANE_PAINT] = (225, 224, 214)
BASE_RGB[SIDEWALK] = (176, 162, 140)
BASE_RGB[GRASS] = (78, 118, 56)
BASE_RGB[CURB] = (150, 146, 138)
BASE_RGB[GLASS] = (46, 58, 72)
BASE_RGB[TYRE] = (24, 24, 24)
BASE_RGB[PLATE] = (226, 226, 210)
BASE_RGB[DARK_PLASTIC] = (42, 42, 44)
BASE_RGB[SKIN] = (196, 152, 122)
BASE_RGB[RETRO] = (235, 235, 235)
BASE_RGB[METAL] = (96, 98, 100)
BASE_RGB[FOLIAGE] = (52, 96, 40)
BASE_RGB[BARK] = (86, 66, 48)
BASE_RGB[SIGN] = (30, 90, 170)
BASE_RGB[EGO_BODY] = (200, 200, 200)
YELLOW_LINE_RGB = np.array((222, 178, 40.0))
# Facade colours are chosen away from the object palette so backgrounds do not look like objects.
FACADE_RGB = np.array([(206, 192, 160), (178, 150, 128), (150, 160, 150), (196, 178, 190),
                       (140, 124, 104), (214, 206, 186), (120, 132, 148)], dtype=np.float64)
WINDOW_RGB = np.array((58, 70, 86.0))
HAZE_RGB = np.array((206.0, 218.0, 228.0))  # the sky at the horizon


def procedural(material: np.ndarray, local: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Refine per-hit materials from the hit's position on its primitive (local frame, half extents).

    A vehicle's front / back face is paint except for the licence plate; barrier panels carry
    retro-reflective stripes.
    """
    out = material.copy()
    plate_face = material == PLATE
    if plate_face.any():
        lz = local[plate_face, 2] + half[plate_face, 2]          # height above the part's bottom
        on_plate = (np.abs(local[plate_face, 1]) < 0.27) & (np.abs(lz - 0.42 * 2 * half[plate_face, 2]) < 0.07)
        out[np.nonzero(plate_face)[0][~on_plate]] = PAINT
    barrier = material == BARRIER_PLASTIC
    if barrier.any():
        stripe = np.mod(local[barrier, 1] + 50.0, 0.6) < 0.2
        out[np.nonzero(barrier)[0][stripe]] = RETRO
    return out
