# The tiny VGGT shaped for training from random init on small images (the nvs recipe's embedded default, 56 px):
# `tiny` with 7-px patches (64 tokens a frame at 56 px instead of 16) and LayerScale 1.0 in the alternating
# blocks (VGGT's 0.01 scales each block's residual branch to a hundredth at the start, which suits a deep model
# started from trained weights; from random init, held-out PSNR at step 100 of the nvs recipe is 12.7 dB with 0.01
# against 14.9 with 1.0). Not the shape of the shipped `tiny-synthetic` weights (those are `tiny`).
# Measured: benchmarks/nvs_main_job.py and the nvs recipe's header.
img_size: 518
patch_size: 7
embed_dim: 64
depth: 4
num_heads: 2
mlp_ratio: 4.0
num_register_tokens: 4
qk_norm: true
rope_freq: 100
init_values: 1.0
aa_order: [frame, global]
aa_block_size: 1
patch_embed: {kind: dinov2, embed_dim: 64, depth: 2, num_heads: 2, mlp_ratio: 4.0, num_register_tokens: 4,
              init_values: 1.0, interpolate_antialias: true, interpolate_offset: 0.0}
camera_head: {trunk_depth: 1, num_heads: 2, mlp_ratio: 4, init_values: 0.01}
dense_head: {features: 32, out_channels: [16, 32, 64, 64], intermediate_layer_idx: [0, 1, 2, 3]}
track_head: {features: 32, iters: 4, stride: 2, corr_levels: 4, corr_radius: 3, hidden_size: 64}
