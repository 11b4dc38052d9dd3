# Label-free fisheye adaptation (Fisheye3R's teacher-student mode, arXiv 2603.28896), for users with perspective
# photos but no fisheye ground truth; layered on the fisheye recipe (and, for VGGT-1B, its paper preset):
#
#   vggt-ft fit fisheye configs/paper/fisheye-scannetpp.yaml configs/data/fisheye-label-free.yaml --data.root /photos
#
# root holds the training scenes, each a folder of perspective photos (/photos/scene1, /photos/scene2, ...; a
# folder holding only photos is itself the one scene), warped into Kannala-Brandt fisheye views (random lens per
# scene and epoch, vggt_ft.data.FisheyeViews). The frozen pinhole VGGT (the teacher) predicts cameras, depth
# and points on the perspective originals; sampled where each fisheye pixel came from they supervise the
# student, and the warp's known lens supervises the rays and distortion. Validation keeps the recipe's
# synthetic fisheye scenes with true ground truth, so the logged errors are real ones.
# Photos without intrinsics are assumed to have source_fov_deg of horizontal field of view: set it to your
# camera's (a phone's main camera is about 65-70 degrees).
model:
  init_args:
    supervision: teacher
    teacher:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args: {config: vggt-1b, weights: facebook/VGGT-1B, heads: [camera, depth, point], trainable: frozen}

data:
  init_args:
    root: null                      # --data.root: the folder of photo folders
    train:
      class_path: vggt_ft.data.FisheyeViews
      init_args:
        keep_source: true
        source_fov_deg: 65.0
        coverage: [1.0, 1.3]          # up to a 30 % empty margin around the warped photo, as a circular fisheye has
        dataset:
          class_path: vggt_ft.data.ImageFolders
          init_args: {size: 518}      # the scenes from --data.root (or list them: folders: [/photos/a, /photos/b])
    frames: null                    # a folder is one scene of fixed size
    batch_size: 1
