# vggt-ft test dynamic configs/data/bonn.yaml --data.root /data/bonn --ckpt_path CKPT
#
# Bonn RGB-D Dynamic as the dynamic recipe's test set, as the community evaluates video depth (MonST3R, CUT3R):
# balloon2, crowd2, crowd3, person_tracking2 and synchronous, frames 30-139 of each (110 frames, one scene per
# sequence), 378 x 518. root holds the rgbd_bonn_* folders (rgbd_bonn_dataset.zip unpacked). Camera poses are the
# motion-capture marker's turned into the camera's with the published marker-to-camera transform, made rigid
# (vggt_ft.data.bonn). Set --data.init_args.test.init_args.chunk=24 to evaluate in 24-frame scenes.
#
# Fine-tuning with this test set attached (every dataset of the data module is built, so its root must be set too):
#   vggt-ft fit dynamic configs/data/bonn.yaml --data.root /data/bonn
data:
  init_args:
    root: null                 # --data.root: the folder holding the rgbd_bonn_* folders
    test:
      class_path: vggt_ft.data.bonn.BonnScenes
      init_args:
        # The community's five sequences (MonST3R, CUT3R); list other rgbd_bonn_* folders to evaluate those.
        sequences: [rgbd_bonn_balloon2, rgbd_bonn_crowd2, rgbd_bonn_crowd3, rgbd_bonn_person_tracking2,
                    rgbd_bonn_synchronous]
        start: 30
        num_frames: 110
        stride: 1
        long_side: 518
    eval_frames: null          # the whole 110-frame window
    batch_size: 1
