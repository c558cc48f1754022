"""The KITTI object evaluation (devkit rules) and its report."""
