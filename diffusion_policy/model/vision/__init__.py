"""Observation encoders: ResNet-18 (GroupNorm) + spatial softmax per camera, low-dim concatenation."""
from diffusion_policy.model.vision.obs_encoder import ObsEncoder, ShapeMetaError, parse_shape_meta
from diffusion_policy.model.vision.resnet import resnet18_trunk, replace_batchnorm_with_groupnorm
from diffusion_policy.model.vision.spatial_softmax import SpatialSoftmax

__all__ = ["ObsEncoder", "ShapeMetaError", "parse_shape_meta", "resnet18_trunk",
           "replace_batchnorm_with_groupnorm", "SpatialSoftmax"]
