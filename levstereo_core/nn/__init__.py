"""Pure-torch building blocks of the SE-CFF stereo network (spec B): no CUDA extension, no torchvision.

Modules: ``concentration`` (ConcentrationNet), ``deform_conv`` (modulated deformable convolution),
``feature`` (ResNet + FPN feature extractor), ``aggregation`` (AANet adaptive aggregation), ``refinement``
(StereoDRNet refinement), ``sparse_conv`` (the Concat LiDAR branch), ``stereo_net`` (the whole
``EventStereoMatchingNetwork``) and ``loss`` (the multi-scale training loss).
"""
