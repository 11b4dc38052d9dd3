# vggt-ft fit dynamic configs/data/dynamic-replica.yaml --data.root /data/dynamic_replica
#
# Dynamic Replica (as downloaded by dynamic_stereo's scripts/download_dynamic_replica.py: <root>/<split>/
# frame_annotations_<split>.jgz and <seq>_source_<left|right>/) on top of the dynamic recipe: the left camera (the
# view with trajectories), windows of 2-24 consecutive frames (stride 1, 2 or 4), 256 tracks per scene, dynamic
# masks from the foreground masks (the animated characters). PyTorch3D NDC cameras are converted to OpenCV with
# PyTorch3D's formula and the principal point moved half a pixel into vggt-ft's pixel-centre convention; every
# loaded frame checks the trajectories against the cameras and the depth.
data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    root: null                 # --data.root: the folder holding train/ and valid/
    train:
      class_path: vggt_ft.data.dynamic_replica.DynamicReplicaScenes
      init_args: {split: train, camera: left, stride: [1, 2, 4], long_side: 518, num_tracks: 256}
    val:
      class_path: vggt_ft.data.dynamic_replica.DynamicReplicaScenes
      init_args: {split: valid, camera: left, num_frames: 8, stride: 2, long_side: 518, num_tracks: 256, seed: 1}
    frames: [2, 24]            # frames per training scene, drawn per batch
    max_images: 24             # images per training batch per device
    batch_size: 1              # validation scenes per batch
    num_workers: 8             # each frame also loads a trajectory file (vertices and a copy of the image)
