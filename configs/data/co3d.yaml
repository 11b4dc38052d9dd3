# Co3Dv2 as the reference trainer reads it (annotation .jgz files + CO3D_DIR), on top of a geometry recipe:
#   vggt-ft fit geometry configs/data/co3d.yaml --data.root /data/co3d --data.annotation_root /data/co3d_anno
#
# root is CO3D_DIR (the frames' filepath in the annotations are relative to it), annotation_root the folder of
# <category>_<split>.jgz files; both splits read them (train: *_train.jgz, val: *_test.jgz).
data:
  init_args:
    root: null                 # --data.root: CO3D_DIR
    annotation_root: null      # --data.annotation_root: the folder of the .jgz annotation files
    train:
      class_path: vggt_ft.data.co3d.Co3dScenes
      init_args: {split: train, long_side: 518}
    val:
      class_path: vggt_ft.data.co3d.Co3dScenes
      init_args: {split: test, num_frames: 8, long_side: 518}
