# @package policy.obs_encoder.rgb_model
# ResNet-34 per camera, GroupNorm instead of BatchNorm, 32 spatial-softmax keypoints (64 features).
_target_: diffpour.model.vision.resnet.get_resnet
name: resnet34
weights: null   # path of a torchvision-format state dict to start from pretrained weights
norm: group
head: spatial_softmax
num_keypoints: 32
