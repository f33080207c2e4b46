"""Physically based simulated camera (``sim://``) with noise-free ground truth.

* :mod:`capture.cameras.sim.scenes`   – procedural HDR scenes and radiance-map files;
* :mod:`capture.cameras.sim.sensor`   – photon-transfer noise model;
* :mod:`capture.cameras.sim.response` – response curves and their true inverses;
* :mod:`capture.cameras.sim.camera`   – :class:`SimCamera` tying them together.
"""

from capture.cameras.sim.camera import CD_M2_PER_UNIT, SimCamera, SimTruth
from capture.cameras.sim.response import CURVES, inverse_response
from capture.cameras.sim.scenes import SCENES, SOURCE_RADIANCE, scene_names

__all__ = ["SimCamera", "SimTruth", "CD_M2_PER_UNIT", "CURVES", "inverse_response", "SCENES", "SOURCE_RADIANCE", "scene_names"]
