# ScanNet++ DSLR fisheye photos read natively (Kannala-Brandt, no undistortion) with range from the mesh, on top of
# the fisheye recipe:
#   vggt-ft fit fisheye configs/data/scannetpp.yaml \
#     --data.init_args.train.init_args.root=/data/scannetpp --data.init_args.val.init_args.root=/data/scannetpp
#
# root holds data/ and splits/ as released. Depth is not released: render it first with the ScanNet++ toolbox
# (python -m common.render common/configs/render.yml with render_dslr: true, splits [nvs_sem_train, nvs_sem_val]
# and output_dir: <root>/data); it writes <output_dir>/<scene>/dslr/render_depth/. Another output_dir: set
# render_root to it. Frames marked is_bad are skipped, anonymised pixels are invalid. 518 px on the long side:
# 336 x 518 for the 3:2 photos.
data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    train:
      class_path: vggt_ft.data.scannetpp.ScanNetPPDslrScenes
      init_args: {root: /YOUR/PATH/TO/SCANNETPP, split: nvs_sem_train, render_root: null, long_side: 518}
    val:
      class_path: vggt_ft.data.scannetpp.ScanNetPPDslrScenes
      init_args: {root: /YOUR/PATH/TO/SCANNETPP, split: nvs_sem_val, render_root: null, num_frames: 8,
                  long_side: 518, seed: 1}
    frames: [2, 12]            # frames per training scene, drawn per batch
    max_images: 24             # images per training batch per device (the paper preset may raise both)
    batch_size: 1              # validation scenes per batch
    num_workers: 8             # each scene item decodes and resamples its full-size photos
