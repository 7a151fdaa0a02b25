"""The whole-human parametric model (HumanModel over Anny) and landmark sets on its mesh."""

from holocap.model.human_model import HumanModel, ModelOutput, ParamsError
from holocap.model.landmarks import LandmarkSet, LandmarkSetError, packaged_landmark_set
from holocap.model.params import PARAM_GROUPS, HumanParams, ParamsFileError

__all__ = ["HumanModel", "ModelOutput", "ParamsError", "LandmarkSet", "LandmarkSetError", "packaged_landmark_set",
           "PARAM_GROUPS", "HumanParams", "ParamsFileError"]
