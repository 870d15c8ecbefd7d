# @package policy.obs_encoder.rgb_model
# Two convolutions and a spatial-softmax head (8 features, a few thousand parameters):
# the image path of the policy at test size.
_target_: torch.nn.Sequential
_args_:
  - _target_: torch.nn.Conv2d
    in_channels: 3
    out_channels: 8
    kernel_size: 5
    stride: 2
  - _target_: torch.nn.GroupNorm
    num_groups: 2
    num_channels: 8
  - _target_: torch.nn.ReLU
  - _target_: torch.nn.Conv2d
    in_channels: 8
    out_channels: 8
    kernel_size: 3
    stride: 2
  - _target_: torch.nn.ReLU
  - _target_: diffpour.model.vision.spatial_softmax.SpatialSoftmax
    in_channels: 8
    num_keypoints: 4
