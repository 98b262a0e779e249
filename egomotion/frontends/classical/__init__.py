"""The classical front end (OpenCV StereoSGBM + DIS), one job a module: :mod:`.config` its parameters,
:mod:`.sizes` its working sizes, :mod:`.stereo` the disparity, :mod:`.dis_flow` the flow, :mod:`.sparse_guide` the
guide of a pair without a previous motion, :mod:`.frontend` the ``Frontend`` that composes them."""
from ...camera import REFERENCE_WIDTH
from .config import DIS_PRESETS, SGBM_MODES, ClassicalConfig
from .frontend import ClassicalFrontend
from .stereo import PreparedDisparity
from .sizes import dis_coarsest_scale, halved_size, halvings, inset_keeping_pyramid, inside_border, resize_disparity

__all__ = ["DIS_PRESETS", "REFERENCE_WIDTH", "SGBM_MODES", "ClassicalConfig", "ClassicalFrontend",
           "PreparedDisparity", "dis_coarsest_scale", "halved_size", "halvings", "inset_keeping_pyramid",
           "inside_border", "resize_disparity"]
