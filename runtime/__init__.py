"""The drone side without torch: the onnxruntime engine and providers, one UAV node (node.py) and the
in-process swarm, the blob codec, images, geometry and pose, BEV warp and selection, mIoU."""
