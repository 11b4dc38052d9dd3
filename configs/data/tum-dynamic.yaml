# vggt-ft test dynamic configs/data/tum-dynamic.yaml --data.init_args.test.init_args.root=/data/tum --ckpt_path CKPT
#
# TUM RGB-D dynamic objects as the dynamic recipe's test set, as the community evaluates camera pose (MonST3R,
# CUT3R): the eight Freiburg 3 sitting_* / walking_* sequences, the rgb frames with a ground-truth pose (timestamps
# associated within 0.02 s), every 3rd, 90 frames (one scene per sequence), 378 x 518, Freiburg 3 intrinsics.
# root holds the rgbd_dataset_freiburg3_* folders as released.
#
# Fine-tuning with this test set attached (every dataset of the data module is built, so its root must be set too):
#   vggt-ft fit dynamic configs/data/tum-dynamic.yaml --data.init_args.test.init_args.root=/data/tum
data:
  init_args:
    test:
      class_path: vggt_ft.data.tum_dynamic.TumDynamicScenes
      init_args: {root: /YOUR/PATH/TO/TUM, start: 0, num_frames: 90, stride: 3, long_side: 518}
    eval_frames: null          # the whole 90-frame selection
    batch_size: 1
