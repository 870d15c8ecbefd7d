# @package policy.obs_encoder.rgb_model
# Four convolutions with GroupNorm and 32 spatial-softmax keypoints (64 features, like the
# ResNet's head) at about a sixth of ResNet-18's compute and 1 % of its parameters: an image
# encoder that trains in minutes on a CPU.
_target_: torch.nn.Sequential
_args_:
  - _target_: torch.nn.Conv2d
    in_channels: 3
    out_channels: 32
    kernel_size: 5
    stride: 2
    padding: 2
  - _target_: torch.nn.GroupNorm
    num_groups: 4
    num_channels: 32
  - _target_: torch.nn.ReLU
  - _target_: torch.nn.Conv2d
    in_channels: 32
    out_channels: 64
    kernel_size: 3
    stride: 2
    padding: 1
  - _target_: torch.nn.GroupNorm
    num_groups: 4
    num_channels: 64
  - _target_: torch.nn.ReLU
  - _target_: torch.nn.Conv2d
    in_channels: 64
    out_channels: 64
    kernel_size: 3
    stride: 2
    padding: 1
  - _target_: torch.nn.GroupNorm
    num_groups: 4
    num_channels: 64
  - _target_: torch.nn.ReLU
  - _target_: torch.nn.Conv2d
    in_channels: 64
    out_channels: 64
    kernel_size: 3
    padding: 1
  - _target_: torch.nn.GroupNorm
    num_groups: 4
    num_channels: 64
  - _target_: torch.nn.ReLU
  - _target_: diffpour.model.vision.spatial_softmax.SpatialSoftmax
    in_channels: 64
    num_keypoints: 32
