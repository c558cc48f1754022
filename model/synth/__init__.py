"""The synthetic world: a simulated LiDAR, streets built from parts, frames with KITTI labels.
Its modules, each using only those before it: scene, intersect, sensor, parts, street, frame,
dataset."""
