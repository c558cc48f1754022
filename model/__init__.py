"""The detector, one module per step, and three rooms beside it.

- NumPy, torch-free (the server imports these): config, kitti (the files), geometry, iou,
  voxelize, coding, nms, results (detections -> KITTI result files), manifest (the bundle's
  format), model_info, pictures.
- PyTorch: networks (VFE + 3DNet), checkpoint (save, load safely), predict (the model's
  detections, decoded and selected as the server does).
- train/: frames, gt_database, augment, targets, splits, options (NumPy); dataset, sampler,
  loss, log, loop (PyTorch).
- eval/ (NumPy): the KITTI object evaluation and its report.
- synth/ (NumPy): the synthetic world that supplies training volume.
"""
