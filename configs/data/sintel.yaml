# vggt-ft test dynamic configs/data/sintel.yaml --data.root /data/sintel --ckpt_path CKPT
#
# MPI Sintel as the dynamic recipe's test set, as the community evaluates video depth and pose (MonST3R, CUT3R):
# the training split's final pass, the 14 sequences alley_2 ... temple_3, every frame of each (20-50 frames, one
# scene per sequence), 210 x 518, depth at or beyond 70 m (sky) invalid. root holds training/ with final/, depth/
# and camdata_left/ (MPI-Sintel-training_images.zip and MPI-Sintel-depth-training-20150305.zip unpacked together).
# Motion masks: run MonST3R's datasets_preprocess/sintel_get_dynamics.py --threshold 0.1 --save_dir
# dynamic_label_perfect, then add --data.init_args.test.init_args.dynamic_masks=dynamic_label_perfect.
#
# Fine-tuning with this test set attached (every dataset of the data module is built, so its root must be set too):
#   vggt-ft fit dynamic configs/data/sintel.yaml --data.root /data/sintel
data:
  init_args:
    root: null                 # --data.root: the folder holding training/
    test:
      class_path: vggt_ft.data.sintel.SintelScenes
      init_args:
        # The community's 14 sequences (MonST3R, CUT3R); change the list to compare with another paper's selection,
        # or null for every sequence of the pass.
        sequences: [alley_2, ambush_4, ambush_5, ambush_6, cave_2, cave_4, market_2, market_5, market_6, shaman_3,
                    sleeping_1, sleeping_2, temple_2, temple_3]
        render_pass: final
        long_side: 518
        max_depth: 70.0
    eval_frames: null          # every frame of each sequence
    batch_size: 1              # sequences differ in length
