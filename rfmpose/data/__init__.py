"""Data: the synthetic NOCS world and the readers of CAMERA25/REAL275 and Omni6DPose.

- :mod:`rfmpose.data.meshes` — procedural meshes of the six NOCS categories;
- :mod:`rfmpose.data.render` — scenes on a table, Open3D ray casting, the depth sensor model;
- :mod:`rfmpose.data.synth` — ``generate_world``: the world in the REAL275/SPD layout;
- :mod:`rfmpose.data.readers` — the SPD layout's depth, mask, meta, label and mug-meta files;
- :mod:`rfmpose.data.frames` — split folders, their kinds and frame ids;
- :mod:`rfmpose.data.camera` — intrinsics and depth back-projection;
- :mod:`rfmpose.data.detections` — Mask R-CNN detection files and their match to labels;
- :mod:`rfmpose.data.crops` — object crops of frames, crop sets and their cache;
- :mod:`rfmpose.data.dataset` — object samples and ``ObjectDataset``;
- :mod:`rfmpose.data.omni6dpose` — ROPE/SOPE frames (EXR via the optional ``OpenEXR``);
- :mod:`rfmpose.data.sequences` — ordered per-frame sources for tracking;
- :mod:`rfmpose.data.augment` — FS-Net/GenPose-style training augmentation;
- :mod:`rfmpose.data.datamodules` — registered ``synth``, ``nocs`` and ``omni6dpose`` modules.

Submodules are imported on use, so ``import rfmpose.data`` stays cheap.
"""
