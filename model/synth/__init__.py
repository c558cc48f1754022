"""The synthetic world: a simulated LiDAR, streets built from parts, frames with KITTI labels."""
