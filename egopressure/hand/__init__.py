"""MANO-format hand model: the synthetic hand, MANO file I/O, LBS forward, PCA, poses, mesh tools.

Typical use::

    from egopressure.hand import synthetic_hand, HandLayer
    layer = HandLayer(synthetic_hand("right"))
    out = layer(betas, full_pose=full_pose, transl=transl)   # HandOutput
"""

from egopressure.hand.lbs import HandLayer, HandOutput, HandTensors, batch_rodrigues, lbs
from egopressure.hand.model import HandModel, mirror_axis_angle
from egopressure.hand.pca import articulation_to_pca, fit_articulation_pca, pca_to_articulation, project_articulation
from egopressure.hand.synthetic import synthetic_hand

__all__ = [
    "HandLayer", "HandOutput", "HandTensors", "batch_rodrigues", "lbs",
    "HandModel", "mirror_axis_angle",
    "articulation_to_pca", "fit_articulation_pca", "pca_to_articulation", "project_articulation",
    "synthetic_hand",
]
