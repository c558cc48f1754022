"""The detector, one module per step. NumPy core (torch-free, what the server uses): config,
kitti, geometry, voxelize, coding, targets, iou, nms, evaluation, results, synthetic world,
pictures. Torch parts: networks, loss, dataset, train."""
