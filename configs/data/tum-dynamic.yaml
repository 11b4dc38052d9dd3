# vggt-ft test dynamic configs/data/tum-dynamic.yaml --data.root /data/tum --ckpt_path CKPT
#
# TUM RGB-D dynamic objects as the dynamic recipe's test set, as the community evaluates camera pose (MonST3R,
# CUT3R): the eight Freiburg 3 sitting_* / walking_* sequences, the rgb frames with a ground-truth pose (timestamps
# associated within 0.02 s), every 3rd, 90 frames (one scene per sequence), 378 x 518, Freiburg 3 intrinsics.
# root holds the rgbd_dataset_freiburg3_* folders as released.
#
# Fine-tuning with this test set attached (every dataset of the data module is built, so its root must be set too):
#   vggt-ft fit dynamic configs/data/tum-dynamic.yaml --data.root /data/tum
data:
  init_args:
    root: null                 # --data.root: the folder holding the rgbd_dataset_freiburg3_* folders
    test:
      class_path: vggt_ft.data.tum_dynamic.TumDynamicScenes
      init_args:
        # The community's eight Freiburg 3 sequences (MonST3R, CUT3R); other Freiburg 3 folders may be listed
        # (Freiburg 1 / 2 recordings need their own intrinsics, and are refused with these).
        sequences: [rgbd_dataset_freiburg3_sitting_static, rgbd_dataset_freiburg3_sitting_xyz,
                    rgbd_dataset_freiburg3_sitting_halfsphere, rgbd_dataset_freiburg3_sitting_rpy,
                    rgbd_dataset_freiburg3_walking_static, rgbd_dataset_freiburg3_walking_xyz,
                    rgbd_dataset_freiburg3_walking_halfsphere, rgbd_dataset_freiburg3_walking_rpy]
        start: 0
        num_frames: 90
        stride: 3
        long_side: 518
    eval_frames: null          # the whole 90-frame selection
    batch_size: 1
