# Your own COLMAP scenes (each folder: images/ and sparse/ or sparse/0/; MVS depth from stereo/depth_maps when
# present, else sparse depth from the points), on top of a geometry recipe:
#   vggt-ft fit geometry configs/data/colmap.yaml --data.root /data/my_scenes
#
# root: one scene folder, or a folder of them (each subfolder holding sparse/ is a scene). Validation reads the
# same scenes unless --data.val_root names another folder (or scene) to validate on; `scenes` below picks folders of
# root by name instead (e.g. train: [a, b], val: [c]).
data:
  init_args:
    root: null                 # --data.root: a COLMAP scene, or a folder of them
    val_root: null             # --data.val_root: the scenes to validate on (default: root's)
    train:
      class_path: vggt_ft.data.colmap.ColmapScenes
      init_args: {scenes: null, long_side: 518}               # scenes: null = every scene of root
    val:
      class_path: vggt_ft.data.colmap.ColmapScenes
      init_args: {scenes: null, num_frames: 8, long_side: 518}
