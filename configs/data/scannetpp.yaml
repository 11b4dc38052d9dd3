# ScanNet++ DSLR fisheye photos read natively (Kannala-Brandt, no undistortion) with range from the mesh, on top of
# the fisheye recipe:
#   vggt-ft fit fisheye configs/data/scannetpp.yaml --data.root /data/scannetpp
#
# root holds data/ and splits/ as released. Depth is not released: render it first with the ScanNet++ toolbox
# (python -m common.render common/configs/render.yml with render_dslr: true, splits [nvs_sem_train, nvs_sem_val]
# and output_dir: <root>/data); it writes <output_dir>/<scene>/dslr/render_depth/. Another output_dir: add
# --data.depth_root <output_dir>. Frames marked is_bad are skipped, anonymised pixels are invalid. 518 px on the
# long side: 336 x 518 for the 3:2 photos.
data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    root: null                 # --data.root: the ScanNet++ folder (data/, splits/)
    depth_root: null           # --data.depth_root: the rendered depth's output_dir (default: <root>/data)
    train:
      class_path: vggt_ft.data.scannetpp.ScanNetPPDslrScenes
      init_args:
        split: nvs_sem_train
        long_side: 518
        depth_pixel_offset: 0.5  # pixels right and down of the photos' principal point that the depth renderer's
                                 # lies: 0.5 for the toolbox's renderer (renderpy); 0 for depth rendered in COLMAP's
                                 # pixel convention (another renderer: check its principal point)
    val:
      class_path: vggt_ft.data.scannetpp.ScanNetPPDslrScenes
      init_args:
        split: nvs_sem_val
        num_frames: 8
        long_side: 518
        seed: 1
        depth_pixel_offset: 0.5  # as train's
    frames: [2, 12]            # frames per training scene, drawn per batch
    max_images: 24             # images per training batch per device (the paper preset may raise both)
    batch_size: 1              # validation scenes per batch
    num_workers: 8             # each scene item decodes and resamples its full-size photos
