"""The detector. NumPy core (torch-free): config, kitti, geometry, synthetic world, evaluation,
pictures. Torch parts (networks, targets, loss, training) come with the model issue."""
