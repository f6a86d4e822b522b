"""What the subject looks like in an episode: a body shape, skin, hair and clothing colours, chosen by seed.

The clothes are painted from the skinning weights (a vertex belongs to the bone that moves it
most): shirt on the spine, collar bones and upper arms (and the forearms with long sleeves),
trousers from the hips to the ankles, shoes on the feet, skin elsewhere, hair on the top and
back of the head.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .asset import BodyAsset

SKIN, HAIR, SHIRT, TROUSERS, SHOES = range(5)
REGION_NAMES = ("skin", "hair", "shirt", "trousers", "shoes")

# BGR palettes, 0-255.
_SKIN_TONES = ((180, 200, 235), (150, 180, 225), (120, 150, 200), (90, 120, 170), (60, 85, 130))
_HAIR = ((30, 30, 35), (40, 60, 90), (60, 100, 150), (150, 180, 200), (120, 120, 120))
_SHIRTS = ((40, 40, 200), (200, 90, 30), (60, 160, 60), (230, 230, 230), (30, 30, 30), (0, 180, 230), (140, 60, 140))
_TROUSERS = ((120, 70, 30), (40, 40, 40), (150, 150, 150), (60, 90, 120), (90, 60, 40))
_SHOES = ((30, 30, 30), (230, 230, 230), (40, 70, 110))

_SHIRT_BONES = ("LowerBack", "Spine", "Spine1", "LeftShoulder", "RightShoulder", "LeftArm", "RightArm")
_SLEEVE_BONES = ("LeftForeArm", "RightForeArm")
_TROUSER_BONES = ("Hips", "LHipJoint", "RHipJoint", "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg")
_SHOE_BONES = ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase")


@dataclass(frozen=True)
class Appearance:
    """One episode's subject: a body shape of the asset and BGR colours (0-255) per clothing region."""

    shape: str
    skin_bgr: tuple[int, int, int]
    hair_bgr: tuple[int, int, int]
    shirt_bgr: tuple[int, int, int]
    trousers_bgr: tuple[int, int, int]
    shoes_bgr: tuple[int, int, int]
    long_sleeves: bool

    def colours(self) -> np.ndarray:
        """(5, 3) BGR per region, in :data:`REGION_NAMES` order."""
        return np.array([self.skin_bgr, self.hair_bgr, self.shirt_bgr, self.trousers_bgr, self.shoes_bgr], dtype=float)


def choose_appearance(asset: BodyAsset, seed: int) -> Appearance:
    """A body shape and colours drawn from ``seed`` (the same seed, the same subject)."""
    rng = np.random.default_rng([int(seed), 0x5B0D1])

    def pick(palette):
        return tuple(int(c) for c in palette[int(rng.integers(len(palette)))])

    shape = asset.shape_names[int(rng.integers(len(asset.shape_names)))]
    return Appearance(shape=shape, skin_bgr=pick(_SKIN_TONES), hair_bgr=pick(_HAIR), shirt_bgr=pick(_SHIRTS),
                      trousers_bgr=pick(_TROUSERS), shoes_bgr=pick(_SHOES), long_sleeves=bool(rng.integers(2)))


def vertex_regions(asset: BodyAsset, shape: str, long_sleeves: bool) -> np.ndarray:
    """(V,) region index (:data:`REGION_NAMES`) of each vertex of ``shape``."""
    dominant = np.argmax(asset.skin_weights, axis=1)
    region = np.full(asset.num_vertices, SKIN, dtype=np.int8)
    bones = {label: i for i, label in enumerate(asset.bone_labels)}
    shirt = _SHIRT_BONES + (_SLEEVE_BONES if long_sleeves else ())
    for labels, value in ((shirt, SHIRT), (_TROUSER_BONES, TROUSERS), (_SHOE_BONES, SHOES)):
        region[np.isin(dominant, [bones[b] for b in labels])] = value
    rest = asset.rest_vertices[asset.shape_index(shape)]
    ears = asset.keypoints(rest)[[asset.keypoint("left_ear"), asset.keypoint("right_ear")]].mean(axis=0)
    nose = asset.keypoints(rest)[asset.keypoint("nose")]
    head = dominant == bones["Head"]
    # Axes of the asset: Z up, the face towards -Y. Hair above the brow and behind the ears.
    crown = rest[:, 2] > ears[2] + 0.6 * (ears[2] - nose[2] + 0.08)
    back = (rest[:, 1] > ears[1] + 0.01) & (rest[:, 2] > ears[2] - 0.05)
    region[head & (crown | back)] = HAIR
    return region


def face_colours(asset: BodyAsset, appearance: Appearance) -> np.ndarray:
    """(F, 3) BGR base colour of each triangle (the region of most of its vertices)."""
    region = vertex_regions(asset, appearance.shape, appearance.long_sleeves)[asset.faces]
    face_region = np.where(region[:, 1] == region[:, 2], region[:, 1], region[:, 0])
    return appearance.colours()[face_region]
