# Co3Dv2 as the reference trainer reads it (annotation .jgz files + CO3D_DIR), on top of a geometry recipe:
#   vggt-ft fit geometry configs/data/co3d.yaml \
#     --data.init_args.train.init_args.co3d_dir=/data/co3d --data.init_args.train.init_args.annotation_dir=/data/co3d_anno \
#     --data.init_args.val.init_args.co3d_dir=/data/co3d --data.init_args.val.init_args.annotation_dir=/data/co3d_anno
data:
  init_args:
    train:
      class_path: vggt_ft.data.co3d.Co3dScenes
      init_args: {co3d_dir: /YOUR/PATH/TO/CO3D, annotation_dir: /YOUR/PATH/TO/CO3D_ANNOTATION, split: train, long_side: 518}
    val:
      class_path: vggt_ft.data.co3d.Co3dScenes
      init_args: {co3d_dir: /YOUR/PATH/TO/CO3D, annotation_dir: /YOUR/PATH/TO/CO3D_ANNOTATION, split: test, num_frames: 8, long_side: 518}
