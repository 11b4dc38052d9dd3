# Your own COLMAP scenes (each folder: images/ and sparse/ or sparse/0/; MVS depth from stereo/depth_maps when
# present, else sparse depth from the points), on top of a geometry recipe:
#   vggt-ft fit geometry configs/data/colmap.yaml \
#     --data.init_args.train.init_args.roots='[/data/scene1, /data/scene2]' --data.init_args.val.init_args.roots='[/data/scene3]'
data:
  init_args:
    train:
      class_path: vggt_ft.data.colmap.ColmapScenes
      init_args: {roots: [/YOUR/COLMAP/SCENE], long_side: 518}
    val:
      class_path: vggt_ft.data.colmap.ColmapScenes
      init_args: {roots: [/YOUR/COLMAP/SCENE], num_frames: 8, long_side: 518}
