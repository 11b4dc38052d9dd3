# vggt-ft fit dynamic configs/data/pointodyssey.yaml --data.root /data/point_odyssey
#
# PointOdyssey (v1.2 as released: <root>/<split>/<seq>/rgbs, depths, masks, anno.npz; the generator's
# annotations.npz is read too) on top of the dynamic recipe: 960 x 540 renders at 280 x 518, windows of 2-24
# consecutive frames (stride 1, 2 or 4, drawn per scene), 256 tracks per scene. Every loaded frame is checked
# against its tracks (cameras reproject them, depth agrees with their z); dynamic masks come from the instance
# masks labelled by their tracks' motion (frames where that is undecided have dynamic_mask_valid false).
data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    root: null                 # --data.root: the folder holding train/ and val/
    train:
      class_path: vggt_ft.data.point_odyssey.PointOdysseyScenes
      init_args: {split: train, stride: [1, 2, 4], long_side: 518, num_tracks: 256}
    val:
      class_path: vggt_ft.data.point_odyssey.PointOdysseyScenes
      init_args: {split: val, num_frames: 8, stride: 2, long_side: 518, num_tracks: 256, seed: 1}
    frames: [2, 24]            # frames per training scene, drawn per batch
    max_images: 24             # images per training batch per device
    batch_size: 1              # validation scenes per batch
    num_workers: 8             # each scene decodes full-size JPEGs, depth and mask PNGs
