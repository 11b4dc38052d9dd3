# Co3Dv2 warped into Kannala-Brandt fisheye views (vggt_ft.data.FisheyeViews: RGB bilinear, depth nearest as the
# exact range of the nearest source point, outside the source = invalid), for the fisheye recipe:
#   vggt-ft fit fisheye configs/data/co3d-fisheye.yaml --data.root /data/co3d --data.annotation_root /data/co3d_anno
# A pinhole image holds nothing beyond its own field of view, so these views teach distortion at the fields of
# view Co3D has (about 40-60 degrees); wide lenses need wide sources (ScanNet++ DSLR, synthetic scenes).
# Validation keeps the recipe's synthetic fisheye scenes; any COLMAP MVS workspace wraps the same way
# (class_path: vggt_ft.data.colmap.ColmapScenes as the inner dataset, its folder from --data.root).
data:
  init_args:
    root: null                 # --data.root: CO3D_DIR
    annotation_root: null      # --data.annotation_root: the folder of the .jgz annotation files
    train:
      class_path: vggt_ft.data.FisheyeViews
      init_args:
        coverage: [1.0, 1.2]
        dataset:
          class_path: vggt_ft.data.co3d.Co3dScenes
          init_args: {split: train, long_side: 518}
