"""The rendered subject: a rigged human mesh (exported from anny), numpy skinning, and retargeting from the 15 joints.

See docs/rendering.md. Nothing here needs torch or anny at run time.
"""

from .asset import ASSET_PATH, BodyAsset, BodyAssetError, load_body_asset
from .retarget import FittedBody, PosedBody, RetargetError, fit_body
from .skinning import skin

__all__ = ["ASSET_PATH", "BodyAsset", "BodyAssetError", "FittedBody", "PosedBody", "RetargetError", "fit_body",
           "load_body_asset", "skin"]
